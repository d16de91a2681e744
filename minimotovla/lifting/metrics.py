"""Ground truth and error metrics for lifting (what the paper could not measure).

The simulator records every body's pose at every frame, so each sampled pixel
has an exact answer. For a pixel (u, v) sampled at the query frame t:

1. lift it with the *rendered metric* depth:  X_cam = z K^-1 [u, v, 1];
   X_world = T_world_cam X_cam;
2. express it in the frame of the body seen there (``seg_body[t, v, u]``):
   x_b = R_b(t)^T (X_world - p_b(t))  — the point is fixed on that body;
3. move it with the body's recorded pose:  X_world(k) = R_b(k) x_b + p_b(k);
4. back to the camera and project:  [u, v, 1]^T z = K T_world_cam^-1 X_world(k).

Pixels on no body (``seg_body = -1``) are static in the world. A ground-truth
point is *visible* at frame k when it projects on the image in front of the
camera and the rendered depth there agrees with its depth (not occluded).

Metrics (computed on the points the pipeline calls valid, on frames other
than the query frame, where the error is zero by construction):
2D error ||tracks_2d - tracks_gt|| in pixels, 3D error ||points - points_gt||
in millimetres, valid fraction, each also binned by the distance |k - t| from
the query frame and by the ground-truth image speed of the point.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from ..datasets.pointcloud import DynamicPointCloud
from ..geometry import project, quat_to_matrix, unproject
from .pipeline import (
    LiftConfig,
    LiftingError,
    check_intrinsics,
    detect_masks,
    inside_image,
    lift_steps,
    mask_iou,
    package,
    sample_depth,
)

if TYPE_CHECKING:
    from ..datasets.episode import Episode

VISIBLE_TOL = 0.01                              # m; depth disagreement that counts as occluded
DT_BINS = (1, 3, 6, 11, 21, 10**9)              # |k - t| bins: 1-2, 3-5, 6-10, 11-20, 21+
SPEED_BINS = (0.0, 1.0, 3.0, 6.0, 12.0, np.inf)  # px/frame bins of the ground-truth image speed


def ground_truth(ep: Episode, uv: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True tracks (T, n, 2), camera-frame trajectories (T, n, 3) and visibility (T, n)
    of the pixels uv (n, 2) sampled at frame t of episode ``ep``."""
    K = check_intrinsics(ep.K)
    T, H, W = ep.depth.shape
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    if not np.all(inside_image(np.asarray(uv), H, W)):
        raise LiftingError("ground truth needs query pixels on the image")
    X_cam = unproject(np.asarray(uv, np.float64), ep.depth[t, v, u].astype(np.float64), K)  # (n, 3)
    R_wc, p_wc = ep.T_world_cam[:3, :3], ep.T_world_cam[:3, 3]
    X_world = X_cam @ R_wc.T + p_wc                                   # (n, 3)
    b = ep.seg_body[t, v, u].astype(int)                              # (n,) body index or -1
    R = quat_to_matrix(ep.body_quat)                                     # (T, B, 3, 3)
    R_b, p_b = R[:, np.maximum(b, 0)], ep.body_pos[:, np.maximum(b, 0)]  # (T, n, 3, 3), (T, n, 3)
    x_local = np.einsum("nji,nj->ni", R_b[t], X_world - p_b[t])       # R^T (X - p), (n, 3)
    X_world_k = np.einsum("knij,nj->kni", R_b, x_local) + p_b         # (T, n, 3)
    X_world_k[:, b < 0] = X_world[b < 0]                              # no body: static in the world
    points_gt = (X_world_k - p_wc) @ R_wc                             # R^T (X - p) = camera frame, (T, n, 3)
    tracks_gt, z = project(points_gt, K)                              # (T, n, 2), (T, n)
    visible = visible_gt(tracks_gt, z, ep.depth)
    return tracks_gt.astype(np.float32), points_gt.astype(np.float32), visible


def lift_with_truth(ep: Episode, cfg: LiftConfig | None = None, name: str = "") -> DynamicPointCloud:
    """``lift_episode`` plus the simulator's truth: ``points_gt``, ``tracks_gt`` and, in
    ``extra``, the visible fraction, valid-but-hidden share and the colour detector's mask IoU
    against the renderer's segmentation. For scoring and viewing, never model input."""
    cfg = (cfg or LiftConfig()).validate()
    r = lift_steps(ep, cfg)
    pc = package(ep, cfg, r, name)
    n = len(r.uv) // len(r.query_frames)                                # points per query frame
    truth = [ground_truth(ep, r.uv[j * n:(j + 1) * n], t) for j, t in enumerate(r.query_frames)]
    pc.tracks_gt, pc.points_gt, vis = (np.concatenate(parts, axis=1) for parts in zip(*truth))  # (T, k n, ...)
    color = r.masks if cfg.mask_source == "color" else detect_masks(ep, "color")
    ious = [mask_iou(c, g) for c, g in zip(color, ep.mask)]
    off = np.arange(ep.T)[:, None] != r.point_query_frames()[None]      # (T, k n)
    pc.extra.update({"visible_gt_fraction": float(vis[off].mean()) if off.any() else 1.0,
                     "valid_but_hidden": float((r.valid & ~vis)[off].sum() / max(r.valid[off].sum(), 1)),
                     "mask_iou_query": ious[r.t], "mask_iou_mean": float(np.mean(ious))})
    return pc.validate()


def visible_gt(tracks_gt: np.ndarray, z: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(T, n) True where the true point is on the image and not hidden (rendered depth within VISIBLE_TOL)."""
    rendered = sample_depth(depth, tracks_gt)
    with np.errstate(invalid="ignore"):
        return inside_image(tracks_gt, *depth.shape[1:]) & (z > 0) & (np.abs(rendered - z) < VISIBLE_TOL)


# -------------------------------------------------------------- metrics
def point_errors(pc: DynamicPointCloud) -> dict:
    """Per (frame, point) arrays of a lifted cloud with ground truth: err_2d (px), err_3d (mm),
    dt = |k - t|, speed (px/frame of the true track on the step into frame k), valid."""
    if pc.points_gt is None or pc.tracks_gt is None:
        raise LiftingError("this point cloud has no ground truth (points_gt / tracks_gt)")
    T, qf = pc.T, pc.point_query_frames()                                    # qf: (n,) each point's query frame
    err_2d = np.linalg.norm(pc.tracks_2d - pc.tracks_gt, axis=-1)              # (T, n)
    err_3d = 1000 * np.linalg.norm(pc.points - pc.points_gt, axis=-1)         # (T, n) mm
    d = np.linalg.norm(np.diff(pc.tracks_gt, axis=0), axis=-1)                # (T-1, n): |uv(k+1) - uv(k)|
    k = np.arange(T)[:, None]                                                 # (T, 1) frame index
    fwd = np.concatenate([np.zeros_like(d[:1]), d])                           # (T, n): step k-1 -> k
    bwd = np.concatenate([d, np.zeros_like(d[:1])])                           # (T, n): step k+1 -> k
    step = np.where(k > qf, fwd, np.where(k < qf, bwd, 0.0))                  # forward after t, backward before
    dt = np.abs(k - qf)                                                       # (T, n)
    return {"err_2d": err_2d, "err_3d": err_3d, "dt": dt, "speed": step, "valid": pc.valid}


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"count": 0, "median": None, "p90": None}
    return {"count": int(len(x)), "median": float(np.median(x)), "p90": float(np.percentile(x, 90))}


def _binned(errs: dict, key: str, edges) -> list:
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (errs[key] >= lo) & (errs[key] < hi) & (errs["dt"] > 0)
        ok = sel & errs["valid"]
        rows.append({"bin": [float(lo), float(hi) if np.isfinite(hi) else None],
                     "valid_fraction": float(ok.sum() / sel.sum()) if sel.sum() else None,
                     "err_2d_px": _stats(errs["err_2d"][ok]), "err_3d_mm": _stats(errs["err_3d"][ok])})
    return rows


def summarize(clouds: Iterable[DynamicPointCloud]) -> dict:
    """Pooled metrics over clouds (with ground truth): 2D px and 3D mm (median, p90), valid fraction,
    and the same binned by distance from the query frame and by true image speed."""
    errs = [point_errors(pc) for pc in clouds]
    if not errs:
        return {"episodes": 0}
    cat = {k: np.concatenate([e[k].ravel() for e in errs]) for k in errs[0]}
    off_query = cat["dt"] > 0
    ok = cat["valid"] & off_query
    return {"episodes": len(errs), "valid_fraction": float(ok.sum() / max(off_query.sum(), 1)),
            "err_2d_px": _stats(cat["err_2d"][ok]), "err_3d_mm": _stats(cat["err_3d"][ok]),
            "by_dt": _binned(cat, "dt", DT_BINS), "by_speed": _binned(cat, "speed", SPEED_BINS)}
