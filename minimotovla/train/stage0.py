"""Stage 0: pretrain the tiny VLM on toy vision-language questions (the stand-in for PaliGemma's
web pretraining, which the paper downloads).

The data (scenes, questions, vocabulary) is ``stage0_data.py``, the held-out
metrics ``stage0_eval.py``. Three losses:

- the cross-entropy of the answer tokens only (prefix-LM: the prompt is given, not predicted)::

    L_lm = - sum_{answer tokens k} log p(y_k | image, prompt, y_<k)

- a per-patch segmentation loss (weight ``aux_weight``; 0 = off): a linear head on every
  vision token classifies the small cells of its patch into the world's objects or
  background (labels from the renderer, :func:`stage0_data.aux_labels`). PaliGemma itself
  was pretrained with dense tasks (segmentation, detection) besides captioning; this is
  their stand-in, and without it the classroom VLM stayed blind.
- a referring loss (weight ``ref_weight``; 0 = off, :func:`referring_loss`): the image tokens,
  which see the prompt in the prefix-LM, score whether they show the object the prompt names
  (PaliGemma's referring segmentation, in miniature). Without it the decoder bound object
  names to image tokens late and by chance (one training seed of three kept poor boxes).

Each question is its own row with the prefix-LM of inference (image tokens see their
prompt); the image encoder runs once per image and its tokens are shared by its rows.
Two options of :class:`stage0_data.Stage0Settings`: ``loc_init`` (smooth location-token
embeddings, :func:`init_location_embeddings`) and ``loc_sigma`` (Gaussian soft targets
over the location bins, :func:`answer_loss`).
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from ..model import VLM, ModelConfig
from ..model.tokenizer import Tokenizer
from ..presets import check_preset, current_preset
from ..utils import BadInput, atomic_write_text, get_device, recorded_path, set_seed
from .checkpoint import backbone_id, checkpoint_path, save_checkpoint
from .stage0_data import (
    HELDOUT_SEED_START,
    TRAIN_SEED_START,
    VAL_SEED_START,
    aux_grid,
    aux_labels,
    build_tokenizer,
    load_scenes,
    referring_targets,
    sample_packed,
    sample_rows,
    stage0_config,
    stage0_settings,
)
from .stage0_eval import evaluate as evaluate_vlm

SCHEDULES = ("cosine", "wsd")  # cosine: every preset; wsd: an alternative (lr_at)


def lr_at(step: int, total: int, lr: float, warmup: int, schedule: str = "cosine") -> float:
    """Linear warm-up, then ``cosine`` decay to 10 % of ``lr``, or ``wsd`` (warm-up, stable,
    decay): constant ``lr`` until the last 20 % of the steps, then linear decay to 10 %.

    ``wsd`` was measured once, on the 2200-step recipe without the referring loss at training seed 2,
    whose answers sat on a plateau while the cosine rate fell: it did not fix the boxes (100 validation
    scenes: box centre error 10.3 px and IoU > 0.5 for 25 %, revision 53ffd51, against 8.9 px and 30 %
    with cosine, revision 84fb3b0; ``results/stage0/val_wsd_seed2.json``, ``val_recipe2200_seed2.json``;
    docs/deviations.md)."""
    if step < warmup:
        return lr * (step + 1) / warmup
    if schedule == "wsd":
        start = max(warmup, int(0.8 * total))
        return lr * (1.0 - 0.9 * max(0, step - start) / max(1, total - start))
    frac = (step - warmup) / max(1, total - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


def stage0_loss(vlm, images, tokens, ar, valid, targets, segment=None, text_pos=None):
    """Cross-entropy of the answer tokens (prefix-LM: the prompt is not predicted)."""
    logits = vlm(images, tokens, ar, valid, segment, text_pos)  # (B, T, V)
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=-100)


def aux_loss(vlm, vision, labels):
    """Per-patch segmentation loss: cross-entropy of every cell of every image token's patch
    (``vision`` (B, P, Dv) the encoder's tokens, ``labels`` (B, G, G) from :func:`stage0_data.aux_labels`)."""
    logits = vlm.vision.aux_logits(vision)                     # (B, G, G, K)
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1))


def init_location_embeddings(vlm, tok) -> None:
    """Give the K location tokens smooth embeddings: bin b -> sinusoids of b / K at low
    frequencies (0.25..8 cycles over the axis), scaled like the other embeddings, so that
    neighbouring bins start similar (the LM head is tied: their logits move together)."""
    K, D = tok.n_loc, vlm.cfg.width
    x = torch.arange(K, dtype=torch.float32)[:, None] / K                       # (K, 1)
    f = torch.logspace(-2, 3, D // 2, base=2.0)[None]                           # (1, D/2) cycles
    emb = torch.cat([torch.sin(2 * torch.pi * f * x), torch.cos(2 * torch.pi * f * x)], 1)  # (K, D)
    with torch.no_grad():
        emb = emb / emb.std() * vlm.embed.weight.std()
        vlm.embed.weight[tok.loc0:tok.loc0 + K] = emb.to(vlm.embed.weight)


def soft_location_targets(bins: torch.Tensor, n_loc: int, sigma: float) -> torch.Tensor:
    """Target bins (m,) -> (m, n_loc) Gaussians over the bins (std ``sigma`` bins), each summing to 1."""
    grid = torch.arange(n_loc, dtype=torch.float32, device=bins.device)[None]   # (1, K)
    g = torch.exp(-0.5 * ((grid - bins.float()[:, None]) / sigma) ** 2)
    return g / g.sum(1, keepdim=True)


def answer_loss(logits, targets, tok, loc_sigma: float = 0.0) -> torch.Tensor:
    """Cross-entropy of the answer tokens; with ``loc_sigma`` > 0 a location target is a
    Gaussian over neighbouring bins (std ``loc_sigma`` bins) instead of one bin."""
    V = logits.shape[-1]
    flat, tgt = logits.reshape(-1, V), targets.reshape(-1)
    if loc_sigma <= 0:
        return F.cross_entropy(flat, tgt, ignore_index=-100)
    keep = tgt != -100
    flat, tgt = flat[keep], tgt[keep]
    q = F.one_hot(tgt, V).to(flat.dtype)                                        # (M, V)
    is_loc = (tgt >= tok.loc0) & (tgt < tok.loc0 + tok.n_loc)
    soft = torch.zeros(int(is_loc.sum()), V, dtype=flat.dtype, device=flat.device)
    soft[:, tok.loc0:tok.loc0 + tok.n_loc] = soft_location_targets(tgt[is_loc] - tok.loc0, tok.n_loc, loc_sigma)
    q[is_loc] = soft
    return -(q * F.log_softmax(flat, -1)).sum(-1).mean()


def referring_loss(vlm, x: torch.Tensor, batch: dict) -> torch.Tensor:
    """The image tokens point at the object the prompt names (a stand-in for PaliGemma's referring
    segmentation). Each row's score for image token p is the scaled dot product of the decoder's last
    hidden state at p with the one at the prompt's last token (``<sep>``), which has read the prompt::

        s_p = <x_p, x_sep> / sqrt(D),   L_ref = mean_p BCE(sigmoid(s_p), share of p's cells showing the object)

    over the rows whose question names an object (``detect``, ``is there a``: all 0 when it is absent).
    No new weights: the scores come from the states the answers are read from. x (B, P + T, D)."""
    B, N, D = x.shape
    P = N - batch["tokens"].shape[1]
    cells = batch["aux"][batch["image_index"]]                                   # (B, G, G) of each row's image
    target = referring_targets(cells, batch["objects"], vlm.cfg.vision.aux_cells)  # (B, P)
    keep = batch["objects"] >= 0
    if not keep.any():
        return torch.zeros((), device=x.device)
    sep = ((batch["ar"] == 0) & batch["valid"].bool()).sum(1) + P - 1             # (B,) index of <sep>
    score = (x[:, :P] * x[torch.arange(B, device=x.device), sep][:, None]).sum(-1) / math.sqrt(D)  # (B, P)
    return F.binary_cross_entropy_with_logits(score[keep], target[keep])


def stage0_losses(vlm, batch: dict, aux_weight: float, tok=None, loc_sigma: float = 0.0,
                  ref_weight: float = 0.0) -> dict:
    """lm (answer tokens), aux (segmentation cells), ref (:func:`referring_loss`) and
    total = lm + aux_weight * aux + ref_weight * ref of a :func:`stage0_data.sample_rows` batch
    (a loss of weight 0 is not computed)."""
    vision = vlm.encode_image(batch["images"])                # (B_img, P, Dv): one pass per image
    x = vlm.hidden(batch["images"], batch["tokens"], batch["ar"], batch["valid"], batch.get("segment"),
                   batch.get("text_pos"), batch.get("image_index"), vision)             # (B, P + T, D)
    logits = x[:, -batch["tokens"].shape[1]:] @ vlm.embed.weight.T                     # (B, T, V): VLM.forward
    if tok is not None:
        lm = answer_loss(logits, batch["targets"], tok, loc_sigma)
    else:
        lm = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), batch["targets"].reshape(-1), ignore_index=-100)
    zero = torch.zeros((), device=lm.device)
    aux = aux_loss(vlm, vision, batch["aux"]) if aux_weight > 0 else zero
    ref = referring_loss(vlm, x, batch) if ref_weight > 0 else zero
    return {"lm": lm, "aux": aux, "ref": ref, "total": lm + aux_weight * aux + ref_weight * ref}


def stage0_model(preset: str, tok: Tokenizer) -> ModelConfig:
    """The preset's model config with the stage-0 segmentation head (objects + background)."""
    return stage0_config(preset, len(tok))


def _stage0_batch(train, aux, tok, st, batch, rng, device) -> dict:
    """One training batch: unpacked rows (prefix-LM as at inference) or, with ``st['pack']``, packed."""
    if st["pack"]:
        keys = ("images", "tokens", "ar", "valid", "targets", "segment", "text_pos")
        out = dict(zip(keys, sample_packed(train, tok, batch, st["per_image"], rng)))
    else:
        out = sample_rows(train, tok, batch, st["per_image"], rng, aux=aux, ground=st["ground"])
    return {k: v.to(device) for k, v in out.items()}


def resolve_settings(preset: str, **overrides) -> dict:
    """The preset's stage-0 settings with every override that is not None; checked together."""
    st = stage0_settings(preset)
    unknown = set(overrides) - set(st)
    if unknown:
        raise TypeError(f"unknown stage-0 settings {sorted(unknown)}")
    st.update({k: v for k, v in overrides.items() if v is not None})
    if st["pack"] and (st["aux_weight"] > 0 or st["ref_weight"] > 0):
        raise BadInput("stage 0 with pack=True needs aux_weight=0 and ref_weight=0 (packed batches carry no cell labels)")
    if st["schedule"] not in SCHEDULES:
        raise BadInput(f"schedule must be one of {', '.join(SCHEDULES)}, got {st['schedule']!r}")
    if st["ref_weight"] < 0 or not math.isfinite(st["ref_weight"]):
        raise BadInput(f"ref_weight must be a finite number >= 0, got {st['ref_weight']}")
    if st["loc_sigma"] < 0 or not math.isfinite(st["loc_sigma"]):
        raise BadInput(f"loc_sigma must be a finite number >= 0, got {st['loc_sigma']}")
    if not (math.isfinite(st["ground"]) and 0 <= st["ground"] <= 1):
        raise BadInput(f"ground must be a share in [0, 1], got {st['ground']}")
    if st["pack"] and st["ground"] > 0:
        raise BadInput("stage 0 with pack=True asks no grounding questions (ground must be 0)")
    return st


def train_stage0(preset: str | None = None, steps: int | None = None, batch: int | None = None,
                 lr: float | None = None, seed: int = 0, device=None, progress: bool = True,
                 evaluate: bool = True, save: bool = True, root=None, aux_weight: float | None = None,
                 pack: bool | None = None, loc_init: bool | None = None, loc_sigma: float | None = None,
                 schedule: str | None = None, eval_split: str = "heldout", ref_weight: float | None = None,
                 ground: float | None = None, init=None) -> dict:
    """Pretrain the VLM on stage-0 questions plus the segmentation and referring losses; evaluate
    on held-out scenes; save stage0.pt. Every setting left None is the preset's
    (:class:`stage0_data.Stage0Settings`). ``ground``: the share of grounding questions (``paraphrase.py``);
    ``init``: a stage-0 checkpoint to continue from (its weights and vocabulary, extended with the project's
    new words, ``vocabulary.py``) instead of a fresh VLM: ``steps`` more steps, a schedule of their own.

    Returns dict(vlm, tokenizer, config, metrics, history, settings, path).
    """
    from tqdm import tqdm

    preset = check_preset(current_preset() if preset is None else preset)
    st = resolve_settings(preset, steps=steps, batch=batch, lr=lr, aux_weight=aux_weight, pack=pack,
                          loc_init=loc_init, loc_sigma=loc_sigma, schedule=schedule, ref_weight=ref_weight,
                          ground=ground)
    steps, batch, lr = st["steps"], st["batch"], st["lr"]
    set_seed(seed)
    device = get_device(device)
    if init is not None:                                     # continue a backbone (its vocabulary extended)
        from .checkpoint import load_stage0

        vlm, tok, cfg, start = load_stage0(init, preset)
        vlm.to(device).train()
    else:
        tok = build_tokenizer()
        cfg = stage0_model(preset, tok)
        vlm = VLM(cfg.vlm).to(device)
        if st["loc_init"]:
            init_location_embeddings(vlm, tok)
    train = load_scenes("train", preset, cfg.vlm.vision.image_size, root=root, progress=progress)
    cells = st["aux_weight"] > 0 or st["ref_weight"] > 0
    aux = aux_labels(train["labels"], aux_grid(cfg.vlm.vision)) if cells else None  # (N, G, G)
    opt = torch.optim.AdamW(vlm.parameters(), lr=lr, betas=(0.9, 0.95), weight_decay=0.01)
    rng, t0 = np.random.default_rng(seed), time.perf_counter()
    history = {"step": [], "loss": [], "lm": [], "aux": [], "ref": []}
    bar = tqdm(range(steps), desc="stage 0", disable=not progress)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, lr, min(100, max(1, steps // 10)), st["schedule"])
        losses = stage0_losses(vlm, _stage0_batch(train, aux, tok, st, batch, rng, device), st["aux_weight"], tok,
                               st["loc_sigma"], st["ref_weight"])
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(vlm.parameters(), 1.0)
        opt.step()
        history["step"].append(step), history["loss"].append(losses["total"].item())
        history["lm"].append(losses["lm"].item()), history["aux"].append(losses["aux"].item())
        history["ref"].append(losses["ref"].item())
        bar.set_postfix(lm=f"{history['lm'][-1]:.3f}", aux=f"{history['aux'][-1]:.3f}", ref=f"{history['ref'][-1]:.3f}")
    train_s = time.perf_counter() - t0
    metrics = {}
    if evaluate:
        held = load_scenes(eval_split, preset, cfg.vlm.vision.image_size, root=root, progress=progress)
        metrics = evaluate_vlm(vlm.cpu(), tok, held)
        if st["ground"] > 0:
            from .stage0_eval import ground_metrics

            metrics["ground"] = ground_metrics(vlm, tok, held)
        vlm.to(device)
    settings = {"preset": preset, **{k: st[k] for k in ("steps", "batch", "per_image", "lr", "aux_weight", "pack",
                                                        "loc_init", "loc_sigma", "schedule", "ref_weight",
                                                        "manip", "ground")},
                **({"init": recorded_path(init), "init_settings": start["settings"],
                    "init_sha256": backbone_id(init)["sha256"]} if init is not None else {}),
                "eval_split": eval_split,
                "seed": seed, "train_seconds": train_s,
                "train_seeds": [TRAIN_SEED_START, TRAIN_SEED_START + st["n_train"]],
                "heldout_seeds": [HELDOUT_SEED_START, HELDOUT_SEED_START + st["n_heldout"]],
                "val_seeds": [VAL_SEED_START, VAL_SEED_START + st["n_val"]]}
    path = None
    bad = [k for k, t in vlm.state_dict().items() if t.is_floating_point() and not torch.isfinite(t).all()]
    if save and bad:                                             # never worse: a diverged run replaces nothing
        raise BadInput(f"stage 0 diverged (weights {bad[:3]} hold NaN or inf; last loss {history['loss'][-1]:g}): "
                       "nothing was saved, the earlier stage0.pt stays")
    if save:
        path = save_checkpoint(checkpoint_path(preset, 0, root), 0, vlm, cfg, tok, metrics=metrics,
                               history=history, settings=settings)
        atomic_write_text(path.with_suffix(".json"), json.dumps({"metrics": metrics, "settings": settings,
                                                                 "history": history}, indent=1))
    return {"vlm": vlm, "tokenizer": tok, "config": cfg, "metrics": metrics, "history": history,
            "settings": settings, "path": path}
