"""Lifting: from a video to a dynamic point cloud (the input of stage 1).

MotoVLA turns every training video into the 3D trajectories of n points on the
hand or gripper. The paper's pipeline and the stand-ins used here, one
function per step:

====  ==========================================  =====================================
step  paper                                       here
====  ==========================================  =====================================
1     query frame t ~ N(T/2, 0.4 T)               :func:`sample_query_frame`, :func:`choose_query_frame`
2     Grounding DINO box -> SAM 2 mask            :func:`detect_masks` ("render": the
                                                  simulator's segmentation; "color": an
                                                  RGB-only colour detector)
3     200 pixels uniformly inside the mask        :func:`sample_pixels` / :func:`grid_pixels`
4     BootsTAPIR, forward and backward from t     ``tracking.py``: :func:`track_points` (pyramidal
                                                  Lucas-Kanade + forward-backward check)
5     MoGe depth + intrinsics -> 3D               ``depth.py``: ``geometry.unproject``, :func:`lift_tracks`;
                                                  :func:`mono_depth` + :func:`align_to_points`
                                                  / :func:`align_to_plane` (:func:`episode_depth`)
6     drop bad episodes, package                  :func:`lift_episode` (the dataset loop
                                                  lives in :mod:`minimotovla.lifting.cli`)
====  ==========================================  =====================================

Camera frame: OpenCV axes (x right, y down, z forward), depth is z-depth in
metres, pixel centres at integer coordinates. A pixel (u, v) with depth z
lifts to (the pinhole model, inverted)::

    X = z K^-1 [u, v, 1]^T        i.e.  x = z (u - c_x) / f_x,  y = z (v - c_y) / f_y

Validity: a point is valid at frame k only if its track is alive (it never
left the image, LK converged and the forward-backward error stayed below the
threshold on every step from t to k), it lies inside the detected mask at k
("mask" sampling only) and its depth there is finite and positive. Invalid
entries are *flagged*, never silently kept; their coordinates hold the
point's nearest valid value in time (so arrays never contain NaN).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .. import geometry
from ..datasets.pointcloud import DynamicPointCloud
from .config import ALIGNMENTS, DEPTH_SOURCES, MASK_SOURCES, SAMPLINGS, LiftConfig, LiftingError
from .depth import (
    align_to_plane,
    align_to_points,
    episode_depth,
    fit_affine,
    hold_fill,
    lift_tracks,
    mono_depth,
    sample_depth,
    table_reference,
)
from .tracking import in_masks, inside_image, nearest_pixel, to_gray, track_points, track_step

if TYPE_CHECKING:
    from ..datasets.episode import Episode

# Every step in one namespace (``from minimotovla.lifting import pipeline as L; L.track_points(...)``).
__all__ = ["ALIGNMENTS", "DEPTH_SOURCES", "MASK_SOURCES", "SAMPLINGS", "LiftConfig", "LiftingError",
           "check_intrinsics", "check_video", "sample_query_frame", "choose_query_frame", "choose_query_frames",
           "background", "color_mask", "detect_masks", "mask_iou", "sample_pixels", "grid_pixels", "to_gray",
           "inside_image", "track_step", "track_points", "nearest_pixel", "in_masks", "sample_depth", "hold_fill",
           "lift_tracks", "mono_depth",
           "fit_affine", "align_to_points", "align_to_plane", "episode_depth", "table_reference", "Lifted",
           "lift_steps", "package", "lift_episode"]

# ------------------------------------------------------------ input checks
def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """Return K as a float (3, 3) pinhole matrix, or raise a clear LiftingError."""
    try:
        return geometry.check_intrinsics(K)
    except ValueError as exc:
        raise LiftingError(str(exc)) from None


def check_video(rgb: np.ndarray, depth: np.ndarray | None = None) -> None:
    """rgb must be (T, H, W, 3) uint8 and depth (T, H, W) of the same size."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise LiftingError(f"rgb must be (T, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth is not None and np.shape(depth) != rgb.shape[:3]:
        raise LiftingError(f"depth has shape {np.shape(depth)} but the frames are {rgb.shape[:3]} (T, H, W)")


# ------------------------------------------------------- 1. frame sampling
def sample_query_frame(T: int, rng: np.random.Generator, std: float = 0.4) -> int:
    """t ~ N(T/2, std T), rounded and clipped to 0..T-1 (paper: std = 0.4)."""
    if T < 1:
        raise LiftingError(f"an episode needs at least one frame, got T={T}")
    return int(np.clip(np.rint(rng.normal(T / 2, std * T)), 0, T - 1))


def choose_query_frame(masks: np.ndarray, n: int, rng: np.random.Generator, std: float = 0.4,
                       draws: int = 10) -> int:
    """Draw t (:func:`sample_query_frame`) until the mask at t has at least n pixels.

    A hand often enters the picture late, so a frame without it is drawn again
    rather than the whole video lost; after ``draws`` misses: LiftingError."""
    for _ in range(draws):
        t = sample_query_frame(len(masks), rng, std)
        if masks[t].sum() >= n:
            return t
    raise LiftingError(f"the mask is empty or smaller than {n} pixels at {draws} drawn query frames "
                       f"(largest mask in the video: {int(masks.sum((1, 2)).max())} pixels)")


def choose_query_frames(masks: np.ndarray, n: int, k: int, rng: np.random.Generator, std: float = 0.4,
                        draws: int = 10) -> list[int]:
    """k query frames. k = 1: the paper's single draw (:func:`choose_query_frame`). k > 1 (this
    project's option, ``LiftConfig.n_queries``): one frame drawn uniformly inside each k-th of the
    video whose mask has >= n pixels (``draws`` tries); a k-th without one falls back to the paper's draw."""
    if k == 1:
        return [choose_query_frame(masks, n, rng, std, draws)]
    T, frames = len(masks), []
    for j in range(k):
        lo, hi = (j * T) // k, max((j + 1) * T // k, (j * T) // k + 1)   # the j-th slice of 0..T-1
        for _ in range(draws):
            t = int(rng.integers(lo, hi))
            if masks[t].sum() >= n:
                break
        else:
            t = choose_query_frame(masks, n, rng, std, draws)
        frames.append(t)
    return frames


# -------------------------------------------------------- 2. segmentation
# HSV ranges (OpenCV: H in 0..179, S and V in 0..255) of the embodiment's
# materials in the toy world, read off the simulator's material colours
# (minimotovla/sim: arm.py "arm_dark"/"arm_light", hand.py SKIN_TONES) and
# one rendered frame, never fitted to the scores this module reports.
# "always": pixels of this colour are the embodiment wherever they are (the
# dark arm links: nothing else in the scene is near-black). "moving": only
# where the frame differs from the static background (light-grey fingers look
# like the wall; skin looks like the wooden table).
COLOR_RANGES = {
    "robot": {"always": [((0, 0, 0), (179, 100, 80))], "moving": [((0, 0, 81), (179, 60, 255))]},
    "human": {"always": [], "moving": [((0, 35, 60), (20, 170, 255))]},
}
FOREGROUND_THRESHOLD = 25  # grey levels: a pixel moves if it differs this much from the median background


def _in_ranges(hsv: np.ndarray, ranges) -> np.ndarray:
    """(H, W) True where the HSV pixel lies in any of the (low, high) ranges."""
    out = np.zeros(hsv.shape[:2], bool)
    for lo, hi in ranges:
        out |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8)) > 0
    return out


def background(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) static background of a fixed-camera video (T, H, W, 3): the per-pixel median."""
    return np.median(rgb, axis=0).astype(np.uint8)


def color_mask(rgb: np.ndarray, embodiment: str, bg: np.ndarray | None = None, min_area: int = 20) -> np.ndarray:
    """Detect the hand or gripper in one frame (H, W, 3) from RGB alone.

    Colour thresholds (COLOR_RANGES), restricted for "moving" colours to the
    pixels that differ from the background ``bg`` (None: no restriction), then
    a morphological closing and opening, and the connected components of at
    least ``min_area`` pixels."""
    if embodiment not in COLOR_RANGES:
        raise LiftingError(f"embodiment must be one of {tuple(COLOR_RANGES)}, got {embodiment!r}")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise LiftingError(f"color_mask expects one (H, W, 3) uint8 frame, got {rgb.shape} {rgb.dtype}")
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    ranges = COLOR_RANGES[embodiment]
    moving = np.ones(rgb.shape[:2], bool) if bg is None else (
        np.abs(rgb.astype(np.int16) - bg.astype(np.int16)).max(-1) > FOREGROUND_THRESHOLD)
    mask = (_in_ranges(hsv, ranges["always"]) | (_in_ranges(hsv, ranges["moving"]) & moving)).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    mask = cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel), cv2.MORPH_OPEN, kernel)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] >= min_area)
    return np.isin(labels, keep[keep > 0])


def detect_masks(ep: Episode, source: str) -> np.ndarray:
    """(T, H, W) bool masks of the hand/gripper in every frame of an episode."""
    if source == "render":
        return np.asarray(ep.mask, dtype=bool)
    if source == "color":
        bg = background(ep.rgb)
        return np.stack([color_mask(frame, ep.embodiment, bg) for frame in ep.rgb])
    raise LiftingError(f"mask source must be one of {MASK_SOURCES}, got {source!r}")


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """|a & b| / |a | b| (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise LiftingError(f"masks differ in shape: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


# ------------------------------------------------------ 3. point sampling
def sample_pixels(mask: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) pixel centres (u, v) drawn uniformly without replacement inside ``mask``."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise LiftingError(f"mask must be (H, W), got {mask.shape}")
    v, u = np.nonzero(mask)
    if len(u) == 0:
        raise LiftingError("the mask is empty: no hand or gripper detected at the query frame")
    if len(u) < n:
        raise LiftingError(f"the mask has {len(u)} pixels, fewer than the {n} points requested")
    pick = rng.choice(len(u), size=n, replace=False)
    return np.stack([u[pick], v[pick]], axis=1).astype(np.float32)  # (n, 2)


def grid_pixels(H: int, W: int, n: int) -> np.ndarray:
    """(n, 2) pixel centres on a regular grid over the whole image (the 'grid' ablation):
    rows x cols cells of about square shape, filled row by row (the last row may be partial)."""
    rows = max(1, int(round(np.sqrt(n * H / W))))
    cols = int(np.ceil(n / rows))
    rows = int(np.ceil(n / cols))
    us = (np.arange(cols) + 0.5) * W / cols - 0.5
    vs = (np.arange(rows) + 0.5) * H / rows - 0.5
    uv = np.stack(np.meshgrid(np.rint(us), np.rint(vs)), axis=-1).reshape(-1, 2)  # (rows*cols, 2), row-major
    return uv[:n].astype(np.float32)


# ---------------------------------------------------- 6. one episode, packaged
@dataclass
class Lifted:
    """What steps 1-5 computed for one episode, before packaging."""
    t: int                 # query frame (the first one when LiftConfig.n_queries > 1)
    uv: np.ndarray         # (k n, 2) pixels sampled at the query frames (block j of n at query_frames[j])
    masks: np.ndarray      # (T, H, W) detected hand/gripper masks
    tracks: np.ndarray     # (T, n, 2) pixel tracks
    points: np.ndarray     # (T, n, 3) lifted points, camera frame
    valid: np.ndarray      # (T, n) bool
    alive: np.ndarray      # (T, n) bool: the tracker kept the point
    depth_info: dict       # how the depth was made (mono scale/shift fit, ...)
    query_frames: list = None  # the k query frames, one per block of n points (k = LiftConfig.n_queries)

    def point_query_frames(self) -> np.ndarray:
        """(k n,) the query frame of every point."""
        return np.repeat(np.asarray(self.query_frames or [self.t]), len(self.uv) // len(self.query_frames or [self.t]))


def lift_steps(ep: Episode, cfg: LiftConfig | None = None) -> Lifted:
    """Steps 1-5 on one episode.

    Raises LiftingError (with the reason) for an episode that cannot be lifted:
    no instruction, an empty or too small mask at the query frame, bad intrinsics,
    mismatched frame sizes."""
    cfg = (cfg or LiftConfig()).validate()
    K = check_intrinsics(ep.K)
    check_video(ep.rgb, ep.depth)
    if not str(ep.instruction).strip():
        raise LiftingError("the episode has no instruction")
    rng = np.random.default_rng([cfg.seed, int(ep.seed) % 2**32])
    T, H, W = ep.depth.shape
    masks = detect_masks(ep, cfg.mask_source)                              # (T, H, W)
    if cfg.sampling == "mask":
        ts = choose_query_frames(masks, cfg.n_points, cfg.n_queries, rng, cfg.query_std, cfg.query_draws)
        uvs = [sample_pixels(masks[t], cfg.n_points, rng) for t in ts]   # k x (n, 2)
    else:
        ts = [sample_query_frame(T, rng, cfg.query_std) for _ in range(cfg.n_queries)]
        uvs = [grid_pixels(H, W, cfg.n_points)] * cfg.n_queries
    blocks = [track_points(ep.rgb, uv, t, cfg.lk_window, cfg.lk_levels, cfg.fb_threshold) for uv, t in zip(uvs, ts)]
    uv = np.concatenate(uvs)                                               # (k n, 2)
    tracks = np.concatenate([b[0] for b in blocks], axis=1)                # (T, k n, 2)
    alive = np.concatenate([b[1] for b in blocks], axis=1)                 # (T, k n)
    valid = alive & in_masks(masks, tracks) if cfg.sampling == "mask" else alive
    depth, depth_info = episode_depth(ep, cfg, ts[0], rng)
    points, valid = lift_tracks(tracks, valid, depth, K)
    return Lifted(ts[0], uv, masks, tracks, points, valid, alive, depth_info, list(ts))


def package(ep: Episode, cfg: LiftConfig, r: Lifted, name: str = "") -> DynamicPointCloud:
    """The DynamicPointCloud of one lifted episode (no ground truth)."""
    off = np.arange(ep.T)[:, None] != r.point_query_frames()[None]       # (T, k n): not the point's query frame
    extra = {"config": cfg.to_dict(), "dataset": ep.extra.get("dataset", ""), "query_frames": list(r.query_frames),
             "valid_fraction": float(r.valid[off].mean()) if off.any() else 1.0,
             "alive_fraction": float(r.alive[off].mean()) if off.any() else 1.0, **r.depth_info}
    return DynamicPointCloud(
        points=r.points, valid=r.valid, tracks_2d=hold_fill(r.tracks, r.valid).astype(np.float32), query_frame=r.t,
        K=np.asarray(ep.K, np.float64), T_world_cam=np.asarray(ep.T_world_cam, np.float64), episode=name,
        task=ep.task, instruction=ep.instruction, embodiment=ep.embodiment, seed=int(ep.seed),
        depth_source=cfg.depth_source, mask_source=cfg.mask_source, sampling=cfg.sampling,
        extra=extra).validate()


def lift_episode(ep: Episode, cfg: LiftConfig | None = None, name: str = "") -> DynamicPointCloud:
    """Steps 1-6: one episode -> its DynamicPointCloud, from pixels and depth only.
    (``lifting.metrics.lift_with_truth`` adds the simulator's ground truth for scoring.)"""
    cfg = (cfg or LiftConfig()).validate()
    return package(ep, cfg, lift_steps(ep, cfg), name)
