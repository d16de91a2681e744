"""Step 5 of lifting: depth and intrinsics -> 3D points (the stand-in for MoGe).

A pixel (u, v) with z-depth z lifts to  X = z K^-1 [u, v, 1]^T  (``geometry.unproject``).
"metric" depth is the renderer's; "mono" is an affine-ambiguous estimate
d_mono = s d + b + noise with an unknown per-video scale s and shift b, which
is aligned back to metres by a 2-parameter least-squares fit d ~ a d_mono + c,
on a few pixels of known depth ("points") or on the known table plane ("table").
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..geometry import unproject
from .config import LiftConfig, LiftingError
from .tracking import inside_image, nearest_pixel

if TYPE_CHECKING:
    from ..datasets.episode import Episode


# ------------------------------------------------------- 5. lifting to 3D
def sample_depth(depth: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """(T, n) depth at each track's nearest pixel (NaN off the image).

    Nearest, not bilinear: at a silhouette, bilinear interpolation would mix
    foreground and background depths into a point floating in mid-air."""
    T, H, W = depth.shape
    u, v = nearest_pixel(tracks, H, W)
    z = depth[np.arange(T)[:, None], v, u].astype(np.float64)
    return np.where(inside_image(tracks, H, W), z, np.nan)


def hold_fill(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Replace invalid entries of x (T, n, d) by the point's nearest valid value in time (0 if never valid)."""
    T = len(x)
    frames = np.where(valid, np.arange(T)[:, None], -1)             # (T, n) own frame where valid
    last = np.maximum.accumulate(frames, axis=0)                     # latest valid frame at or before k
    nxt = np.where(valid, np.arange(T)[:, None], T)[::-1]
    nxt = np.minimum.accumulate(nxt, axis=0)[::-1]                   # earliest valid frame at or after k
    k = np.arange(T)[:, None]
    src = np.where(last < 0, nxt, np.where((nxt < T) & (nxt - k < k - last), nxt, last))
    out = x[np.clip(src, 0, T - 1), np.arange(x.shape[1])[None, :]]
    out[src >= T] = 0
    return out


def lift_tracks(tracks: np.ndarray, valid: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lift tracks (T, n, 2) with a depth video (T, H, W) to camera-frame points (T, n, 3).

    A point is valid only if it was valid before and its depth is finite and positive."""
    z = sample_depth(np.asarray(depth), tracks)                      # (T, n)
    with np.errstate(invalid="ignore"):
        valid = valid & np.isfinite(z) & (z > 0)
    points = unproject(tracks.astype(np.float64), np.where(valid, z, 1.0), K)  # (T, n, 3)
    return hold_fill(points, valid).astype(np.float32), valid


def mono_depth(depth: np.ndarray, rng: np.random.Generator, scale: tuple[float, float] = (0.5, 2.0),
               shift: tuple[float, float] = (-0.3, 0.3), noise: float = 0.01) -> tuple[np.ndarray, float, float]:
    """The 'monocular' stand-in for MoGe: d_mono = s (d + noise d eps) + b, eps ~ N(0, 1),
    with one unknown scale s ~ U(scale) and shift b ~ U(shift) per video.

    Returns (d_mono (T, H, W), s, b). Metric depth is d = (d_mono - b) / s up to the noise."""
    s, b = rng.uniform(*scale), rng.uniform(*shift)
    eps = rng.standard_normal(np.shape(depth))
    return (s * depth * (1 + noise * eps) + b).astype(np.float32), float(s), float(b)


def fit_affine(m: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """Least squares (a, c) minimising sum_i (a m_i + c - d_i)^2 over the finite pairs."""
    m, d = np.ravel(m).astype(np.float64), np.ravel(d).astype(np.float64)
    ok = np.isfinite(m) & np.isfinite(d)
    if ok.sum() < 2 or np.ptp(m[ok]) == 0:
        raise LiftingError("depth alignment needs at least 2 reference pixels of different depth, got "
                          f"{ok.sum()} finite pixels with {len(np.unique(m[ok]))} distinct depths")
    A = np.stack([m[ok], np.ones(ok.sum())], axis=1)                 # (k, 2)
    (a, c), *_ = np.linalg.lstsq(A, d[ok], rcond=None)
    return float(a), float(c)


def align_to_points(m: np.ndarray, d: np.ndarray, k: int, rng: np.random.Generator) -> tuple[float, float]:
    """Align a mono depth frame m (H, W) using k random pixels whose metric depth d (H, W) is known."""
    ok = np.flatnonzero(np.isfinite(d.ravel()) & (d.ravel() > 0))
    if len(ok) < k:
        raise LiftingError(f"need {k} pixels of known metric depth for the alignment, found {len(ok)}")
    pick = rng.choice(ok, size=k, replace=False)
    return fit_affine(m.ravel()[pick], d.ravel()[pick])


def align_to_plane(m: np.ndarray, uv: np.ndarray, K: np.ndarray, normal: np.ndarray, offset: float) -> tuple[float, float]:
    """Align mono depths m (k,) at pixels uv (k, 2) known to lie on the plane normal . X = offset (camera frame).

    With the ray r = K^-1 [u, v, 1] the point is X = (a m + c) r, so each pixel
    gives one linear equation  a m (normal . r) + c (normal . r) = offset."""
    nr = unproject(np.asarray(uv, np.float64), np.ones(len(uv)), K) @ np.asarray(normal, np.float64)  # (k,)
    A = np.stack([m * nr, nr], axis=1)                               # (k, 2)
    ok = np.all(np.isfinite(A), axis=1)
    if ok.sum() < 2:
        raise LiftingError(f"plane alignment needs at least 2 plane pixels, got {ok.sum()}")
    (a, c), *_ = np.linalg.lstsq(A[ok], np.full(ok.sum(), float(offset)), rcond=None)
    return float(a), float(c)


def episode_depth(ep: Episode, cfg: LiftConfig, t: int, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """The depth video used for lifting, and what was done to it (JSON-able dict).

    "metric": the rendered z-depth. "mono": :func:`mono_depth`, then aligned
    back to metres with one affine map per video (``cfg.align``)."""
    if cfg.depth_source == "metric":
        return ep.depth, {}
    m, s, b = mono_depth(ep.depth, rng, cfg.mono_scale, cfg.mono_shift, cfg.mono_noise)
    if cfg.align == "points":
        a, c = align_to_points(m[t], ep.depth[t], cfg.n_align_points, rng)
    elif cfg.align == "table":
        uv, normal, offset = table_reference(ep, t)
        a, c = align_to_plane(m[t][uv[:, 1], uv[:, 0]], uv, ep.K, normal, offset)
    else:
        a, c = 1.0, 0.0
    # the exact inverse of the corruption is a = 1/s, c = -b/s
    info = {"mono_scale": s, "mono_shift": b, "align_a": a, "align_c": c, "exact_a": 1 / s, "exact_c": -b / s}
    return a * m + c, info


def table_reference(ep: Episode, t: int, margin: float = 0.02) -> tuple[np.ndarray, np.ndarray, float]:
    """Pixels of the table top at frame t, and the table plane  normal . X = offset  in the camera frame.

    The known reference is the scene's table: its top is the world plane z = 0
    with half sizes ``sim.scene.TABLE_HALF``. A pixel is a table pixel if its
    ray meets that rectangle (``margin`` metres inside the edges) and the
    segmentation shows the static world there (not an object, arm or hand)."""
    from ..sim.scene import TABLE_HALF

    if "world" not in ep.body_names:
        raise LiftingError("table alignment needs the static 'world' body in the episode's body_names")
    H, W = ep.depth.shape[1:]
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    uv = np.stack([u.ravel(), v.ravel()], 1)                          # (H W, 2)
    R, o = ep.T_world_cam[:3, :3], ep.T_world_cam[:3, 3]
    d = unproject(uv.astype(np.float64), np.ones(len(uv)), ep.K) @ R.T  # (H W, 3) ray directions, world
    with np.errstate(divide="ignore", invalid="ignore"):
        hit = o + (-o[2] / d[:, 2])[:, None] * d                       # (H W, 3) on the plane z = 0
    on_table = (d[:, 2] < 0) & (np.abs(hit[:, 0]) < TABLE_HALF[0] - margin) & (np.abs(hit[:, 1]) < TABLE_HALF[1] - margin)
    on_table &= ep.seg_body[t].ravel() == ep.body_names.index("world")
    if on_table.sum() < 2:
        raise LiftingError(f"table alignment found {on_table.sum()} table pixels at frame {t}")
    return uv[on_table], R.T @ np.array([0.0, 0.0, 1.0]), float(-o[2])
