"""How a :class:`~minimotovla.viewer.recording.Recording` is drawn into a viser scene.

:class:`SceneView` draws a Recording into any viser scene (the live server's,
or the one the static export serialises) and moves it to frame ``t``: only
node transforms and layer points change per frame; meshes are sent once.
"""
from __future__ import annotations

import contextlib
import io
import re

import numpy as np

from ..geometry import matrix_to_quat
from .meshes import ViewerError, posed_geom_mesh
from .recording import FRUSTUM_DEPTH, POINT_SIZE, TRAIL_MAX_POINTS, Layer, Recording


@contextlib.contextmanager
def quiet():
    """Silence viser's own banner (we print our own URL)."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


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
