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
4     BootsTAPIR, forward and backward from t     :func:`track_points` (pyramidal
                                                  Lucas-Kanade + forward-backward check)
5     MoGe depth + intrinsics -> 3D               :func:`unproject`, :func:`lift_tracks`;
                                                  :func:`mono_depth` + :func:`align_to_points`
                                                  / :func:`align_to_plane` (:func:`episode_depth`)
6     drop bad episodes, package                  :func:`lift_episode` (the dataset loop
                                                  lives in :mod:`minimotovla.lifting_cli`)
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

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from .pointcloud import DynamicPointCloud

SAMPLINGS = ("mask", "grid")
MASK_SOURCES = ("render", "color")
DEPTH_SOURCES = ("metric", "mono")
ALIGNMENTS = ("points", "table", "none")


class LiftingError(ValueError):
    """Bad input to a lifting step, or an episode that cannot be lifted (reason in the message)."""


@dataclass
class LiftConfig:
    n_points: int = 200              # n points per cloud (paper: 200; the "32 points" ablation uses 32)
    sampling: str = "mask"           # "mask": uniform inside the hand/gripper mask; "grid": a grid over the whole image (ablation)
    mask_source: str = "render"      # "render": simulator segmentation (stand-in for Grounding DINO + SAM 2); "color": RGB detector
    depth_source: str = "metric"     # "metric": rendered z-depth; "mono": affine-ambiguous estimate (stand-in for MoGe), then aligned
    align: str = "points"            # mono only: "points" (least squares on a few metric pixels), "table" (known table plane), "none"
    n_align_points: int = 10         # "points" alignment: number of pixels of the query frame whose metric depth is known
    lk_window: int = 9               # Lucas-Kanade window side in pixels (DESIGN.md measurement: 9x9)
    lk_levels: int = 2               # pyramid levels above full resolution (DESIGN.md: 2)
    fb_threshold: float = 0.5        # px; a step whose forward-backward error exceeds this ends the track (inf disables the check)
    min_valid_fraction: float = 0.1  # drop an episode whose mean valid fraction (frames other than t) is below this
    query_draws: int = 10            # draws of t until the mask at t holds >= n_points pixels; else the episode is dropped
    mono_scale: tuple = (0.5, 2.0)   # range of the unknown per-video scale s in  d_mono = s d + b + noise
    mono_shift: tuple = (-0.3, 0.3)  # range of the unknown per-video shift b (metres)
    mono_noise: float = 0.01         # std of the per-pixel noise of d_mono, as a fraction of the true depth
    query_std: float = 0.4           # std of the query frame as a fraction of T (paper: t ~ N(T/2, 0.4 T))
    seed: int = 0                    # base seed; each episode mixes it with its own seed

    def validate(self) -> "LiftConfig":
        choices = {"sampling": SAMPLINGS, "mask_source": MASK_SOURCES,
                   "depth_source": DEPTH_SOURCES, "align": ALIGNMENTS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise LiftingError(f"LiftConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.n_points < 1 or self.n_align_points < 2 or self.query_draws < 1:
            raise LiftingError(f"LiftConfig needs n_points >= 1, n_align_points >= 2 and query_draws >= 1, got "
                               f"{self.n_points}, {self.n_align_points}, {self.query_draws}")
        if self.lk_window < 3 or self.lk_levels < 0 or not self.fb_threshold > 0:
            raise LiftingError("LiftConfig needs lk_window >= 3, lk_levels >= 0 and fb_threshold > 0")
        return self

    def variant(self) -> str:
        """Folder name of this setting, e.g. ``mask-render-metric-n200``; any other field that
        differs from its default is appended (``...-n200-fb_threshold_inf``)."""
        depth = self.depth_source if self.depth_source == "metric" else f"mono_{self.align}"
        name = f"{self.sampling}-{self.mask_source}-{depth}-n{self.n_points}"
        named = {"sampling", "mask_source", "depth_source", "n_points"} | ({"align"} if depth != "metric" else set())
        default = LiftConfig().to_dict()
        for key, value in self.to_dict().items():
            if key not in named and value != default[key] and not (key == "align" and depth == "metric"):
                name += f"-{key}_{value}".replace(" ", "").replace("[", "").replace("]", "").replace(",", "_")
        return name

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# ------------------------------------------------------------ input checks
def check_intrinsics(K) -> np.ndarray:
    """Return K as a float (3, 3) pinhole matrix, or raise a clear LiftingError."""
    if K is None:
        raise LiftingError("intrinsics K are missing (expected a (3, 3) matrix)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise LiftingError(f"intrinsics K must be a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise LiftingError(f"intrinsics K must have fx, fy > 0 and last row [0, 0, 1], got\n{K}")
    return K


def check_video(rgb, depth=None) -> None:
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


def detect_masks(ep, source: str) -> np.ndarray:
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


# ------------------------------------------------------------ 4. tracking
def to_gray(frames) -> np.ndarray:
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


def track_step(img0, img1, p, alive, window=9, levels=2, fb_threshold=0.5):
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


def track_points(frames, uv, t: int, window: int = 9, levels: int = 2, fb_threshold: float = 0.5):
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


def nearest_pixel(tracks: np.ndarray, H: int, W: int):
    """Integer (u, v) of the pixel nearest to each position (T, n, 2), clipped to the image."""
    u = np.clip(np.rint(np.nan_to_num(tracks[..., 0])), 0, W - 1).astype(int)
    v = np.clip(np.rint(np.nan_to_num(tracks[..., 1])), 0, H - 1).astype(int)
    return u, v


def in_masks(masks: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """(T, n) True where the track's nearest pixel lies inside that frame's mask."""
    T, H, W = masks.shape
    u, v = nearest_pixel(tracks, H, W)
    return inside_image(tracks, H, W) & masks[np.arange(T)[:, None], v, u]


# ------------------------------------------------------- 5. lifting to 3D
def unproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels uv (..., 2) with z-depth z (...) -> camera-frame points (..., 3):  X = z K^-1 [u, v, 1]."""
    K = check_intrinsics(K)
    uv1 = np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1)  # (..., 3) homogeneous pixels
    rays = uv1 @ np.linalg.inv(K).T                                   # (..., 3) with ray z = 1
    return rays * np.asarray(z)[..., None]


def project(X: np.ndarray, K: np.ndarray):
    """Camera-frame points X (..., 3) -> pixels (..., 2) and depth z (...):  [u, v, 1] z = K X."""
    K = check_intrinsics(K)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X @ K.T)[..., :2] / z[..., None]
    return uv, z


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


def lift_tracks(tracks: np.ndarray, valid: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """Lift tracks (T, n, 2) with a depth video (T, H, W) to camera-frame points (T, n, 3).

    A point is valid only if it was valid before and its depth is finite and positive."""
    z = sample_depth(np.asarray(depth), tracks)                      # (T, n)
    with np.errstate(invalid="ignore"):
        valid = valid & np.isfinite(z) & (z > 0)
    points = unproject(tracks.astype(np.float64), np.where(valid, z, 1.0), K)  # (T, n, 3)
    return hold_fill(points, valid).astype(np.float32), valid


def mono_depth(depth: np.ndarray, rng: np.random.Generator, scale=(0.5, 2.0), shift=(-0.3, 0.3),
               noise: float = 0.01):
    """The 'monocular' stand-in for MoGe: d_mono = s (d + noise d eps) + b, eps ~ N(0, 1),
    with one unknown scale s ~ U(scale) and shift b ~ U(shift) per video.

    Returns (d_mono (T, H, W), s, b). Metric depth is d = (d_mono - b) / s up to the noise."""
    s, b = rng.uniform(*scale), rng.uniform(*shift)
    eps = rng.standard_normal(np.shape(depth))
    return (s * depth * (1 + noise * eps) + b).astype(np.float32), float(s), float(b)


def fit_affine(m: np.ndarray, d: np.ndarray):
    """Least squares (a, c) minimising sum_i (a m_i + c - d_i)^2 over the finite pairs."""
    m, d = np.ravel(m).astype(np.float64), np.ravel(d).astype(np.float64)
    ok = np.isfinite(m) & np.isfinite(d)
    if ok.sum() < 2 or np.ptp(m[ok]) == 0:
        raise LiftingError("depth alignment needs at least 2 reference pixels of different depth, got "
                          f"{ok.sum()} finite pixels with {len(np.unique(m[ok]))} distinct depths")
    A = np.stack([m[ok], np.ones(ok.sum())], axis=1)                 # (k, 2)
    (a, c), *_ = np.linalg.lstsq(A, d[ok], rcond=None)
    return float(a), float(c)


def align_to_points(m: np.ndarray, d: np.ndarray, k: int, rng: np.random.Generator):
    """Align a mono depth frame m (H, W) using k random pixels whose metric depth d (H, W) is known."""
    ok = np.flatnonzero(np.isfinite(d.ravel()) & (d.ravel() > 0))
    if len(ok) < k:
        raise LiftingError(f"need {k} pixels of known metric depth for the alignment, found {len(ok)}")
    pick = rng.choice(ok, size=k, replace=False)
    return fit_affine(m.ravel()[pick], d.ravel()[pick])


def align_to_plane(m: np.ndarray, uv: np.ndarray, K: np.ndarray, normal: np.ndarray, offset: float):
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


def episode_depth(ep, cfg: LiftConfig, t: int, rng: np.random.Generator):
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


def table_reference(ep, t: int, margin: float = 0.02):
    """Pixels of the table top at frame t, and the table plane  normal . X = offset  in the camera frame.

    The known reference is the scene's table: its top is the world plane z = 0
    with half sizes ``sim.scene.TABLE_HALF``. A pixel is a table pixel if its
    ray meets that rectangle (``margin`` metres inside the edges) and the
    segmentation shows the static world there (not an object, arm or hand)."""
    from .sim.scene import TABLE_HALF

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


# ---------------------------------------------------- 6. one episode, packaged
def lift_episode(ep, cfg: LiftConfig | None = None, name: str = "") -> DynamicPointCloud:
    """Run steps 1-5 on one episode and package a DynamicPointCloud with ground truth.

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
        t = choose_query_frame(masks, cfg.n_points, rng, cfg.query_std, cfg.query_draws)
        uv = sample_pixels(masks[t], cfg.n_points, rng)                    # (n, 2)
    else:
        t = sample_query_frame(T, rng, cfg.query_std)
        uv = grid_pixels(H, W, cfg.n_points)
    tracks, alive, fb = track_points(ep.rgb, uv, t, cfg.lk_window, cfg.lk_levels, cfg.fb_threshold)
    valid = alive & in_masks(masks, tracks) if cfg.sampling == "mask" else alive
    depth, depth_info = episode_depth(ep, cfg, t, rng)
    points, valid = lift_tracks(tracks, valid, depth, K)
    return _package(ep, cfg, name, t, uv, masks, tracks, points, valid, alive, depth_info)


def _package(ep, cfg, name, t, uv, masks, tracks, points, valid, alive, depth_info) -> DynamicPointCloud:
    from .lifting_metrics import ground_truth  # metrics import this module

    tracks_gt, points_gt, vis = ground_truth(ep, uv, t)
    color = masks if cfg.mask_source == "color" else detect_masks(ep, "color")
    ious = [mask_iou(c, r) for c, r in zip(color, ep.mask)]
    off = np.arange(ep.T) != t
    extra = {"config": cfg.to_dict(), "dataset": ep.extra.get("dataset", ""),
             "valid_fraction": float(valid[off].mean()) if off.any() else 1.0,
             "alive_fraction": float(alive[off].mean()) if off.any() else 1.0,
             "visible_gt_fraction": float(vis[off].mean()) if off.any() else 1.0,
             "valid_but_hidden": float((valid & ~vis)[off].sum() / max(valid[off].sum(), 1)),
             "mask_iou_query": ious[t], "mask_iou_mean": float(np.mean(ious)), **depth_info}
    return DynamicPointCloud(
        points=points, valid=valid, tracks_2d=hold_fill(tracks, valid).astype(np.float32), query_frame=t,
        K=np.asarray(ep.K, np.float64), T_world_cam=np.asarray(ep.T_world_cam, np.float64), episode=name,
        task=ep.task, instruction=ep.instruction, embodiment=ep.embodiment, seed=int(ep.seed),
        depth_source=cfg.depth_source, mask_source=cfg.mask_source, sampling=cfg.sampling,
        points_gt=points_gt, tracks_gt=tracks_gt, extra=extra).validate()
