"""What the viewer draws (a Recording) and how it is drawn into a viser scene (SceneView).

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

:class:`SceneView` draws a Recording into any viser scene (the live server's,
or the one the static export serialises) and moves it to frame ``t``: only
node transforms and layer points change per frame; meshes are sent once.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .episode import Episode
from .pointcloud import DynamicPointCloud
from .viewer_meshes import ViewerError, matrix_to_quat, pose_from_q, posed_geom_mesh, transform_points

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

    def index_at(self, t: int) -> int:
        """Row of ``data`` to show at frame ``t`` (-1: nothing yet)."""
        if self.kind == "points":
            return t
        return int(np.searchsorted(self.steps, t, side="right")) - 1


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
    def from_episode(cls, ep: Episode, title: str = "") -> "Recording":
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
    def camera_only(cls, T: int, K, T_world_cam, image_size, fps: float = 5.0, title: str = "") -> "Recording":
        """A recording without a scene (e.g. point clouds whose source episode is missing)."""
        return cls(T=int(T), fps=float(fps), K=np.asarray(K, float), T_world_cam=np.asarray(T_world_cam, float),
                   image_size=tuple(image_size), title=title)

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
                   steps=None, trail: int = TRAIL_FRAMES) -> Layer:
        """Add a dynamic point cloud ``(T, n, 3)`` or a predicted chunk ``(S, c, n, 3)``
        (made at frames ``steps``, default ``0..S-1``), given in ``frame``."""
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
            layer = Layer(name, "chunk", self._to_world(p, frame), _color(name, color),
                          steps=self._steps(name, steps, p.shape[0]))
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


def _color(name: str, color) -> tuple:
    if color is None:
        base = name.split(" (")[0]
        color = COLORS.get(base, (30, 30, 30))
    c = tuple(int(v) for v in np.asarray(color).reshape(-1))
    if len(c) != 3 or min(c) < 0 or max(c) > 255:
        raise ViewerError(f"layer {name!r}: color must be 3 integers in 0..255, got {color!r}")
    return c


# ------------------------------------------------- drawing into a viser scene
def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_") or "layer"


class SceneView:
    """A Recording drawn into a viser scene; :meth:`set_frame` moves it to frame t.

    Scene nodes (names the tests check)::

        /world                 world frame axes
        /scene/<body>          one frame per body, moved per frame; its geoms are
        /scene/<body>/g<i>     meshes sent once
        /camera, /camera/frustum   dataset camera with the current RGB frame
        /ee                    end-effector frame (robot episodes)
        /layers/<layer>/points, /layers/<layer>/trail, /layers/<layer>/path, /layers/<layer>/poses
    """

    def __init__(self, scene, rec: Recording, jpeg_quality: int = 80, environment: str | None = None):
        """``environment``: None for plain lights (true colours, and fast in software WebGL,
        where viser's image-based lighting costs tens of seconds per page), or one of
        viser's HDRI presets (e.g. ``"city"``) for nicer shading on a GPU."""
        self.scene, self.rec, self.jpeg_quality = scene, rec, jpeg_quality
        self.nodes: dict = {}   # node name -> viser handle
        self.groups: dict = {"scene": [], "camera": [], "end-effector": [], "frames": []}
        self.hidden: set = set()  # groups toggled off
        self.t = -1
        self._light(environment)
        self._draw_static()
        for layer in rec.layers.values():
            self._draw_layer(layer)
        self.set_frame(0)

    def _light(self, environment: str | None) -> None:
        self.scene.configure_environment_map(hdri=environment)
        if environment is None:  # a sky/ground hemisphere besides viser's default lights
            self.nodes["/lights/sky"] = self.scene.add_light_hemisphere(
                "/lights/sky", sky_color=(255, 255, 255), ground_color=(110, 100, 90), intensity=2.0)

    def _add(self, group: str, name: str, handle):
        self.nodes[name] = handle
        self.groups.setdefault(group, []).append(handle)
        return handle

    def _draw_static(self) -> None:
        rec, sc = self.rec, self.scene
        self._add("frames", "/world", sc.add_frame("/world", axes_length=0.1, axes_radius=0.003))
        self._moving = self._moving_bodies()
        for b in sorted({g[0] for g in rec.geoms}):
            name = f"/scene/{_slug(rec.body_names[b])}"
            self._add("scene", name, sc.add_frame(name, show_axes=False, position=rec.body_pos[0, b],
                                                  wxyz=rec.body_quat[0, b]))
        for i, (b, kind, size, pos, quat, rgba) in enumerate(rec.geoms):
            if rgba[3] <= 0:
                continue  # invisible (e.g. collision-only) geom
            V, F = posed_geom_mesh(kind, size, pos, quat)
            name = f"/scene/{_slug(rec.body_names[b])}/g{i}_{kind}"
            self._add("scene", name, sc.add_mesh_simple(
                name, V, F, color=tuple(int(c) for c in np.round(rgba[:3] * 255)),
                opacity=None if rgba[3] >= 1 else float(rgba[3]), flat_shading=kind in ("box", "plane"),
                side="double" if kind == "plane" else "front", cast_shadow=False, receive_shadow=False))
        self._draw_camera()
        if rec.ee is not None:
            self._add("end-effector", "/ee", sc.add_frame("/ee", axes_length=0.06, axes_radius=0.004,
                                                          position=rec.ee[0, :3, 3], wxyz=matrix_to_quat(rec.ee[0, :3, :3])))

    def _moving_bodies(self) -> list:
        rec = self.rec
        if rec.body_pos is None:
            return []
        moved = np.ptp(rec.body_pos, axis=0).max(-1) + np.ptp(rec.body_quat, axis=0).max(-1)  # (B,)
        used = {g[0] for g in rec.geoms}
        return [b for b in range(len(rec.body_names)) if moved[b] > 1e-9 and b in used]

    def _draw_camera(self) -> None:
        rec, sc = self.rec, self.scene
        H, W = rec.image_size
        fov = 2 * np.arctan2(H / 2, rec.K[1, 1])  # vertical field of view
        cam = sc.add_frame("/camera", axes_length=0.05, axes_radius=0.003, position=rec.T_world_cam[:3, 3],
                           wxyz=matrix_to_quat(rec.T_world_cam[:3, :3]))
        self._add("camera", "/camera", cam)
        image = None if rec.rgb is None else rec.rgb[0]
        # viser sizes a frustum to a fixed volume: its depth is scale / cbrt(tan(fov/2)^2 aspect / 3)
        scale = FRUSTUM_DEPTH * np.cbrt(np.tan(fov / 2) ** 2 * (W / H) / 3)
        self._add("camera", "/camera/frustum", sc.add_camera_frustum(
            "/camera/frustum", fov=float(fov), aspect=W / H, scale=float(scale), thickness=0.002, color=(40, 40, 40),
            image=image, format="jpeg", jpeg_quality=self.jpeg_quality, cast_shadow=False, receive_shadow=False))

    def _draw_layer(self, layer: Layer) -> None:
        sc, base = self.scene, f"/layers/{_slug(layer.name)}"
        group = layer.name
        if layer.kind in ("points", "chunk"):
            n = int(np.prod(layer.data.shape[1:-1]))
            colors = _chunk_colors(layer) if layer.kind == "chunk" else np.array(layer.color, np.uint8)
            self._add(group, base + "/points", sc.add_point_cloud(
                base + "/points", np.zeros((n, 3), np.float32), colors=colors, point_size=POINT_SIZE,
                point_shape="circle", point_shading="flat", precision="float32"))
            if layer.kind == "points" and layer.trail > 0:
                m = len(_trail_points(layer))
                segs = np.zeros((m * layer.trail, 2, 3), np.float32)
                self._add(group, base + "/trail", sc.add_line_segments(
                    base + "/trail", segs, colors=_trail_colors(layer, m), thickness=0.0015))
        else:  # path: a polyline through the c poses plus small axes at each
            c = layer.data.shape[1]
            self._add(group, base + "/path", sc.add_line_segments(
                base + "/path", np.zeros((max(c - 1, 1), 2, 3), np.float32), colors=layer.color, thickness=0.003))
            self._add(group, base + "/poses", sc.add_batched_axes(
                base + "/poses", np.tile([1.0, 0, 0, 0], (c, 1)), np.zeros((c, 3)), axes_length=0.025,
                axes_radius=0.002))

    # ------------------------------------------------------------ per frame
    def set_frame(self, t: int) -> None:
        """Move every dynamic node to frame ``t`` (bodies, image, end-effector, layers)."""
        rec = self.rec
        t = int(np.clip(t, 0, rec.T - 1))
        for b in self._moving:
            node = self.nodes[f"/scene/{_slug(rec.body_names[b])}"]
            node.position, node.wxyz = rec.body_pos[t, b], rec.body_quat[t, b]
        if rec.rgb is not None and t != self.t:
            self.nodes["/camera/frustum"].image = rec.rgb[t]
        if rec.ee is not None:
            self.nodes["/ee"].position, self.nodes["/ee"].wxyz = rec.ee[t, :3, 3], matrix_to_quat(rec.ee[t, :3, :3])
        for layer in rec.layers.values():
            self._set_layer_frame(layer, t)
        self.t = t

    def _set_layer_frame(self, layer: Layer, t: int) -> None:
        base, i = f"/layers/{_slug(layer.name)}", layer.index_at(t)
        shown = layer.name not in self.hidden
        if layer.kind == "points":
            pts = layer.data[t][layer.valid[t]]  # (n_valid, 3)
            node = self.nodes[base + "/points"]
            node.visible = shown and len(pts) > 0  # every point lost: show none
            if len(pts):
                node.points = pts.astype(np.float32)
            if layer.trail > 0:
                self.nodes[base + "/trail"].points = _trail_segments(layer, t)
        elif layer.kind == "chunk":
            node = self.nodes[base + "/points"]
            node.visible = shown and i >= 0  # nothing before the first prediction
            if i >= 0:
                node.points = layer.data[i].reshape(-1, 3).astype(np.float32)  # (c * n, 3)
        else:
            path, poses = self.nodes[base + "/path"], self.nodes[base + "/poses"]
            path.visible = poses.visible = shown and i >= 0
            if i >= 0:
                P = layer.data[i]  # (c, 4, 4)
                ends = P[:, :3, 3]
                path.points = np.stack([ends[:-1], ends[1:]], 1).astype(np.float32) if len(P) > 1 \
                    else np.stack([ends, ends], 1).astype(np.float32)  # (c - 1, 2, 3)
                poses.batched_positions = ends.astype(np.float32)
                poses.batched_wxyzs = matrix_to_quat(P[:, :3, :3]).astype(np.float32)

    def set_visible(self, group: str, visible: bool) -> None:
        """Show or hide one group: a layer's name, or "scene", "camera", "end-effector", "frames"."""
        if group not in self.groups:
            raise ViewerError(f"no layer {group!r}; have {sorted(self.groups)}")
        (self.hidden.discard if visible else self.hidden.add)(group)
        for handle in self.groups[group]:
            handle.visible = bool(visible)
        if group in self.rec.layers:
            self._set_layer_frame(self.rec.layers[group], max(self.t, 0))  # e.g. a chunk stays hidden before its step

    def remove(self) -> None:
        """Remove every node this view added."""
        for name in ("/world", "/scene", "/camera", "/ee", "/layers", "/lights"):
            self.scene.remove_by_name(name)
        self.nodes, self.groups = {}, {}

    def camera_view(self, distance: float = 0.6) -> dict:
        """The dataset camera's viewpoint for the browser: its orientation and vertical
        fov, placed just past the frustum's image plane (which would otherwise fill
        the view), looking ``distance`` metres ahead."""
        T, (H, _) = self.rec.T_world_cam, self.rec.image_size
        pos = T[:3, 3] + 1.1 * FRUSTUM_DEPTH * T[:3, 2]
        return {"position": pos, "look_at": pos + distance * T[:3, 2], "up": -T[:3, 1],
                "fov": float(2 * np.arctan2(H / 2, self.rec.K[1, 1]))}


def _trail_points(layer: Layer) -> np.ndarray:
    """Indices of the points that get a trail (decimated to TRAIL_MAX_POINTS)."""
    n = layer.data.shape[1]
    return np.linspace(0, n - 1, min(n, TRAIL_MAX_POINTS)).round().astype(int)


def _trail_colors(layer: Layer, m: int) -> np.ndarray:
    """(m * L, 2, 3) segment colours fading from the layer colour to white with age."""
    L = layer.trail
    age = np.arange(L + 1) / (L + 1)  # 0 (now) .. nearly 1 (oldest)
    c = np.asarray(layer.color, float)[None] * (1 - age[:, None]) + 255 * age[:, None]  # (L + 1, 3)
    seg = np.stack([c[:-1], c[1:]], 1)  # (L, 2, 3): segment k joins frames t-k and t-k-1
    return np.repeat(seg[None], m, 0).reshape(-1, 2, 3).astype(np.uint8)


def _trail_segments(layer: Layer, t: int) -> np.ndarray:
    """(m * L, 2, 3) segments from frame t-k to t-k-1; collapsed (zero length) where a
    frame is before the start or a point is invalid at either end."""
    idx, L = _trail_points(layer), layer.trail
    k = np.arange(L)
    a, b = np.clip(t - k, 0, None), np.clip(t - k - 1, 0, None)            # (L,)
    pa, pb = layer.data[a][:, idx], layer.data[b][:, idx]                  # (L, m, 3)
    ok = (t - k - 1 >= 0)[:, None] & layer.valid[a][:, idx] & layer.valid[b][:, idx]  # (L, m)
    pb = np.where(ok[..., None], pb, pa)
    return np.stack([pa, pb], 2).transpose(1, 0, 2, 3).reshape(-1, 2, 3).astype(np.float32)  # (m * L, 2, 3)


def _chunk_colors(layer: Layer) -> np.ndarray:
    """(c * n, 3): the layer colour, lighter for later chunk elements."""
    c, n = layer.data.shape[1:3]
    fade = np.linspace(0, 0.6, c)[:, None]  # (c, 1)
    col = np.asarray(layer.color, float)[None] * (1 - fade) + 255 * fade  # (c, 3)
    return np.repeat(col, n, 0).astype(np.uint8)
