"""Step 4 of lifting: track pixels through a video (the stand-in for BootsTAPIR).

Pyramidal Lucas-Kanade (OpenCV), forward from the query frame t to the end and
backward to the start, one frame at a time. A track ends for good where the
point leaves the image, LK fails, or the forward-backward check fails: track
p_k -> p_{k+1} and back -> p'_k; if ||p'_k - p_k|| > fb_threshold the point is
lost from k+1 on (trackers never recover a lost point here).
"""
from __future__ import annotations

import cv2
import numpy as np

from .config import LiftingError


# ------------------------------------------------------------ 4. tracking
def to_gray(frames: np.ndarray) -> np.ndarray:
    """(T, H, W) uint8 grey frames from (T, H, W, 3) RGB or (T, H, W) grey; clear error on ragged sizes."""
    if isinstance(frames, (list, tuple)):
        shapes = {np.shape(f) for f in frames}
        if len(shapes) > 1:
            raise LiftingError(f"all frames must have the same size, got {sorted(shapes)}")
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim not in (3, 4) or (frames.ndim == 4 and frames.shape[-1] != 3):
        raise LiftingError(f"frames must be (T, H, W, 3) or (T, H, W) uint8, got {frames.shape} {frames.dtype}")
    if frames.ndim == 3:
        return frames
    return np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])


def inside_image(uv: np.ndarray, H: int, W: int) -> np.ndarray:
    """True where a position (u, v) lies on the image: pixel (i, j) covers [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)."""
    u, v = uv[..., 0], uv[..., 1]
    return np.isfinite(u) & np.isfinite(v) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)


def _lk(img0, img1, p, window, levels):
    """One pyramidal LK call: positions in img1 of the points p (m, 2) of img0, and a success flag."""
    q, status, _ = cv2.calcOpticalFlowPyrLK(
        img0, img1, p.reshape(-1, 1, 2).astype(np.float32), None, winSize=(window, window), maxLevel=levels,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    return q.reshape(-1, 2), status.reshape(-1).astype(bool)


def track_step(img0: np.ndarray, img1: np.ndarray, p: np.ndarray, alive: np.ndarray, window: int = 9, levels: int = 2,
               fb_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track the alive points p (n, 2) from img0 to img1 with the forward-backward check.

    Forward q = LK(img0 -> img1, p), backward r = LK(img1 -> img0, q); the step
    is accepted when both converge, q is on the image and ||r - p|| <= fb_threshold.
    Returns (new positions (n, 2), alive (n,), forward-backward error (n,) px).
    Rejected points keep their last position and stay dead from then on."""
    p_new, alive_new = p.copy(), np.zeros_like(alive)
    fb = np.full(len(p), np.nan, np.float32)
    idx = np.flatnonzero(alive)
    if len(idx) == 0:
        return p_new, alive_new, fb
    q, ok_f = _lk(img0, img1, p[idx], window, levels)
    r, ok_b = _lk(img1, img0, q, window, levels)
    err = np.linalg.norm(r - p[idx], axis=1)
    ok = ok_f & ok_b & (err <= fb_threshold) & inside_image(q, *img0.shape)
    p_new[idx[ok]], alive_new[idx[ok]], fb[idx] = q[ok], True, err
    return p_new, alive_new, fb


def track_points(frames: np.ndarray, uv: np.ndarray, t: int, window: int = 9, levels: int = 2, fb_threshold: float = 0.5
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track the pixels uv (n, 2) of frame t forward to T-1 and backward to 0.

    Returns tracks (T, n, 2) float32, alive (T, n) bool and the per-step
    forward-backward error (T, n) in pixels (NaN where the point was already lost)."""
    gray = to_gray(frames)  # (T, H, W)
    T, H, W = gray.shape
    uv = np.asarray(uv, dtype=np.float32)
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.all(np.isfinite(uv)):
        raise LiftingError(f"uv must be a finite (n, 2) array of pixel positions, got {uv.shape}")
    if not 0 <= t < T:
        raise LiftingError(f"query frame t={t} outside 0..{T - 1}")
    tracks = np.zeros((T, len(uv), 2), np.float32)
    alive = np.zeros((T, len(uv)), bool)
    fb = np.full((T, len(uv)), np.nan, np.float32)
    tracks[t], alive[t], fb[t] = uv, inside_image(uv, H, W), 0.0
    for order in (range(t + 1, T), range(t - 1, -1, -1)):  # forward, then backward in time
        prev = t
        for k in order:
            tracks[k], alive[k], fb[k] = track_step(gray[prev], gray[k], tracks[prev], alive[prev],
                                                    window, levels, fb_threshold)
            prev = k
    return tracks, alive, fb


def nearest_pixel(tracks: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer (u, v) of the pixel nearest to each position (T, n, 2), clipped to the image."""
    u = np.clip(np.rint(np.nan_to_num(tracks[..., 0])), 0, W - 1).astype(int)
    v = np.clip(np.rint(np.nan_to_num(tracks[..., 1])), 0, H - 1).astype(int)
    return u, v


def in_masks(masks: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """(T, n) True where the track's nearest pixel lies inside that frame's mask."""
    T, H, W = masks.shape
    u, v = nearest_pixel(tracks, H, W)
    return inside_image(tracks, H, W) & masks[np.arange(T)[:, None], v, u]
