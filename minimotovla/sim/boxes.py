"""Where a task's objects are in the camera image: the box centres g that "boxes in the state" adds.

The simulator's answer to the question a detector is trained to answer (``train/grounding.py``):
each object's true centre projected by the episode's camera, as a fraction of the image (pixel
centres at +0.5, as box edges count them)::

    centres[t, j] = [cy, cx]  of object BOX_OBJECTS[j] at frame t          (T, J, 2); NaN: not on the table
    g_t           = [cy_obj, cx_obj, cy_target, cx_target]                  (4,); CENTRE where a task has no
                                                                                  target or the object is absent
    state part    = (g_t - CENTRE) / SCALE

An absent object is parked out of sight on the floor (``scene.parking_spot``), so "on the table" is
its centre above half the floor's depth. Stage 2 reads g with the proprioception; stage 1 with boxes
reads it beside every point (``datasets/stage1.py``, "Boxes").

:func:`swap_task` picks the *other* task a scene allows, for the instruction-sensitivity probe: a
swapped instruction names objects that are there, so its boxes point at something real.
"""
from __future__ import annotations

import numpy as np

from ..geometry import project_world
from .scene import FLOOR_Z, OBJECTS
from .tasks import TASKS

N_BOX = 4                      # numbers g_t adds to a state
CENTRE, SCALE = 0.5, 0.25      # g is normalised as (g - CENTRE) / SCALE
BOX_OBJECTS = tuple(OBJECTS)   # the order of the objects in ``centres``


def object_centres(body_names, body_pos: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   image_size: tuple[int, int]) -> np.ndarray:
    """(T, J, 2) [cy, cx] in [0, 1] of every object of :data:`BOX_OBJECTS` at every frame; NaN where the
    object is not on the table (or not in ``body_names``). ``body_pos``: (T, B, 3) world positions."""
    H, W = image_size
    out = np.full((len(body_pos), len(BOX_OBJECTS), 2), np.nan)
    for j, name in enumerate(BOX_OBJECTS):
        if name not in body_names:
            continue
        pos = body_pos[:, list(body_names).index(name)]                         # (T, 3)
        uv, _ = project_world(pos, K, T_world_cam)                               # (T, 2) (u, v)
        there = pos[:, 2] > FLOOR_Z / 2                                          # (T,) parked ones lie on the floor
        out[there, j, 0], out[there, j, 1] = (uv[there, 1] + 0.5) / H, (uv[there, 0] + 0.5) / W
    return out


def task_box(centres: np.ndarray, task) -> np.ndarray:
    """g of ``task`` (a Task or its name) from ``centres`` (..., J, 2): (..., 4), CENTRE where the task has no
    target or its object is not on the table."""
    task = TASKS[task] if isinstance(task, str) else task
    g = np.full(centres.shape[:-2] + (N_BOX,), CENTRE)
    for k, name in enumerate((task.obj, task.target)):
        if name is not None:
            c = centres[..., BOX_OBJECTS.index(name), :]                          # (..., 2)
            g[..., 2 * k:2 * k + 2] = np.where(np.isnan(c), CENTRE, c)
    return g


def on_table(centres_t: np.ndarray) -> set[str]:
    """The objects on the table in one frame's ``centres`` (J, 2)."""
    return {name for name, c in zip(BOX_OBJECTS, centres_t) if not np.isnan(c).any()}


def swap_task(task: str, present: set[str]) -> str:
    """The next task after ``task`` in the task table (cyclic) whose objects are all in ``present`` and whose
    object is another one; ``task`` itself if the scene allows none."""
    names = list(TASKS)
    i = names.index(task)
    for other in names[i + 1:] + names[:i]:
        t = TASKS[other]
        if t.obj != TASKS[task].obj and set(t.objects) <= present:
            return other
    return task


def normalise_box(g) -> np.ndarray:
    """g (..., 4) -> the state's part (g - CENTRE) / SCALE, float32."""
    return ((np.asarray(g, np.float64) - CENTRE) / SCALE).astype(np.float32)
