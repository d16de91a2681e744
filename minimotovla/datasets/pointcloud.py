"""Dynamic point clouds on disk: the output of lifting, the input of stage 1.

A *dynamic point cloud* is the 3D trajectory of n points on the hand or
gripper over an episode's T frames, in the **camera frame** (OpenCV axes:
x right, y down, z forward, metres), as in the paper. It is written by
``minimotovla.lifting.pipeline`` and read by the datasets, the training stages and the
viewer.

Arrays::

    points     (T, n, 3) float32   lifted 3D positions (camera frame)
    valid      (T, n) bool         False where a point was lost (left the image,
                                   failed the forward-backward check, bad depth)
    tracks_2d  (T, n, 2) float32   pixel tracks (u, v) behind the lift (2D ablation)
    points_gt  (T, n, 3) | None    simulator ground truth (scoring and viewing only,
    tracks_gt  (T, n, 2) | None    never model input)
    K (3, 3), T_world_cam (4, 4)   the camera of the source episode

Several query frames (``LiftConfig.n_queries`` = k > 1): the n points are k
blocks of n / k, block j sampled at frame ``extra["query_frames"][j]``
(``query_frame`` is the first); :meth:`DynamicPointCloud.point_query_frames`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import schema as sc
from .npz import build_checked, load_npz, save_npz


class PointCloudError(ValueError):
    """A missing, corrupt or inconsistent dynamic point cloud (file)."""


@dataclass
class DynamicPointCloud:
    points: np.ndarray            # (T, n, 3) camera frame, metres
    valid: np.ndarray             # (T, n) bool
    tracks_2d: np.ndarray         # (T, n, 2) pixels
    query_frame: int              # frame t where the points were sampled
    K: np.ndarray                 # (3, 3) intrinsics
    T_world_cam: np.ndarray       # (4, 4) camera-to-world (OpenCV camera axes)
    episode: str = ""             # source episode file name
    task: str = ""                # task name of the source episode
    instruction: str = ""         # language instruction
    embodiment: str = ""          # "robot" or "human"
    seed: int = -1                # seed of the source episode
    depth_source: str = "metric"  # "metric" (rendered) or "mono" (affine-ambiguous estimate, aligned)
    mask_source: str = "render"   # "render" (segmentation) or "color" (RGB detector)
    sampling: str = "mask"        # "mask" (inside the hand/gripper) or "grid" (whole image)
    points_gt: np.ndarray | None = None   # (T, n, 3) ground truth, camera frame
    tracks_gt: np.ndarray | None = None   # (T, n, 2) ground-truth pixel tracks
    extra: dict = field(default_factory=dict)  # free-form JSON-able metadata

    @property
    def T(self) -> int:
        return int(self.points.shape[0])

    @property
    def n(self) -> int:
        return int(self.points.shape[1])

    def point_query_frames(self) -> np.ndarray:
        """(n,) the query frame of every point: ``extra["query_frames"]`` holds one per block of
        points (lifting with several query frames), else every point has ``query_frame``."""
        frames = self.extra.get("query_frames") or [self.query_frame]
        if not isinstance(frames, list) or self.n % len(frames) or \
                not all(isinstance(t, int) and 0 <= t < self.T for t in frames):
            raise PointCloudError(f"point cloud {self.episode!r}: extra['query_frames'] = {frames!r} "
                                  f"does not fit {self.n} points and {self.T} frames")
        return np.repeat(np.asarray(frames), self.n // len(frames))

    def validate(self) -> DynamicPointCloud:
        T, n = self.points.shape[:2] if self.points.ndim == 3 else (None, None)
        if self.points.ndim != 3 or self.points.shape[2] != 3:
            raise PointCloudError(f"points must be (T, n, 3), got {self.points.shape}")
        checks = {"valid": (T, n), "tracks_2d": (T, n, 2), "K": (3, 3), "T_world_cam": (4, 4)}
        for opt in ("points_gt", "tracks_gt"):
            if getattr(self, opt) is not None:
                checks[opt] = (T, n, 3) if opt == "points_gt" else (T, n, 2)
        for name, shape in checks.items():
            if np.shape(getattr(self, name)) != shape:
                raise PointCloudError(f"{name} has shape {np.shape(getattr(self, name))}, expected {shape}")
        if not 0 <= self.query_frame < T:
            raise PointCloudError(f"query_frame {self.query_frame} outside 0..{T - 1}")
        self.point_query_frames()
        if not np.all(np.isfinite(self.points[self.valid])):
            raise PointCloudError("valid points contain NaN or inf")
        return self


_ARRAYS = ("points", "valid", "tracks_2d", "K", "T_world_cam", "points_gt", "tracks_gt")


def save_pointcloud(pc: DynamicPointCloud, path: str | Path) -> Path:
    """Validate and write ``pc`` to ``path`` (``.npz``) atomically."""
    pc.validate()
    arrays = {k: getattr(pc, k) for k in _ARRAYS if getattr(pc, k) is not None}
    meta = {k: v for k, v in pc.__dict__.items() if k not in _ARRAYS}
    meta["query_frame"], meta["seed"] = int(pc.query_frame), int(pc.seed)
    return save_npz(path, meta, arrays)


FRAMES_MAX = 10**7
# the metadata of a point-cloud file: every field's type and range (datasets/schema.py)
META_SCHEMA = {"query_frame": sc.integer(0, FRAMES_MAX), "episode": sc.text(), "task": sc.text(),
               "instruction": sc.text(), "embodiment": sc.text(), "seed": sc.integer(-1, 2**63 - 1),
               "depth_source": sc.text(("metric", "mono")), "mask_source": sc.text(("render", "color")),
               "sampling": sc.text(("mask", "grid")), "extra": sc.obj}
FRACTION = sc.number(0, 1, allow_nan=True)
# the keys of extra that are read (lifting/cli.py, the viewer, the reports)
EXTRA_SCHEMA = {"config": sc.obj, "dataset": sc.text(), "episode_path": sc.text(),
                "query_frames": sc.list_of(sc.integer(0, FRAMES_MAX), 1), "source_stamp": sc.list_of(sc.integer(0, 2**63)),
                "valid_fraction": FRACTION, "alive_fraction": FRACTION, "visible_gt_fraction": FRACTION,
                "valid_but_hidden": FRACTION, "mask_iou_mean": FRACTION, "mask_iou_query": FRACTION}
FLOAT = "fiu"  # a number: float, or int where a writer used ints
# the arrays: (dtype kinds, number of axes), checked from the .npy headers before decompressing (datasets/npz.py)
ARRAY_RULES = {"points": (FLOAT, 3), "valid": ("b", 2), "tracks_2d": (FLOAT, 3), "K": (FLOAT, 2),
               "T_world_cam": (FLOAT, 2), "points_gt": (FLOAT, 3), "tracks_gt": (FLOAT, 3)}


def load_pointcloud(path: str | Path) -> DynamicPointCloud:
    """Read and validate a dynamic point cloud: the arrays' headers before decompressing
    (:data:`ARRAY_RULES`), the metadata's fields (:data:`META_SCHEMA`), then the shapes; clear
    PointCloudError if bad."""
    data, meta = load_npz(path, PointCloudError, "point-cloud", ARRAY_RULES)
    where = f"point-cloud file {path}"
    sc.check_fields(meta, META_SCHEMA, PointCloudError, where)
    sc.check_fields(meta.get("extra", {}), EXTRA_SCHEMA, PointCloudError, f"{where}: extra")
    return build_checked(DynamicPointCloud, data, meta, PointCloudError, "point-cloud", path)
