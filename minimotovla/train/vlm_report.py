"""``python -m minimotovla vlm-report CHECKPOINT [--json PATH]``: what a stage-0 VLM sees.

On the checkpoint's held-out scenes (``stage0_data.HELDOUT_SEED_START`` ...), beside the
*blind baseline* (the best image-free answer to each prompt, from the training scenes;
:func:`stage0_eval.blind_answers`):

- yes/no accuracy, object-list F1 and exact match, box-centre error (mean and median,
  pixels of the VLM input), fraction of boxes with IoU > 0.5, and the same per object;
- a *frozen-feature probe*: the VLM is frozen, the prompt ``detect <object>`` goes in
  with the image (prefix-LM: the image tokens see the prompt), and a small head on the
  final image tokens (:class:`PositionProbe`) is trained briefly on training scenes to
  regress the named object's box centre; its held-out error, overall and per object,
  says whether the features locate the object the prompt names.

The table is printed, then the JSON (also written to ``--json``). Given several
checkpoints or saved report JSONs (e.g. one per training seed), it also prints the
spread: mean, standard deviation, min and max of every figure (:func:`spread`).
Every argument is checked before any work: each path must exist and be a stage-0
checkpoint or a saved report.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..model import count_parameters
from ..model.vlm import images_from_uint8
from ..utils import BadInput, atomic_write_text, check_int, check_writable_file, recorded_path
from . import stage0_data as s0
from . import stage0_eval as ev
from .checkpoint import load_stage0

TARGETS = {"exists_acc": (">=", 0.95), "list_f1": (">=", 0.95), "detect_centre_err_median_px": ("<=", 4.0),
           "detect_centre_err_px": ("<=", 7.0), "detect_iou50": (">=", 0.5), "probe_median_px": ("<=", 3.0)}
TABLE = ("exists_acc", "list_f1", "list_exact", "detect_centre_err_px", "detect_centre_err_median_px",
         "detect_iou50", "detect_no_box")
MAX_PROBE_SCENES, MAX_PROBE_STEPS, MAX_THREADS = 100_000, 100_000, 256
REPORT_KEYS = {"checkpoint", "image_size", "n_heldout_scenes", "table", "per_object", "targets", "image_tokens"}


# ----------------------------------------------------------------------------- the probe
class PositionProbe(nn.Module):
    """Soft-argmax over the image tokens: each token scores itself (linear) and proposes a
    position (its grid cell's centre + a linear offset); the output is the score-weighted
    mean of the proposals, (y, x) in [0, 1]."""

    def __init__(self, width: int, grid: int):
        super().__init__()
        self.score, self.offset = nn.Linear(width, 1), nn.Linear(width, 2)
        r = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid
        centres = torch.stack(torch.meshgrid(r, r, indexing="ij"), -1).reshape(grid * grid, 2)  # (P, 2) row-major
        self.register_buffer("centres", centres, persistent=False)
        self.grid = grid

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h (M, P, D) frozen image-token features -> (M, 2)."""
        w = self.score(h).squeeze(-1).softmax(-1)                      # (M, P)
        pos = self.centres + self.offset(h) / self.grid                # (M, P, 2)
        return (w[..., None] * pos).sum(1)


def detect_prompts(scenes: dict, max_scenes: int | None = None):
    """(scene index, object index, prompt, box centre (y, x)) for every visible object."""
    out = []
    n = len(scenes["seeds"]) if max_scenes is None else min(len(scenes["seeds"]), max_scenes)
    for i in range(n):
        for j, name in enumerate(s0.object_names()):
            if scenes["pixels"][i, j] >= s0.MIN_PIXELS:
                y0, x0, y1, x1 = scenes["boxes"][i, j]
                out.append((i, j, f"detect {s0.words(name)}", ((y0 + y1) / 2, (x0 + x1) / 2)))
    return out


@torch.no_grad()
def probe_features(vlm, tok, scenes: dict, items, batch: int = 64) -> torch.Tensor:
    """The frozen VLM's final image-token states for each (image, prompt) of ``items``: (M, P, D)."""
    vlm.eval()
    images = images_from_uint8(scenes["rgb"])
    P, out = vlm.cfg.vision.n_patches, []
    for s in range(0, len(items), batch):
        part = items[s:s + batch]
        tokens, valid = tok.encode_prefix([it[2] for it in part])
        out.append(vlm.hidden(images[[it[0] for it in part]], tokens, None, valid)[:, :P])  # (b, P, D)
    return torch.cat(out) if out else torch.zeros(0, P, vlm.cfg.width)


def train_probe(feats, target, grid: int, steps: int = 400, lr: float = 3e-3, seed: int = 0) -> PositionProbe:
    """Fit a :class:`PositionProbe` (L1 loss, Adam, full batch, cosine learning rate) on frozen features."""
    torch.manual_seed(seed)
    probe = PositionProbe(feats.shape[-1], grid)
    opt = torch.optim.Adam(probe.parameters(), lr=lr)
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1 + np.cos(np.pi * step / steps))
        loss = (probe(feats) - target).abs().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return probe


def run_probe(vlm, tok, train: dict, held: dict, max_train_scenes: int = 300, steps: int = 400) -> dict:
    """Train the probe on training scenes, report held-out centre error (px of the VLM input)
    overall and per object, beside the blind one (each object's median training centre)."""
    S, grid = held["rgb"].shape[1], vlm.cfg.vision.image_size // vlm.cfg.vision.patch_size
    tr, te = detect_prompts(train, max_train_scenes), detect_prompts(held)
    y_tr = torch.tensor([it[3] for it in tr], dtype=torch.float32).reshape(-1, 2)     # (M, 2)
    y_te = torch.tensor([it[3] for it in te], dtype=torch.float32).reshape(-1, 2)
    probe = train_probe(probe_features(vlm, tok, train, tr), y_tr, grid, steps)
    with torch.no_grad():
        err = ((probe(probe_features(vlm, tok, held, te)) - y_te).norm(dim=-1) * S).numpy()   # (M_te,)
    obj_tr, obj_te = np.array([it[1] for it in tr], int), np.array([it[1] for it in te], int)
    blind = {j: np.median(y_tr[obj_tr == j].numpy(), 0) if (obj_tr == j).any() else np.full(2, 0.5)
             for j in range(len(s0.object_names()))}
    blind_err = np.array([np.hypot(*(y_te[k].numpy() - blind[j])) * S for k, j in enumerate(obj_te)])
    per = {name: {"n": int((obj_te == j).sum()), "median_px": _med(err[obj_te == j]),
                  "blind_median_px": _med(blind_err[obj_te == j])} for j, name in enumerate(s0.object_names())}
    return {"median_px": _med(err), "mean_px": float(err.mean()) if len(err) else float("nan"),
            "blind_median_px": _med(blind_err), "n_train": len(tr), "n_heldout": len(te), "per_object": per}


def _med(x) -> float:
    return float(np.median(x)) if len(x) else float("nan")


# ----------------------------------------------------------------------------- the report
def report_from(vlm, tok, train: dict, held: dict, probe_scenes: int = 300, probe_steps: int = 400,
                model_metrics: dict | None = None) -> dict:
    """The held-out table of a VLM in memory: model beside blind, per object, the probe, targets met.
    ``model_metrics``: :func:`stage0_eval.evaluate` of this VLM on ``held`` if already computed."""
    model = dict(model_metrics) if model_metrics is not None else ev.evaluate(vlm, tok, held)
    if model["n_scenes"] != len(held["seeds"]) or "per_object" not in model:
        raise ValueError("model_metrics are not stage0_eval.evaluate's on these held-out scenes")
    blind = ev.evaluate_blind(train, held, tok)
    probe = run_probe(vlm, tok, train, held, probe_scenes, probe_steps)
    model["probe_median_px"], blind["probe_median_px"] = probe["median_px"], probe["blind_median_px"]
    per = {name: {"model": model["per_object"][name], "blind": blind["per_object"][name],
                  "probe": probe["per_object"][name]} for name in s0.object_names()}
    table = {k: {"model": model[k], "blind": blind[k]} for k in (*TABLE, "probe_median_px")}
    return {"checkpoint": "(in memory)", "image_size": int(held["rgb"].shape[1]), "n_heldout_scenes": model["n_scenes"],
            "table": table, "per_object": per, "probe": probe, "targets": _targets(model, probe),
            "vlm_parameters": count_parameters(vlm), "image_tokens": vlm.cfg.vision.n_patches}


def vlm_report(path, probe_scenes: int = 300, probe_steps: int = 400, root=None, split: str = "heldout") -> dict:
    """The held-out table of a stage-0 checkpoint (see the module docstring); ``split="val"``: the
    same table on the validation scenes, where settings are chosen."""
    vlm, tok, cfg, ckpt = load_stage0(path)
    preset = _preset_of(ckpt, path)
    S = cfg.vlm.vision.image_size
    train = s0.load_scenes("train", preset, S, root=root, progress=False)
    held = s0.load_scenes(split, preset, S, root=root, progress=False)
    r = report_from(vlm, tok, train, held, probe_scenes, probe_steps)
    return {**r, "checkpoint": recorded_path(path), "preset": preset, "split": split, "settings": ckpt.get("settings", {}),
            "git_revision": ckpt.get("git_revision")}


def _preset_of(ckpt: dict, path) -> str:
    settings = ckpt.get("settings") if isinstance(ckpt.get("settings"), dict) else {}
    preset = settings.get("preset", "classroom")
    try:
        s0.stage0_settings(preset)
    except ValueError as exc:
        raise BadInput(f"checkpoint {path} names a preset without stage-0 scenes ({exc})") from exc
    return preset


def _targets(model: dict, probe: dict) -> dict:
    """Each target: met or not (every probe object must meet the probe target too)."""
    ok = {k: bool(model[k] >= v if op == ">=" else model[k] <= v) for k, (op, v) in TARGETS.items()}
    ok["probe_every_object"] = all(p["median_px"] <= TARGETS["probe_median_px"][1]
                                   for p in probe["per_object"].values() if p["n"])
    ok["every_object_detected"] = all(m["iou50"] > 0 for m in model["per_object"].values() if m["detect_n"])
    return ok


def format_table(r: dict) -> str:
    lines = [f"stage-0 VLM report: {r['checkpoint']}  ({r.get('preset', '-')}, {r['n_heldout_scenes']} held-out scenes, "
             f"{r['image_size']}-px input, {r['image_tokens']} image tokens)", "",
             f"{'metric':<30}{'model':>10}{'blind':>10}"]
    lines += [f"  {k:<28}{v['model']:>10.3f}{v['blind']:>10.3f}" for k, v in r["table"].items()]
    lines += ["", f"{'object':<14}{'n':>4}{'centre med':>11}{'(blind)':>9}{'IoU>.5':>8}{'(blind)':>9}"
              f"{'yes/no':>8}{'(blind)':>9}{'probe med':>10}{'(blind)':>9}"]
    for name, d in r["per_object"].items():
        m, b, p = d["model"], d["blind"], d["probe"]
        lines.append(f"  {name:<12}{m['detect_n']:>4}{m['centre_err_median_px']:>11.2f}{b['centre_err_median_px']:>9.2f}"
                     f"{m['iou50']:>8.2f}{b['iou50']:>9.2f}{m['exists_acc']:>8.3f}{b['exists_acc']:>9.3f}"
                     f"{p['median_px']:>10.2f}{p['blind_median_px']:>9.2f}")
    lines += ["", "targets met: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in r["targets"].items())]
    return "\n".join(lines)


def spread(reports: list[dict]) -> dict:
    """Mean, std, min, max over ``reports`` (e.g. training seeds) of every table figure, for model and blind."""
    out = {}
    for k in reports[0]["table"]:
        for who in ("model", "blind"):
            v = np.array([r["table"][k][who] for r in reports], np.float64)
            out[f"{k}/{who}"] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                                 "max": float(v.max()), "values": v.tolist()}
    return out


def format_spread(sp: dict, n: int) -> str:
    lines = [f"spread over {n} reports", f"{'figure':<40}{'mean':>9}{'std':>9}{'min':>9}{'max':>9}"]
    lines += [f"  {k:<38}{v['mean']:>9.3f}{v['std']:>9.3f}{v['min']:>9.3f}{v['max']:>9.3f}" for k, v in sp.items()]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line
def load_report(path) -> dict:
    """A saved report (``--json`` of one checkpoint), checked to hold a table of model and blind figures."""
    try:
        r = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BadInput(f"report {path} is not a readable JSON file ({exc})") from exc
    table = r.get("table") if isinstance(r, dict) else None
    if not isinstance(table, dict) or not table or not all(
            isinstance(v, dict) and {"model", "blind"} <= set(v) for v in table.values()):
        raise BadInput(f"report {path} is not a saved vlm-report of one checkpoint (no table of model/blind figures)")
    missing = sorted(REPORT_KEYS - set(r))
    if missing:
        raise BadInput(f"report {path} lacks {missing}")
    return r


def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", nargs="+",
                        help="stage-0 checkpoint(s) (outputs/checkpoints/<preset>/stage0.pt) or saved report .json(s); "
                             "with several, also their spread")
    parser.add_argument("--json", default=None, help="also write the JSON here")
    parser.add_argument("--force", action="store_true",
                        help="--json may replace a file of the project's own data "
                             "(a checkpoint, episode or manifest); never an input")
    parser.add_argument("--probe-scenes", type=int, default=300, help="training scenes for the frozen-feature probe")
    parser.add_argument("--probe-steps", type=int, default=400, help="optimiser steps of the probe")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--split", default="heldout", choices=["heldout", "val"],
                        help="scenes of the table: heldout (reported) or val (where settings are chosen)")


def check_args(args) -> list:
    """Every argument before any work: the loaded reports and checked checkpoint paths, in order."""
    check_int("--probe-scenes", args.probe_scenes, 1, MAX_PROBE_SCENES)
    check_int("--probe-steps", args.probe_steps, 1, MAX_PROBE_STEPS)
    check_int("--threads", args.threads, 1, MAX_THREADS)
    if args.json:
        check_writable_file(args.json, "--json", inputs=args.checkpoint, force=args.force)
    items = []
    for item in args.checkpoint:
        path = Path(item)
        if not path.is_file():
            raise BadInput(f"{item}: not found (or not a file); give a stage-0 checkpoint or a saved report .json")
        if path.suffix == ".json":
            items.append(load_report(path))
        else:
            _, _, _, ckpt = load_stage0(path)          # exists, loads, is stage 0, fits the VLM
            _preset_of(ckpt, path)
            items.append(path)
    return items


def main(args) -> int:
    items = check_args(args)
    torch.set_num_threads(args.threads)
    reports = [it if isinstance(it, dict) else vlm_report(it, args.probe_scenes, args.probe_steps, split=args.split)
               for it in items]
    for r in reports:
        print(format_table(r), end="\n\n")
    r = reports[0] if len(reports) == 1 else {"reports": reports, "spread": spread(reports)}
    if len(reports) > 1:
        print(format_spread(r["spread"], len(reports)), end="\n\n")
    print(json.dumps(r, indent=1))
    if args.json:
        atomic_write_text(args.json, json.dumps(r, indent=1))
    return 0
