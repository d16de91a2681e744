"""Rotations, rigid transforms and the pinhole camera: the project's only copy.

Conventions used everywhere in minimotovla:

- Quaternions are MuJoCo's and viser's ``(w, x, y, z)``.
- Roll-pitch-yaw is extrinsic x-y-z: ``R = Rz(yaw) Ry(pitch) Rx(roll)``.
- A transform ``T_a_b`` (4, 4) maps points of frame b into frame a:
  ``p_a = R p_b + t``. ``T_world_cam`` is camera-to-world.
- Cameras use OpenCV axes (x right, y down, z forward); pixel centres sit at
  integer coordinates. With intrinsics K::

      project:    [u, v, 1]^T z = K X        (X in the camera frame, z its depth)
      unproject:  X = z K^-1 [u, v, 1]^T

Everything works on numpy arrays with any leading batch shape ``(...)``.
"""
from __future__ import annotations

import numpy as np


# ------------------------------------------------------------- rotations
def quat_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3) rotation matrices."""
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return R.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    q = np.empty((len(m), 4))
    for i, r in enumerate(m):  # Shepperd's method: divide by the largest of 4 candidates
        d = [r.trace(), r[0, 0], r[1, 1], r[2, 2]]
        k = int(np.argmax(d))
        if k == 0:
            s = 2 * np.sqrt(1 + d[0])
            q[i] = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        else:
            j, l = (k % 3) + 1, ((k + 1) % 3) + 1  # the two other axes (1-based)  # noqa: E741
            s = 2 * np.sqrt(1 + 2 * r[k - 1, k - 1] - d[0])
            q[i, k] = s / 4
            q[i, 0] = (r[l - 1, j - 1] - r[j - 1, l - 1]) / s
            q[i, j] = (r[j - 1, k - 1] + r[k - 1, j - 1]) / s
            q[i, l] = (r[l - 1, k - 1] + r[k - 1, l - 1]) / s
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw -> (..., 3, 3), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = np.moveaxis(np.asarray(rpy, dtype=np.float64), -1, 0)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
                  sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
                  -sp, cp * sr, cp * cr], -1)
    return R.reshape(np.shape(r) + (3, 3))


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation -> (..., 3) roll, pitch, yaw (inverse of :func:`rpy_to_matrix`,
    pitch in [-pi/2, pi/2])."""
    R = np.asarray(R, dtype=np.float64)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    return np.stack([np.arctan2(R[..., 2, 1], R[..., 2, 2]), pitch, np.arctan2(R[..., 1, 0], R[..., 0, 0])], -1)


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# ------------------------------------------------------------- rigid transforms
def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations and (..., 3) translations -> (..., 4, 4) transforms."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (4, 4): [[R^T, -R^T t], [0, 1]]."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points (..., 3): R p + t."""
    T = np.asarray(T)
    return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


# ------------------------------------------------------------- pinhole camera
def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """K as a float (3, 3) array of a pinhole camera, or a ValueError saying what is wrong."""
    if K is None:
        raise ValueError("intrinsics K are missing (expected a (3, 3) matrix)")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"intrinsics K must be a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"intrinsics K must have fx, fy > 0 and last row [0, 0, 1], got {K.tolist()}")
    return K


def unproject(uv: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels uv (..., 2) with z-depth z (...) -> camera-frame points (..., 3):  X = z K^-1 [u, v, 1]."""
    K = check_intrinsics(K)
    uv1 = np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1)  # (..., 3) homogeneous pixels
    rays = uv1 @ np.linalg.inv(K).T                                   # (..., 3) with ray z = 1
    return rays * np.asarray(z)[..., None]


def project(X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points X (..., 3) -> pixels (..., 2) and depth z (...):  [u, v, 1] z = K X."""
    K = check_intrinsics(K)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X @ K.T)[..., :2] / z[..., None]
    return uv, z


def project_world(points_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) -> pixels (..., 2) and camera depth (...) of the camera T_world_cam."""
    return project(transform_points(invert_transform(T_world_cam), points_world), K)
