"""The eight trained configurations of the paper's tables, as named settings of one code path.

Every variant runs the same two loops (``train/stage1.py``, ``train/stage2.py``); a
:class:`Variant` only says which data stage 1 sees, how that data is lifted, and what
stage 2 keeps. Display names match the rows of the paper's SIMPLER table (its Table 1
and the ablation table; docs/method.md)::

    pi0            pi0 (B)            stage 2 only: stage-0 VLM + a fresh Predictor
    motovla-r      MotoVLA (R)        stage 1 on unlabeled robot video
    motovla-rh     MotoVLA (R + H)    stage 1 on robot and human video (1:1)
    tracks-2d      2D tracks          stage 1 predicts pixel tracks instead of 3D points
    points-32      32 points          n = 32 points per cloud instead of 200
    grid           grid               points on a grid over the whole image, not on the hand/gripper
    cotrain        co-training        stage 2 keeps the point loss on the videos: L = L_points + L_action
    separate       separation         stage 2: a fresh action Predictor beside the frozen dynamics one
    motovla-rh-lto MotoVLA (R + H),   the control of the transfer experiment (docs/experiments.md): stage 1
                   new tasks' videos  on as many robot and human videos, none of the tasks whose motion no
                   left out           labeled task shows (``sim/tasks.py: NEW_MOTIONS``); not the paper's

**separate**, in this version: the stage-1 VLM (which learned from the videos) is kept and
a *fresh* Predictor tower learns the actions; the stage-1 dynamics Predictor is kept frozen
in the checkpoint but is not attended to (the paper's separated predictors share only the
VLM, too); docs/deviations.md. **cotrain** changes stage 2 only, so its stage 1 is MotoVLA (R + H)'s
run (:func:`stage1_variant`), trained once for both rows.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

from ..sim.tasks import NEW_MOTIONS
from ..utils import BadInput


@dataclass(frozen=True)
class Variant:
    name: str                           # the --variant value
    display: str                        # the row name of the paper's table
    stage1: tuple = ("unlabeled", "human")  # datasets of stage 1 (empty: no stage 1, as pi0 (B))
    weights: tuple = (1.0, 1.0)         # mixture weight of each stage-1 dataset (paper: 1:1)
    io: str = "points"                  # stage-1 prediction: "points" (3D, metres) or "tracks2d" (pixels)
    n_points: int | None = None         # points per cloud; None: the model preset's (classroom: 200, as the paper)
    sampling: str = "mask"              # where the points are: "mask" (hand/gripper) or "grid" (whole image)
    cotrain: bool = False               # stage 2 adds the stage-1 point loss on the videos
    separate: bool = False              # stage 2 trains a fresh Predictor tower (the stage-1 one is kept aside)
    shares_stage1: str = ""             # the variant whose stage-1 run this one starts from ("": its own)
    human_pace: float = 1.0             # stage 1 reads the human videos at this many frames per step (1: as
                                        # recorded; `train --human-pace`, an extension: datasets/stage1.py)
    onset_share: float = 0.0            # stage 1 draws this share of each batch at motion onset (0: uniform;
                                        # `train --onset-share`, an extension: datasets/stage1.py, "Motion onset")
    stage1_boxes: bool = False          # stage 1 reads the instruction's box centres beside every point
                                        # (`train --stage1-boxes`, an extension: datasets/stage1.py, "Boxes")
    leave_out: tuple = ()               # tasks whose videos stage 1 does not read (the leave-task-out control)

    @property
    def has_stage1(self) -> bool:
        return bool(self.stage1)


VARIANTS = {v.name: v for v in [
    Variant("pi0", "pi0 (B)", stage1=(), weights=()),
    Variant("motovla-r", "MotoVLA (R)", stage1=("unlabeled",), weights=(1.0,)),
    Variant("motovla-rh", "MotoVLA (R + H)"),
    Variant("tracks-2d", "2D tracks", io="tracks2d"),
    Variant("points-32", "32 points", n_points=32),
    Variant("grid", "grid", sampling="grid"),
    Variant("cotrain", "co-training", cotrain=True, shares_stage1="motovla-rh"),   # stage 1 is (R + H)'s
    Variant("separate", "separation", separate=True),
    Variant("motovla-rh-lto", "MotoVLA (R + H), new tasks' videos left out", leave_out=NEW_MOTIONS),
]}


def get_variant(name: str) -> Variant:
    """The variant called ``name``, or one clear error listing them."""
    if name not in VARIANTS:
        raise BadInput(f"unknown variant {name!r}; expected one of {', '.join(VARIANTS)}")
    return VARIANTS[name]


def with_videos(var: Variant, weights=None, human_pace: float | None = None, onset_share: float | None = None,
                stage1_boxes: bool | None = None) -> Variant:
    """``var`` with other stage-1 mixture ``weights``, human ``pace``, ``onset_share`` and ``stage1_boxes`` where
    given (None: its own); such a run has a folder of its own (``runs.run_name``: ``_w<weights>``, ``_pace<x>``,
    ``_onset<s>``, ``_s1boxes``). A variant without stage 1 (pi0 (B)) is returned as it is: these are stage 1's."""
    if not var.has_stage1:
        return var
    if weights is not None:
        var = replace(var, weights=tuple(float(w) for w in weights))
    if human_pace is not None:
        var = replace(var, human_pace=float(human_pace))
    if onset_share is not None:
        var = replace(var, onset_share=float(onset_share))
    if stage1_boxes is not None:
        var = replace(var, stage1_boxes=bool(stage1_boxes))
    return var


def stage1_variant(var: Variant) -> Variant:
    """The variant whose stage-1 run ``var`` trains and starts from, with ``var``'s mixture weights: ``var``
    itself, or the one it shares stage 1 with (co-training changes stage 2 only: same videos, same loss, so
    its stage 1 *is* MotoVLA (R + H)'s and is trained once for both; ``var``'s human pace too)."""
    if not var.shares_stage1:
        return var
    return replace(get_variant(var.shares_stage1), weights=var.weights, human_pace=var.human_pace,
                   onset_share=var.onset_share, stage1_boxes=var.stage1_boxes)


def variant_help() -> str:
    """The ``--variant`` help text: every name with its display name."""
    return "; ".join(f"{v.name} = {v.display}" for v in VARIANTS.values())
