"""End-effector control: Euler angles, damped-least-squares IK, action execution.

Pose convention (proprioception ``q`` and actions): the pinch site's position
in the robot base frame and its orientation as extrinsic roll-pitch-yaw,
``R = Rz(yaw) Ry(pitch) Rx(roll)``; the identity is "fingers straight down"
(see ``arm.py``).

Damped least squares (Wampler 1986; Buss 2004): with the 6 x n site Jacobian
``J`` and the 6-vector pose error ``e`` (position error; rotation vector of
``R_target R^T``), each iteration takes

    dq = J^T (J J^T + lambda^2 I)^-1 e

which is the least-squares step near singularities too, clipped to the joint
ranges. A target is *reached* when the position error is below ``tol_pos``
(1 mm) and the rotation error below ``tol_rot``; otherwise the result says
``ok = False`` (unreachable) and holds the closest configuration found.

An action ``a = (dx, dy, dz, droll, dpitch, dyaw, g)`` (5 Hz, as in Bridge /
SIMPLER) is executed as: target pose = current pinch pose + delta (position
added, Euler angles added), IK to joint targets, the position servos track
them (targets ramped over the first half of the control period), and the
gripper servo moves to closedness ``g``.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import rpy_to_matrix

MAX_DELTA_POS = 0.05  # largest |dx|, |dy|, |dz| per action (m); larger ones are clipped
MAX_DELTA_ROT = 0.4  # largest |droll|, |dpitch|, |dyaw| per action (rad)


class IKError(RuntimeError):
    """An end-effector target the arm cannot reach."""


def wrap_angle(a):
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rotation_error(R_target, R) -> np.ndarray:
    """World-frame rotation vector taking R to R_target (angle x axis, (3,))."""
    quat, err = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (np.asarray(R_target) @ np.asarray(R).T).flatten())
    mujoco.mju_quat2Vel(err, quat, 1.0)
    return err


@dataclass
class IKResult:
    """Joint solution of one IK call."""

    qpos: np.ndarray  # (n,) arm joint angles, best found
    pos_err: float  # remaining position error (m)
    rot_err: float  # remaining rotation error (rad)
    ok: bool  # True if within tolerance (the target is reachable)
    iterations: int  # iterations used


def solve_ik(model, data, site: str, joints: list[str], pos, R, q0=None, iters: int = 100,
             damping: float = 0.02, max_step: float = 0.3, tol_pos: float = 1e-3, tol_rot: float = 1e-2) -> IKResult:
    """Damped-least-squares IK for site ``site`` to world pose (pos, R).

    ``data`` is a scratch MjData (its qpos is overwritten). Only ``joints``
    move; they start from ``q0`` (default: their values in ``data``).
    """
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(R))):
        raise ValueError(f"IK target must be finite, got pos={pos}, R={R}")
    sid = model.site(site).id
    qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in joints])
    dadr = np.array([model.jnt_dofadr[model.joint(j).id] for j in joints])
    lo, hi = model.jnt_range[[model.joint(j).id for j in joints]].T
    if q0 is not None:
        data.qpos[qadr] = q0
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for it in range(iters):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        e = np.concatenate([pos - data.site_xpos[sid], rotation_error(R, data.site_xmat[sid].reshape(3, 3))])
        if np.linalg.norm(e[:3]) < 0.05 * tol_pos and np.linalg.norm(e[3:]) < 0.05 * tol_rot:
            break  # converged well inside the tolerance
        mujoco.mj_jacSite(model, data, jacp, jacr, sid)
        J = np.vstack([jacp, jacr])[:, dadr]  # (6, n)
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        dq *= min(1.0, max_step / (np.abs(dq).max() + 1e-12))  # small steps stay in the linear regime
        data.qpos[qadr] = np.clip(data.qpos[qadr] + dq, lo, hi)
    mujoco.mj_kinematics(model, data)
    pos_err = float(np.linalg.norm(pos - data.site_xpos[sid]))
    rot_err = float(np.linalg.norm(rotation_error(R, data.site_xmat[sid].reshape(3, 3))))
    return IKResult(data.qpos[qadr].copy(), pos_err, rot_err, pos_err < tol_pos and rot_err < tol_rot, it + 1)


def clip_action(action) -> np.ndarray:
    """Validate a 7-vector action and clip it to the per-step limits."""
    a = np.asarray(action, dtype=float)
    if a.shape != (7,):
        raise ValueError(f"action must have shape (7,) = (dx, dy, dz, droll, dpitch, dyaw, gripper), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a}")
    out = a.copy()
    out[:3] = np.clip(a[:3], -MAX_DELTA_POS, MAX_DELTA_POS)
    out[3:6] = np.clip(a[3:6], -MAX_DELTA_ROT, MAX_DELTA_ROT)
    out[6] = np.clip(a[6], 0.0, 1.0)
    return out


def action_target(q, action):
    """Target pinch pose (position (3,), rotation (3, 3)) in the base frame for
    proprioception ``q`` (7,) and an action (7,)."""
    a = clip_action(action)
    return np.asarray(q[:3]) + a[:3], rpy_to_matrix(np.asarray(q[3:6]) + a[3:6])
