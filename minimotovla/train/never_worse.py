"""Never-worse checkpoints: a training run that diverged, or ended worse, keeps the checkpoint it would replace.

A stage-1/2 run saves ``stage1.pt`` (or ``stage2*.pt``) with its summary ``.json`` and loss curve ``_loss.png``
(``runs.save_run``), during training and at the end. Before it trains, :func:`set_aside` gives the run's
earlier files, if any, a second name (a hard link): ``stage1.previous.pt``, ``stage1.previous.json``,
``stage1_loss.previous.png``; the run's saves replace the first names only (``utils.atomic_path``). After,
:func:`keep_better` compares the two validation losses (``best_val``, the loss of the weights a policy uses):

- the new run's best or final validation loss is NaN or infinite: it diverged;
- it is worse than the earlier run's by more than :data:`TOLERANCE` (a rerun of the same command differs by
  float rounding only);

then the earlier files go back in place, the new ones are kept beside them as ``*.rejected.*`` (to look at
their loss curve) and :class:`utils.BadInput` says so: one ``error:`` line, exit 2. ``force`` (``train --force``)
takes the new run whatever it is, except a diverged one: NaN weights would not load. Otherwise the earlier
files are removed. A run cut off while training leaves its ``.previous`` files (and, once it has saved, its own checkpoint
under the first name, which ``--resume`` continues); the next run of the same checkpoint compares against them:
they are the last run that finished.
"""
from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

from ..utils import BadInput, read_json

TOLERANCE = 0.02  # relative: a new best validation loss up to 2 % above the earlier one still replaces it


def companions(path) -> list[Path]:
    """The files of a run's checkpoint ``path``: the checkpoint, its summary and its loss curve."""
    path = Path(path)
    return [path, path.with_suffix(".json"), path.with_name(path.stem + "_loss.png")]


def tagged(path: Path, tag: str) -> Path:
    """``stage1.pt`` -> ``stage1.<tag>.pt``."""
    return path.with_name(f"{path.stem}.{tag}{path.suffix}")


def set_aside(path, dist_main: bool = True, resuming: bool = False) -> float | None:
    """Give the earlier run's files at ``path`` the second names ``*.previous.*`` (unless an interrupted run did);
    the earlier run's best validation loss, or None when there is none to keep (no file, or one unreadable).
    ``resuming``: the file at ``path`` is this run's own, cut off (``--resume``), not an earlier run: only the
    ``.previous`` files that run set aside, if any, are an earlier one."""
    path = Path(path)
    if not dist_main:
        return None
    if not tagged(path, "previous").exists():
        if resuming or not path.exists():
            return None
        for p in companions(path):      # a second name for each file: the run's saves replace the first one only
            if p.exists():
                _second_name(p, tagged(p, "previous"))
    return _best_val(tagged(path.with_suffix(".json"), "previous"))


def _second_name(src: Path, dst: Path) -> None:
    """``dst`` holding what ``src`` holds: a hard link (no copy), else a copy (a file system without links)."""
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _best_val(summary: Path) -> float | None:
    """``best_val`` of a run's summary JSON, or None where it is missing or not a finite number."""
    try:
        v = read_json(summary, BadInput, "run summary", dict, allow_nan=True).get("best_val")
    except BadInput:
        return None
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def verdict(best_val: float, final_val: float, previous: float | None, force: bool = False) -> str | None:
    """Why the new run may not replace the earlier one (None: it may)."""
    if not (math.isfinite(best_val) and math.isfinite(final_val)):
        return f"it diverged (validation loss best {best_val:g}, final {final_val:g})"
    if previous is not None and not force and best_val > previous + TOLERANCE * abs(previous):
        return (f"its best validation loss {best_val:.4g} is worse than the {previous:.4g} of the checkpoint "
                "it would replace")
    return None


def keep_better(path, state, previous: float | None, force: bool = False, dist_main: bool = True) -> None:
    """After training: the new run at ``path`` stays, or (see :func:`verdict`) the earlier one comes back and
    BadInput says why. ``state``: the run's ``loop.State``."""
    if not dist_main:
        return
    path = Path(path)
    final = state.history["val_loss"][-1] if state.history["val_loss"] else state.best_val
    why = verdict(state.best_val, final, previous, force)
    if why is None or not path.exists():   # not path: nothing saved (resumed at its last step): the earlier stays
        for p in companions(path):
            if not path.exists() and tagged(p, "previous").exists():
                os.replace(tagged(p, "previous"), p)
            tagged(p, "previous").unlink(missing_ok=True)
        return
    for p in companions(path):
        if p.exists():
            os.replace(p, tagged(p, "rejected"))
        if tagged(p, "previous").exists():
            os.replace(tagged(p, "previous"), p)
    kept = f"the earlier checkpoint {path} was kept" if path.exists() else "nothing was saved"
    raise BadInput(f"this run was not saved: {why}; {kept}, the new run is at {tagged(path, 'rejected').name} "
                   f"beside it{'' if 'diverged' in why else ' (train --force to replace the earlier one anyway)'}")
