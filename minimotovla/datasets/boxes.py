"""Boxes for stage 1 (``datasets/stage1.py``, "Boxes"): where the instruction's objects are, per sample.

A stage-1 dataset with boxes carries every object's image centre at every frame of every episode
(``ds.centres``, from the simulator's record, ``sim/boxes.py``) and each episode's image size; a batch then
holds g (the centres of its task's object and target) and uv (each point's pixel), and ``point_state``
adds the way from the one to the other beside every point. The transfer probe keeps the centres without
putting them in the state: they say which objects a scene has, so a swapped instruction names one of them.
"""
from __future__ import annotations

import numpy as np


def add_centres(ds, in_state: bool = True, progress: bool = False):
    """Boxes (module docstring): ``ds.centres``, every object's image centre at every frame of every episode,
    from the simulator's record of the episode (``sim/boxes.py``); ``in_state``: the samples carry g
    (``make_batch``); False: the centres only say which objects a scene has (the probe's swap). Returns ``ds``."""
    from tqdm import tqdm

    from ..sim.boxes import object_centres
    from .episode import load_scene

    ds.centres, ds.image_sizes = [], []
    for path, pc in tqdm(list(zip(ds.episode_paths, ds.clouds)), desc=f"{ds.name} box centres", disable=not progress):
        sc = load_scene(path, pc.seed)
        ds.centres.append(object_centres(sc["body_names"], sc["body_pos"], sc["K"], sc["T_world_cam"],
                                         sc["image_size"]))                                    # (T, J, 2)
        ds.image_sizes.append(sc["image_size"])
    ds.box_state = in_state
    return ds


def box_batch(ds, rows, tasks=None):
    """(B, 4) float32 g of the samples ``rows`` at their frame f, of each episode's own task or of ``tasks``
    (one task name per row: a swapped instruction's boxes)."""
    import torch

    from ..sim.boxes import task_box

    rows = np.asarray(rows, int).reshape(-1, 3)
    tasks = [ds.clouds[e].task for e, _, _ in rows] if tasks is None else list(tasks)
    g = [task_box(ds.centres[e][f], t) for (e, f, _), t in zip(rows, tasks)]
    return torch.from_numpy(np.asarray(g, np.float32).reshape(-1, 4))


def point_pixels(ds, e: int, f: int, b: int, n: int) -> np.ndarray:
    """(n, 2) float32 [y, x] of block ``b``'s ``n`` points at frame ``f`` as fractions of the image (pixel
    centres at +0.5, as ``sim/boxes.py`` counts the box centres), from their 2D tracks."""
    pc, (H, W) = ds.clouds[e], ds.image_sizes[e]
    uv = pc.tracks_2d[f, b * n:(b + 1) * n].astype(np.float64)                       # (n, 2) (u, v) pixels
    return np.stack([(uv[:, 1] + 0.5) / H, (uv[:, 0] + 0.5) / W], -1).astype(np.float32)
