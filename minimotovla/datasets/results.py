"""Evaluation results on disk: rollouts and the predictions made along them.

Written by evaluation, read by the viewer (``python -m minimotovla view RESULTS``)::

    RESULTS/<model>/ep_XXXXX.npz        a rollout (an Episode file, ``save_episode``)
    RESULTS/<model>/ep_XXXXX.pred.npz   its predictions (:func:`save_predictions`), optional:
        steps       (S,) int         frames at which the model predicted
        pred_points (S, c, n, 3)     predicted future point clouds, camera frame
        pred_q      (S, c, 7)        predicted end-effector poses, q's convention (base frame)
    RESULTS/results.json             optional (marks the folder as results even without predictions)

A predictions file is an ``.npz`` with JSON metadata (``{"model": name}``),
written and read by ``datasets/npz.py`` / ``datasets/npz.py`` like episodes and
point clouds.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .npz import load_npz, save_npz

PRED_SUFFIX = ".pred.npz"
# the arrays: (dtype kinds, number of axes), checked from the .npy headers before decompressing (datasets/npz.py)
ARRAY_RULES = {"steps": ("iu", 1), "pred_points": ("fiu", 4), "pred_q": ("fiu", 3)}


class ResultsError(ValueError):
    """A missing, corrupt or inconsistent results or predictions file."""


def save_predictions(path, steps=None, pred_points=None, pred_q=None, model: str = "") -> Path:
    """Write a rollout's predictions beside it (``ep_XXXXX.pred.npz``) atomically.

    ``pred_points`` (S, c, n, 3) camera frame; ``pred_q`` (S, c, 7) in q's convention;
    ``steps`` (S,) the frames they were predicted at (default 0..S-1)."""
    arrays = {k: np.asarray(v) for k, v in (("pred_points", pred_points), ("pred_q", pred_q)) if v is not None}
    if not arrays:
        raise ResultsError("save_predictions needs pred_points and/or pred_q")
    S = {len(v) for v in arrays.values()}
    if len(S) != 1:
        raise ResultsError(f"pred_points and pred_q must have the same number of steps, got {sorted(S)}")
    arrays["steps"] = np.arange(S.pop()) if steps is None else np.asarray(steps, dtype=np.int64)
    return save_npz(path, {"model": model}, arrays)


def load_predictions(path) -> dict:
    """Arrays of a ``.pred.npz`` file (``steps`` and ``pred_points`` and/or ``pred_q``) plus ``model``."""
    out, meta = load_npz(path, ResultsError, "predictions", ARRAY_RULES)
    out["model"] = str(meta.get("model", ""))
    if "pred_points" not in out and "pred_q" not in out:
        raise ResultsError(f"predictions file {path} holds neither pred_points nor pred_q")
    _check_predictions(path, out)
    return out


def _check_predictions(path, out: dict) -> None:
    """Shapes (S, c, n, 3) / (S, c, 7) / (S,), numeric and finite; else ResultsError naming the file."""
    extra = sorted(set(out) - {"steps", "pred_points", "pred_q", "model"})
    if extra or "steps" not in out:
        raise ResultsError(f"predictions file {path} has unexpected fields {extra} or no steps")
    S = len(out["steps"]) if np.ndim(out["steps"]) == 1 else None
    rules = {"pred_points": (4, 3), "pred_q": (3, 7)}
    for name, (ndim, last) in rules.items():
        a = out.get(name)
        if a is None:
            continue
        if a.dtype.kind not in "fiu" or a.ndim != ndim or a.shape[-1] != last or len(a) != S:
            raise ResultsError(f"predictions file {path}: {name} has shape {a.shape} {a.dtype}, expected "
                               f"{ndim} axes ending in {last} with one row per step (S={S})")
        if not np.all(np.isfinite(a)):
            raise ResultsError(f"predictions file {path}: {name} contains NaN or inf")
    if out["steps"].dtype.kind not in "iu":
        raise ResultsError(f"predictions file {path}: steps must be integers, got {out['steps'].dtype}")
