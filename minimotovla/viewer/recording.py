"""What the viewer draws for one episode: a :class:`Recording` of named :class:`Layer` s.

A :class:`Recording` holds everything for one episode as plain numpy arrays in
the **world** frame: the scene's geoms (posed per frame by their bodies), the
camera with its RGB frames, the end-effector frame, and named *layers*:

- points  ``(T, n, 3)``     a dynamic point cloud (ground truth, lifted, ...)
                             with a fading trail of its past positions;
- chunk   ``(S, c, n, 3)``  a predicted future point-cloud chunk made at
                             frame ``steps[s]`` (shown until the next one);
- path    ``(S, c, 4, 4)``  a predicted chunk of end-effector poses.

Point clouds live in the camera frame (OpenCV axes, as in the paper);
``add_points(..., frame="camera")`` maps them to the world with ``T_world_cam``::

    p_world = R_wc p_cam + t_wc          (T_world_cam = [[R_wc, t_wc], [0, 1]])

How a Recording is drawn into viser is ``scene.py``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..datasets.episode import Episode
from ..datasets.pointcloud import DynamicPointCloud
from ..geometry import transform_points
from .meshes import ViewerError, pose_from_q

# Colours of the standard layers (RGB 0-255), also used by the screenshot test.
COLORS = {
    "ground truth": (0, 170, 60),
    "lifted metric": (255, 0, 200),
    "lifted mono": (255, 140, 0),
    "predicted points": (0, 90, 255),
    "predicted actions": (220, 20, 20),
}
TRAIL_FRAMES = 6       # frames of past trajectory shown behind each point cloud
TRAIL_MAX_POINTS = 48  # trails are drawn for at most this many points (decimation)
POINT_SIZE = 0.006     # metres
FRUSTUM_DEPTH = 0.06   # distance (m) from the camera centre to the image drawn on its frustum


# ------------------------------------------------------------ the Recording
@dataclass
class Layer:
    """One named, toggleable thing drawn over time (see the module docstring)."""

    name: str                 # shown in the layer toggles, e.g. "lifted metric"
    kind: str                 # "points" (T, n, 3), "chunk" (S, c, n, 3) or "path" (S, c, 4, 4)
    data: np.ndarray          # world frame, shapes as in `kind`
    color: tuple              # RGB 0-255
    valid: np.ndarray | None = None  # (T, n) bool, points only: False hides a lost point
    steps: np.ndarray | None = None  # (S,) int frames at which each chunk was predicted (chunk/path)
    trail: int = TRAIL_FRAMES        # points only: frames of fading trail (0: none)
    hold: int | None = None          # chunk/path: frames a chunk stays from its step (None: until the next one)

    def index_at(self, t: int) -> int:
        """Row of ``data`` to show at frame ``t`` (-1: nothing yet, or the last chunk's ``hold`` is over)."""
        if self.kind == "points":
            return t
        i = int(np.searchsorted(self.steps, t, side="right")) - 1
        return -1 if i >= 0 and self.hold is not None and t - self.steps[i] >= self.hold else i


@dataclass
class Recording:
    """What the viewer shows for one episode; every array in the world frame."""

    T: int                          # frames
    fps: float                      # playback rate of the recording (Hz)
    K: np.ndarray                   # (3, 3) intrinsics of the dataset camera
    T_world_cam: np.ndarray         # (4, 4) camera-to-world, OpenCV camera axes
    image_size: tuple               # (H, W) of the camera images
    T_world_base: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4) robot base frame (frame="base")
    rgb: np.ndarray | None = None   # (T, H, W, 3) uint8 camera frames (None: frustum without image)
    body_names: list = field(default_factory=list)         # B body names
    body_pos: np.ndarray | None = None                     # (T, B, 3) world positions
    body_quat: np.ndarray | None = None                    # (T, B, 4) world orientations (w, x, y, z)
    geoms: list = field(default_factory=list)              # [(body index, type, size (3,), pos, quat, rgba)]
    ee: np.ndarray | None = None    # (T, 4, 4) end-effector (pinch) poses, or None (human episodes)
    layers: dict = field(default_factory=dict)             # name -> Layer, in drawing order
    title: str = ""                 # one line: episode, task, model
    info: dict = field(default_factory=dict)               # instruction, embodiment, seed, success, ...
    notes: list = field(default_factory=list)              # what is missing, said in the viewer

    @classmethod
    def from_episode(cls, ep: Episode, title: str = "") -> Recording:
        """The scene of an episode: geoms posed per frame, camera + RGB, end-effector."""
        ep.validate()
        geoms = [(int(b), str(t), np.asarray(s, float), np.asarray(p, float), np.asarray(q, float),
                  np.asarray(c, float)) for b, t, s, p, q, c in zip(ep.geom_body, ep.geom_type, ep.geom_size,
                                                                     ep.geom_pos, ep.geom_quat, ep.geom_rgba)]
        rec = cls(T=ep.T, fps=float(ep.fps), K=np.asarray(ep.K, float), T_world_cam=np.asarray(ep.T_world_cam, float),
                  image_size=ep.image_size, T_world_base=np.asarray(ep.T_world_base, float), rgb=ep.rgb,
                  body_names=list(ep.body_names),
                  body_pos=np.asarray(ep.body_pos, float), body_quat=np.asarray(ep.body_quat, float), geoms=geoms,
                  title=title or f"{ep.task} (seed {ep.seed}, {ep.embodiment})",
                  info={"instruction": ep.instruction, "task": ep.task, "embodiment": ep.embodiment,
                        "seed": int(ep.seed), "success": bool(ep.success)})
        if ep.q is not None:
            rec.ee = pose_from_q(ep.q, ep.T_world_base)  # (T, 4, 4)
        else:
            rec.notes.append("no proprioception in this episode (video only): no end-effector frame")
        return rec

    @classmethod
    def camera_only(cls, T: int, K, T_world_cam, image_size, fps: float = 5.0, title: str = "") -> Recording:
        """A recording without a scene (e.g. point clouds whose source episode is missing)."""
        return cls(T=int(T), fps=float(fps), K=np.asarray(K, float), T_world_cam=np.asarray(T_world_cam, float),
                   image_size=tuple(image_size), title=title)

    def frames(self, t0: int, t1: int) -> Recording:
        """The frames ``t0 .. t1 - 1`` alone (e.g. one frame, for a still): every per-frame array cut; of each
        chunk layer, the chunk in force at ``t0`` (shown from the first frame) and those made before ``t1``."""
        if not 0 <= t0 < t1 <= self.T:
            raise ViewerError(f"frames must satisfy 0 <= t0 < t1 <= {self.T}, got {t0}, {t1}")
        cut = lambda x: None if x is None else x[t0:t1]                                      # noqa: E731
        rec = replace(self, T=t1 - t0, rgb=cut(self.rgb), body_pos=cut(self.body_pos), body_quat=cut(self.body_quat),
                      ee=cut(self.ee), layers={}, info=dict(self.info), notes=list(self.notes))
        for name, layer in self.layers.items():
            if layer.kind == "points":
                rec.layers[name] = replace(layer, data=layer.data[t0:t1], valid=layer.valid[t0:t1])
                continue
            now = layer.index_at(t0)                                     # -1: none in force at t0
            keep = [i for i, step in enumerate(layer.steps) if i == now or t0 < step < t1]
            if keep:
                rec.layers[name] = replace(layer, data=layer.data[keep], steps=np.maximum(layer.steps[keep] - t0, 0))
        return rec

    # --------------------------------------------------------------- layers
    def _to_world(self, x: np.ndarray, frame: str) -> np.ndarray:
        if frame == "world":
            return x
        if frame == "camera":
            return transform_points(self.T_world_cam, x)
        if frame == "base":
            return transform_points(self.T_world_base, x)
        raise ViewerError(f"frame must be 'camera', 'world' or 'base', got {frame!r}")

    def add_points(self, name: str, points, color=None, frame: str = "camera", valid=None,
                   steps=None, trail: int = TRAIL_FRAMES, hold: int | None = None) -> Layer:
        """Add a dynamic point cloud ``(T, n, 3)`` or a predicted chunk ``(S, c, n, 3)``
        (made at frames ``steps``, default ``0..S-1``), given in ``frame``. ``valid``: (T, n), or (S, c, n)
        for a chunk, whose untracked entries are then drawn on a tracked point of the same chunk element
        (hidden under it: a chunk keeps its number of points). ``hold``: frames a chunk stays shown (None: until
        the next one; :attr:`Layer.hold`)."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim not in (3, 4) or p.shape[-1] != 3:
            raise ViewerError(f"layer {name!r}: points must be (T, n, 3) or (S, c, n, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ViewerError(f"layer {name!r}: points contain NaN or inf")
        if p.ndim == 3:
            if p.shape[0] != self.T:
                raise ViewerError(f"layer {name!r}: points have {p.shape[0]} frames, the episode has {self.T}")
            v = np.ones(p.shape[:2], bool) if valid is None else np.asarray(valid, bool)
            if v.shape != p.shape[:2]:
                raise ViewerError(f"layer {name!r}: valid has shape {v.shape}, expected {p.shape[:2]}")
            layer = Layer(name, "points", self._to_world(p, frame), _color(name, color), valid=v, trail=trail)
        else:
            if valid is not None:
                p = _hide_untracked(name, p, np.asarray(valid, bool))
            layer = Layer(name, "chunk", self._to_world(p, frame), _color(name, color),
                          steps=self._steps(name, steps, p.shape[0]), hold=hold)
        self.layers[name] = layer
        return layer

    def add_path(self, name: str, poses, color=None, frame: str = "world", steps=None) -> Layer:
        """Add a predicted chunk of end-effector poses: ``(S, c, 4, 4)`` transforms or
        ``(S, c, 7)`` proprio vectors (q's convention, ``frame="base"``), made at ``steps``."""
        x = np.asarray(poses, dtype=np.float64)
        if x.ndim == 3 and x.shape[-1] == 7:
            x, frame = pose_from_q(x, self.T_world_base), "world"
        if x.ndim != 4 or x.shape[-2:] != (4, 4) or not np.all(np.isfinite(x)):
            raise ViewerError(f"layer {name!r}: poses must be finite (S, c, 4, 4) or (S, c, 7), got {x.shape}")
        if frame != "world":
            M = self.T_world_cam if frame == "camera" else self.T_world_base
            x = M @ x
        layer = Layer(name, "path", x, _color(name, color), steps=self._steps(name, steps, x.shape[0]))
        self.layers[name] = layer
        return layer

    def _steps(self, name: str, steps, S: int) -> np.ndarray:
        steps = np.arange(S) if steps is None else np.asarray(steps, dtype=np.int64)
        if steps.shape != (S,) or (S and (steps.min() < 0 or steps.max() >= self.T or np.any(np.diff(steps) <= 0))):
            raise ViewerError(f"layer {name!r}: steps must be {S} increasing frame indices in 0..{self.T - 1}")
        return steps

    def add_pointcloud(self, pc: DynamicPointCloud, name: str | None = None) -> Layer:
        """Add a lifted dynamic point cloud (and its ground truth, once) as layers."""
        pc.validate()
        if pc.T != self.T:
            raise ViewerError(f"point cloud of {pc.episode or 'an episode'} has {pc.T} frames, the recording {self.T}")
        if not np.allclose(pc.T_world_cam, self.T_world_cam, atol=1e-6):
            self.notes.append(f"{name or pc.depth_source}: its T_world_cam differs from the episode's; drawn with its own")
        name = name or f"lifted {pc.depth_source}"
        if pc.points_gt is not None and "ground truth" not in self.layers:
            gt = transform_points(pc.T_world_cam, pc.points_gt.astype(np.float64))
            self.add_points("ground truth", gt, frame="world")
        return self.add_points(name, transform_points(pc.T_world_cam, pc.points.astype(np.float64)),
                               frame="world", valid=pc.valid)


def _hide_untracked(name: str, p: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``p`` (S, c, n, 3) with each untracked entry moved onto the first tracked point of its chunk element
    (onto the sample's first tracked point where the element has none; left where the sample has none)."""
    if valid.shape != p.shape[:3]:
        raise ViewerError(f"layer {name!r}: valid has shape {valid.shape}, expected {p.shape[:3]}")
    p = p.copy()
    for s in range(p.shape[0]):
        if not valid[s].any():
            continue
        fallback = p[s][valid[s]][0]                                   # (3,)
        for k in range(p.shape[1]):
            p[s, k, ~valid[s, k]] = p[s, k][valid[s, k]][0] if valid[s, k].any() else fallback
    return p


def _color(name: str, color) -> tuple:
    if color is None:
        base = name.split(" (")[0]
        color = COLORS.get(base, (30, 30, 30))
    c = tuple(int(v) for v in np.asarray(color).reshape(-1))
    if len(c) != 3 or min(c) < 0 or max(c) > 255:
        raise ViewerError(f"layer {name!r}: color must be 3 integers in 0..255, got {color!r}")
    return c
