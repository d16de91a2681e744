"""Presets and the one smoke switch.

Every loop in the project (training steps, dataset sizes, evaluation episodes)
is sized by a *preset*:

- ``tiny``      : unit tests, seconds.
- ``smoke``     : CI notebooks; selected by the environment variable
                  ``MINIMOTOVLA_SMOKE=1`` (``make test`` sets it). Every
                  notebook runs in well under a minute.
- ``classroom`` : the default; the real (small) result a student should see.
- ``long``      : the classroom data, model, stage 0 and stage 1, with a longer
                  stage 2 (``train/stage2.py: STAGE2``); where a table has no
                  ``long`` row it uses the classroom one (:data:`BASE`), and the
                  datasets, lifted clouds and stage-0 backbone are the classroom
                  ones on disk. Its runs live in ``checkpoints/long/``.
- ``frozen``    : the classroom model, stage 0, stage 1 and its videos; stage 2
                  trains on 150 labeled demos per task instead of 50 (the
                  classroom's first; ``sim/generate.py: LABELED``), keeps the
                  VLM frozen, computes its KV cache of every training frame
                  once (``train/prefix_cache.py``) and trains the Predictor alone
                  for 24000 steps of 64, sixteen times the samples of ``long``,
                  in about 30-40 min per policy. Runs in ``checkpoints/frozen/``.

Modules keep their own preset tables (e.g. a dict ``{"tiny": ..., "smoke":
..., "classroom": ...}``) and ask :func:`current_preset` which one to use.
"""
from __future__ import annotations

import os

SMOKE_ENV = "MINIMOTOVLA_SMOKE"  # set to 1 to select the smoke preset everywhere
PRESET_ENV = "MINIMOTOVLA_PRESET"  # optional explicit preset name (overrides the smoke switch)
PRESETS = ("tiny", "smoke", "classroom", "long", "frozen")
# a preset that shares another's data: tables without a row of their own use that one's
BASE = {"long": "classroom", "frozen": "classroom"}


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
