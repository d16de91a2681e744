"""Stage 0's held-out accuracy: greedy decoding of answers, boxes, and the metrics.

For every held-out scene (``stage0_data.HELDOUT_SEED_START`` upwards, never
trained on) each question of :func:`stage0_data.questions` is answered greedily with the
exact prefix-LM mask and scored: detection box-centre error (pixels of the
VLM input) and IoU, yes/no accuracy, object-list exact match and F1, overall
and per object (:func:`evaluate`). Beside it, the *blind baseline*
(:func:`evaluate_blind`): the best answer to each prompt that ignores the image,
from the training scenes -- what a model that does not see reaches at best.
"""
from __future__ import annotations

import numpy as np
import torch

from ..model.vlm import images_from_uint8
from .stage0_data import KINDS, MIN_PIXELS, box_to_answer, object_names, questions, words


@torch.no_grad()
def greedy_answers(vlm, tok, images, prompts: list[str], max_new: int, batch: int = 64) -> list[list[int]]:
    """Greedy decoding of answers (ids, without ``<eos>``) for ``prompts`` about ``images`` (B, 3, S, S)."""
    out = []
    for s in range(0, len(prompts), batch):
        out += _greedy(vlm, tok, images[s:s + batch], prompts[s:s + batch], max_new)
    return out


def _greedy(vlm, tok, images, prompts, max_new):
    vision = vlm.encode_image(images)                                  # (B, P, Dv): once, not per step
    tokens, valid = tok.encode_prefix(prompts)
    ar = torch.zeros_like(tokens)
    B = len(prompts)
    lengths, answers, done = valid.sum(1), [[] for _ in range(B)], torch.zeros(B, dtype=torch.bool)
    for _ in range(max_new):
        logits = vlm(images, tokens, ar, valid, vision=vision)         # (B, T, V)
        nxt = logits[torch.arange(B), lengths - 1].argmax(-1)          # (B,)
        for b in range(B):
            if not done[b]:
                done[b] = bool(nxt[b] == tok.eos_id)
                if not done[b]:
                    answers[b].append(int(nxt[b]))
        if done.all():
            break
        tokens = torch.cat([tokens, torch.full((B, 1), tok.pad_id)], 1)
        valid = torch.cat([valid, torch.zeros(B, 1, dtype=torch.bool)], 1)
        ar = torch.cat([ar, torch.ones(B, 1, dtype=torch.long)], 1)
        tokens[torch.arange(B), lengths], valid[torch.arange(B), lengths], ar[torch.arange(B), lengths] = nxt, True, 1
        lengths = lengths + 1
    return answers


def parse_box(ids, tok):
    """The first four location tokens of an answer -> box (y0, x0, y1, x1) in [0, 1] (bin centres), or None."""
    locs = [int(i) - tok.loc0 for i in ids if tok.is_loc(i)][:4]
    return None if len(locs) < 4 else (np.asarray(locs, np.float64) + 0.5) / tok.n_loc


def box_iou(a, b) -> float:
    ih = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iw = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ih * iw
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def evaluate(vlm, tok, scenes: dict, max_list_len: int = 32) -> dict:
    """Accuracy on ``scenes`` (held-out): detection centre error (pixels of the VLM input and
    of the render), box IoU, yes/no accuracy, object-list exact match and F1; ``per_object``."""
    was_training = vlm.training
    vlm.eval()
    images = images_from_uint8(scenes["rgb"])
    res = {}
    for kind, max_new in (("detect", 8), ("exists", 2), ("list", max_list_len)):
        sub = _all_questions(scenes, tok, kind)
        preds = greedy_answers(vlm, tok, images[[q[0] for q in sub]], [q[2] for q in sub], max_new)
        res[kind] = (sub, preds)
    vlm.train(was_training)
    return score(res, tok, scenes)


def _all_questions(scenes, tok, kind):
    """Every question of ``kind`` about ``scenes``: (scene, kind, prompt, answer, object index)."""
    return [(i, *q) for i in range(len(scenes["seeds"])) for q in questions(scenes, i, tok.n_loc) if q[0] == kind]


def score(res: dict, tok, scenes: dict) -> dict:
    """The metrics of answers ``res`` = {kind: (questions, predicted ids)} (see :func:`evaluate`)."""
    return {**_detect_metrics(*res["detect"], tok, scenes), **_exists_metrics(*res["exists"], tok),
            **_list_metrics(*res["list"], tok), "n_scenes": int(len(scenes["seeds"])),
            "per_object": _per_object(res, tok, scenes)}


def _per_object(res, tok, scenes) -> dict:
    """Detection (n, centre error mean/median px, IoU>0.5) and yes/no accuracy of each object."""
    out = {}
    for j, name in enumerate(object_names()):
        det = [(q, p) for q, p in zip(*res["detect"]) if q[4] == j]
        ex = [(q, p) for q, p in zip(*res["exists"]) if q[4] == j]
        m = _detect_metrics([q for q, _ in det], [p for _, p in det], tok, scenes) if det else {}
        out[name] = {"detect_n": len(det), "centre_err_px": m.get("detect_centre_err_px", float("nan")),
                     "centre_err_median_px": m.get("detect_centre_err_median_px", float("nan")),
                     "iou50": m.get("detect_iou50", float("nan")),
                     "exists_acc": _exists_metrics([q for q, _ in ex], [p for _, p in ex], tok)["exists_acc"]}
    return out


# ----------------------------------------------------------------------------- the blind baseline
def blind_answers(train: dict, n_loc: int) -> dict:
    """The best image-blind answer to every prompt, from the training scenes: the majority
    yes/no per object, the per-coordinate median box per object, and the constant object
    list with the best training F1. What a model that ignores the image can reach at best."""
    names, ans = object_names(), {}
    qs = [q for i in range(len(train["seeds"])) for q in questions(train, i, n_loc)]
    for j, name in enumerate(names):
        yes = [q[2] == "yes" for q in qs if q[0] == "exists" and q[3] == j]
        ans[f"is there a {words(name)}"] = "yes" if yes and np.mean(yes) > 0.5 else "no"
        vis = train["pixels"][:, j] >= MIN_PIXELS
        box = np.median(train["boxes"][vis, j], 0) if vis.any() else np.array([0.4, 0.4, 0.6, 0.6])
        ans[f"detect {words(name)}"] = f"{box_to_answer(box, n_loc)} {words(name)}"
    ans["list objects"] = _best_constant_list([q[2] for q in qs if q[0] == "list"])
    return ans


def _best_constant_list(answers: list[str]) -> str:
    """The object list (most frequent objects first, cut where F1 peaks) best on ``answers``."""
    sets = [set(s.strip() for s in a.split(";") if s.strip()) for a in answers]
    order = [words(o) for o in object_names()]
    freq = sorted(order, key=lambda n: -sum(n in s for s in sets))
    best = max(range(len(freq) + 1), key=lambda k: np.mean([_f1(set(freq[:k]), s) for s in sets]))
    return " ; ".join(n for n in order if n in freq[:best])


def _f1(got: set, true: set) -> float:
    return 1.0 if not true and not got else 2 * len(true & got) / max(1, len(true) + len(got))


def evaluate_blind(train: dict, scenes: dict, tok) -> dict:
    """:func:`evaluate`'s metrics for the blind answers of :func:`blind_answers`."""
    ans = blind_answers(train, tok.n_loc)
    res = {}
    for kind in KINDS:
        sub = _all_questions(scenes, tok, kind)
        res[kind] = (sub, [tok.encode(ans[q[2]]) for q in sub])
    return score(res, tok, scenes)


# ----------------------------------------------------------------------------- metrics
def _detect_metrics(sub, preds, tok, scenes):
    S, R = scenes["rgb"].shape[1], int(scenes["render_size"][0])
    errs, ious, missing = [], [], 0
    for (i, _, _, _, j), ids in zip(sub, preds):
        box = parse_box(ids, tok)
        if box is None:
            missing += 1
            continue
        true = scenes["boxes"][i, j]
        centre_err = np.hypot((box[0] + box[2] - true[0] - true[2]) / 2, (box[1] + box[3] - true[1] - true[3]) / 2)
        errs.append(centre_err)
        ious.append(box_iou(box, true))
    errs = np.asarray(errs) if errs else np.full(1, np.nan)
    return {"detect_n": len(sub), "detect_no_box": missing,
            "detect_centre_err_px": float(np.mean(errs) * S), "detect_centre_err_median_px": float(np.median(errs) * S),
            "detect_centre_err_render_px": float(np.mean(errs) * R),
            "detect_iou": float(np.mean(ious)) if ious else float("nan"),
            "detect_iou50": float(np.mean(np.asarray(ious) > 0.5)) if ious else float("nan")}


def _exists_metrics(sub, preds, tok):
    ok = [tok.decode(ids) == ans for (_, _, _, ans, _), ids in zip(sub, preds)]
    return {"exists_n": len(sub), "exists_acc": float(np.mean(ok)) if ok else float("nan")}


def _list_metrics(sub, preds, tok):
    exact, f1s = [], []
    for (_, _, _, ans, _), ids in zip(sub, preds):
        true = set(s.strip() for s in ans.split(";") if s.strip())
        got = set(s.strip() for s in tok.decode(ids).split(";") if s.strip())
        exact.append(true == got)
        f1s.append(_f1(got, true))
    return {"list_n": len(sub), "list_exact": float(np.mean(exact)) if exact else float("nan"),
            "list_f1": float(np.mean(f1s)) if f1s else float("nan")}


# ----------------------------------------------------------------------------- grounding (paraphrase.py)
GROUND_MAX_NEW = 6   # tokens of a ``ground`` answer at most ("green cube ; yellow cube" is 5)


def ground_metrics(vlm, tok, scenes: dict) -> dict:
    """How often ``ground <instruction>`` names the task's object and target, for every task's instructions
    of each template split (``train``: the phrasings stage 0 learned, the table's own among them; ``heldout``:
    never trained on), asked about the held-out scenes' images in turn (the answer does not depend on them)."""
    from ..sim import TASKS
    from .paraphrase import SPLITS, paraphrases, parse_ground

    was_training = vlm.training
    vlm.eval()
    images = images_from_uint8(scenes["rgb"])
    out = {}
    for split in SPLITS:
        asked = [(t, s) for t in TASKS for s in paraphrases(t, split)]
        ids = greedy_answers(vlm, tok, images[np.arange(len(asked)) % len(images)], [f"ground {s}" for _, s in asked],
                             GROUND_MAX_NEW)
        right = [parse_ground(tok.decode(a)) == (TASKS[t].obj, TASKS[t].target) for (t, _), a in zip(asked, ids)]
        out[f"{split}_exact"] = float(np.mean(right))
        out[f"{split}_n"] = len(right)
        out[f"{split}_wrong"] = [s for (_, s), r in zip(asked, right) if not r]
    vlm.train(was_training)
    return out
