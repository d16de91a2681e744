"""Meshes of MuJoCo's primitive geoms for the viewer (rotations live in ``geometry.py``).

MuJoCo draws box, sphere, capsule, cylinder, ellipsoid and plane geoms from
their sizes (half-lengths and radii). A browser needs triangles: each function
here returns vertex ``(V, 3)`` and face ``(F, 3)`` arrays in numpy, built once
per geom and posed per frame by moving its body's node (see viewer_scene).

Quaternions are MuJoCo's and viser's ``(w, x, y, z)``.
"""
from __future__ import annotations

import numpy as np

from ..geometry import make_transform, quat_to_matrix, rpy_to_matrix


class ViewerError(ValueError):
    """A path, layer or option the viewer cannot show (reason in the message)."""


def pose_from_q(q: np.ndarray, T_world_base: np.ndarray) -> np.ndarray:
    """(..., 7) proprio (x, y, z, roll, pitch, yaw, gripper) in the base frame -> (..., 4, 4) world poses."""
    q = np.asarray(q, dtype=np.float64)
    return np.asarray(T_world_base, dtype=np.float64) @ make_transform(rpy_to_matrix(q[..., 3:6]), q[..., :3])


# ------------------------------------------------------ primitive meshes
def lathe(profile: np.ndarray, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Revolve a profile ``(m, 2)`` of (radius, z), bottom to top, about the z axis.

    Returns vertices ``(m * segments, 3)`` and outward-facing triangles ``(F, 3)``."""
    r, z = profile[:, 0], profile[:, 1]
    a = np.arange(segments) * 2 * np.pi / segments
    V = np.stack([r[:, None] * np.cos(a), r[:, None] * np.sin(a), np.repeat(z[:, None], segments, 1)], -1)
    i, j = np.meshgrid(np.arange(len(profile) - 1), np.arange(segments), indexing="ij")
    a0, a1 = i * segments + j, i * segments + (j + 1) % segments  # ring i, angle j and j+1
    b0, b1 = a0 + segments, a1 + segments                         # ring i+1
    F = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    return V.reshape(-1, 3), F


def _hemisphere(R: float, z0: float, top: bool, rings: int = 4) -> np.ndarray:
    phi = np.linspace(0, np.pi / 2, rings + 1)  # 0 at the equator, pi/2 at the pole
    prof = np.stack([R * np.cos(phi), z0 + R * np.sin(phi)], -1)
    return prof if top else prof[::-1] * [1, -1] + [0, 2 * z0]


def geom_mesh(kind: str, size) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` and faces ``(F, 3)`` of a MuJoCo primitive geom in its own
    frame (MuJoCo's sizes: half-lengths and radii)."""
    s = np.asarray(size, dtype=np.float64)
    if kind == "box":
        V = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
        F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
        return V, F
    if kind in ("sphere", "ellipsoid"):
        phi = np.linspace(-np.pi / 2, np.pi / 2, 9)
        V, F = lathe(np.stack([np.cos(phi), np.sin(phi)], -1))
        return V * (s if kind == "ellipsoid" else s[0]), F
    if kind == "capsule":  # radius s[0], cylinder half-length s[1]
        return lathe(np.concatenate([_hemisphere(s[0], -s[1], top=False), _hemisphere(s[0], s[1], top=True)]))
    if kind == "cylinder":  # radius s[0], half-height s[1]; rings doubled at the rims for sharp edges
        R, h = s[0], s[1]
        return lathe(np.array([[0, -h], [R, -h], [R, -h], [R, h], [R, h], [0, h]], float))
    if kind == "plane":  # half-sizes s[0], s[1]; 0 means infinite in MuJoCo: drawn 1 m wide
        hx, hy = (s[0] or 1.0), (s[1] or 1.0)
        return np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]], float), np.array([[0, 1, 2], [0, 2, 3]])
    raise ViewerError(f"geom type {kind!r} cannot be drawn; expected box, sphere, capsule, cylinder, ellipsoid or plane")


def posed_geom_mesh(kind: str, size, pos, quat) -> tuple[np.ndarray, np.ndarray]:
    """The geom's mesh in its body's frame (the geom's local pose baked into the vertices)."""
    V, F = geom_mesh(kind, size)
    return V @ quat_to_matrix(quat).T + np.asarray(pos, float), F


