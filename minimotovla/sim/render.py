"""Offscreen rendering of the fixed camera: RGB, metric depth and body segmentation.

Two OpenGL passes per frame (``mujoco.Renderer`` would take three):

1. the normal shaded image -> ``rgb`` (H, W, 3) uint8;
2. the segmentation image (every geom drawn in a flat colour that encodes its
   index in the scene, ``mjRND_SEGMENT`` + ``mjRND_IDCOLOR``) -> ``seg_body``
   (H, W) int16, the body id of each pixel's geom (-1 = nothing), and from the
   same pass the depth buffer -> ``depth`` (H, W) float32 metres.

The depth buffer holds d in [0, 1]; with near/far clipping distances n, f the
camera-frame depth is ``z = n / (1 - d (1 - n / f))`` (the inverse of
OpenGL's perspective mapping), computed in float64.

Speed (see ``scene.add_table_and_camera``): no multisampling, coarse capsule
tessellation, shadows/reflections/skybox/haze off, and no infinite planes.
OpenGL's image origin is the bottom-left corner, so images are flipped.
"""
from __future__ import annotations

import os

import mujoco
import numpy as np

_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_HAZE")


class CameraRenderer:
    """An offscreen GL context + MuJoCo scene for one model, camera and image size."""

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int):
        self.model, self.H, self.W = model, height, width
        try:
            self.gl = mujoco.GLContext(width, height)
            self.gl.make_current()
        except Exception as exc:  # no EGL driver / display: say what to do
            raise RuntimeError(f"cannot create an offscreen OpenGL context with MUJOCO_GL="
                               f"{os.environ.get('MUJOCO_GL')!r} ({exc}); try MUJOCO_GL=osmesa (software) "
                               f"or MUJOCO_GL=glfw (with a display), set before importing mujoco") from exc
        self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.ctx)
        self.scene = mujoco.MjvScene(model, maxgeom=max(200, 2 * model.ngeom))
        for flag in _OFF_FLAGS:
            self.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
        self.opt, self.cam = mujoco.MjvOption(), mujoco.MjvCamera()
        self.cam.type, self.cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, model.camera(camera).id
        self.rect = mujoco.MjrRect(0, 0, width, height)
        extent = model.stat.extent
        self.near, self.far = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def render(self, data: mujoco.MjData) -> dict:
        """rgb (H, W, 3) uint8, depth (H, W) float32 m, seg_body (H, W) int16."""
        self.gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self.opt, None, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        rgb = np.empty((self.H, self.W, 3), np.uint8)
        mujoco.mjr_render(self.rect, self.scene, self.ctx)
        mujoco.mjr_readPixels(rgb, None, self.rect, self.ctx)
        ids, zbuf = np.empty((self.H, self.W, 3), np.uint8), np.empty((self.H, self.W), np.float32)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self.rect, self.scene, self.ctx)
            mujoco.mjr_readPixels(ids, zbuf, self.rect, self.ctx)
        finally:
            self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        depth = self.near / (1.0 - zbuf.astype(np.float64) * (1.0 - self.near / self.far))
        return {"rgb": rgb[::-1].copy(), "depth": depth[::-1].astype(np.float32), "seg_body": self._bodies(ids)[::-1].copy()}

    def _bodies(self, ids: np.ndarray) -> np.ndarray:
        """Decode segment colours (scene geom index + 1, 24-bit) into body ids (-1: none)."""
        seg = ids[..., 0].astype(np.int32) + (ids[..., 1].astype(np.int32) << 8) + (ids[..., 2].astype(np.int32) << 16)
        table = np.full(self.scene.ngeom + 1, -1, np.int16)  # segment id + 1 -> body id
        for i in range(self.scene.ngeom):
            g = self.scene.geoms[i]
            if g.objtype == int(mujoco.mjtObj.mjOBJ_GEOM) and g.segid >= 0:
                table[g.segid + 1] = self.model.geom_bodyid[g.objid]
        return table[np.clip(seg, 0, self.scene.ngeom)]

    def close(self) -> None:
        """Free the GL context."""
        if self.gl is not None:
            self.ctx.free()
            self.gl.free()
            self.gl = None

