"""Presets and the one smoke switch.

Every loop in the project (training steps, dataset sizes, evaluation episodes) is sized by a
*preset*; :func:`current_preset` says which one is in force.

============= ============================================== =============================================
preset        what it is for                                 what differs
============= ============================================== =============================================
``tiny``      unit tests                                     the tiny network (``model/config.py``), seconds
``smoke``     CI notebooks (``MINIMOTOVLA_SMOKE=1``,         the classroom network, a few steps of
              ``make test``)                                 everything, each notebook in under a minute
``classroom`` the default: ``make demo``, the notebooks      the real (small) result a student should see:
                                                             stage 2 on the frozen VLM's KV cache with
                                                             stage 0's boxes, 2000 x 256 in bf16, the rate
                                                             decayed by a cosine (``train/stage2.py``)
``long``      historical: the runs in ``results/archive/``   the classroom's data and stage 1; the earlier
              and ``results/readout/``                       classroom stage 2 (600 x 32, everything
                                                             training) five times as long
``frozen``    the headline experiment                        the classroom's data and stage 1; stage 2 on 150
              (``results/experiment/frozen150_boxes/``)      demos per task (``sim/generate.py: LABELED``),
                                                             the VLM frozen, its KV cache computed once,
                                                             6000 x 256 samples in bf16 mixed precision at a
                                                             constant rate, stage 0's boxes in the state
``transfer``  the transfer experiment (docs/experiments.md)  the classroom's network and 50 labeled demos
                                                             per task, its own backbone (``data/stage0_
                                                             transfer.pt``); stage 1 on 200 videos
                                                             per task (``sim/generate.py: VIDEOS``), half at
                                                             motion onset, the boxes in its state; stage 2
                                                             as ``frozen``'s
============= ============================================== =============================================

Modules keep their own preset tables (a dict ``{"tiny": ..., "smoke": ..., "classroom": ...}``) and
look their row up with :func:`pick`. ``long``, ``frozen`` and ``transfer`` share the classroom's data, lifted clouds,
stage-0 backbone (``transfer``: its own) and network: a table without a row of their own gives the classroom's
(:data:`BASE`), and their runs live in ``checkpoints/<preset>/``. The model presets (``tiny``,
``classroom``, ``paper``) are ``model/config.py``'s; ``RUN_TO_MODEL`` there maps each run preset to one.
"""
from __future__ import annotations

import os

SMOKE_ENV = "MINIMOTOVLA_SMOKE"  # set to 1 to select the smoke preset everywhere
PRESET_ENV = "MINIMOTOVLA_PRESET"  # optional explicit preset name (overrides the smoke switch)
PRESETS = ("tiny", "smoke", "classroom", "long", "frozen", "transfer")
# a preset that shares another's data: tables without a row of their own use that one's
BASE = {"long": "classroom", "frozen": "classroom", "transfer": "classroom"}


def is_smoke() -> bool:
    """True when the smoke switch ``MINIMOTOVLA_SMOKE`` is on (1/true/yes)."""
    return os.environ.get(SMOKE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def current_preset() -> str:
    """The preset in force: ``$MINIMOTOVLA_PRESET`` if set, else smoke/classroom."""
    explicit = os.environ.get(PRESET_ENV, "").strip()
    if explicit:
        return check_preset(explicit)
    return "smoke" if is_smoke() else "classroom"


def check_preset(name: str) -> str:
    """Return ``name`` if it is a known preset, else raise a clear ValueError."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return name


def data_preset(name: str | None = None) -> str:
    """The preset whose datasets, lifted clouds and stage-0 backbone ``name`` uses (``long`` -> ``classroom``)."""
    name = check_preset(name or current_preset())
    return BASE.get(name, name)


def pick(table: dict, preset: str | None = None):
    """Look up ``table[preset]`` (default: the current preset; a preset without a row of its own
    falls back to its :data:`BASE`) with a clear error."""
    preset = check_preset(preset or current_preset())
    if preset not in table and BASE.get(preset) in table:
        return table[BASE[preset]]
    if preset not in table:
        raise ValueError(f"preset {preset!r} not defined here; available: {', '.join(table)}")
    return table[preset]
