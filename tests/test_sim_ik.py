"""Damped-least-squares IK reaches reachable targets within a millimetre and reports unreachable ones."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.geometry import matrix_to_rpy, rpy_to_matrix  # noqa: E402
from minimotovla.sim import build_world, ik  # noqa: E402
from minimotovla.sim.arm import ARM_JOINTS  # noqa: E402


def test_euler_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        np.testing.assert_allclose(matrix_to_rpy(rpy_to_matrix(rpy)), rpy, atol=1e-9)
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.array([0.3, -0.2, 0.5]), "XYZ")  # extrinsic x, then y, then z
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    np.testing.assert_allclose(rpy_to_matrix([0.3, -0.2, 0.5]), mat.reshape(3, 3), atol=1e-12)


def test_reaches_poses_the_arm_can_reach():
    """Targets made by forward kinematics of random joint angles are reached from the start pose."""
    world = build_world(0, image_size=(16, 16))
    m, scratch, rng = world.model, mujoco.MjData(world.model), np.random.default_rng(1)
    qadr = [m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS]
    for _ in range(10):
        scratch.qpos[:] = world.data.qpos
        scratch.qpos[qadr] = world.data.qpos[qadr] + rng.uniform(-0.4, 0.4, 6)
        mujoco.mj_kinematics(m, scratch)
        pos = scratch.site_xpos[m.site("pinch").id] - world.T_world_base[:3, 3]
        R = scratch.site_xmat[m.site("pinch").id].reshape(3, 3).copy()
        res = world.solve_ik(pos, R, strict=True)
        assert res.ok and res.pos_err < 1e-3 and res.rot_err < 1e-2


def test_unreachable_target_is_reported():
    world = build_world(0, image_size=(16, 16))
    res = world.solve_ik([1.5, 0.0, 0.2], np.eye(3))
    assert not res.ok and res.pos_err > 0.5
    with pytest.raises(ik.IKError, match="unreachable"):
        world.solve_ik([1.5, 0.0, 0.2], np.eye(3), strict=True)
    with pytest.raises(ValueError, match="finite"):
        world.solve_ik([np.nan, 0.0, 0.2], np.eye(3))


def test_actions_move_the_end_effector_by_their_delta():
    """Most of the motion happens within the 1/5 s step; holding, the servos settle on the target."""
    world = build_world(2, image_size=(16, 16))
    for delta in ([0.03, 0, 0], [0, -0.03, 0], [0, 0, -0.03]):
        q0 = world.ee_pose()
        world.step(np.array([*delta, 0, 0, 0.2, 0.0]))
        moved = world.ee_pose()[:3] - q0[:3]
        assert moved @ delta / (np.linalg.norm(delta) ** 2) > 0.7
        world.step()
        world.step()
        q2 = world.ee_pose()
        np.testing.assert_allclose(q2[:3] - q0[:3], delta, atol=1.5e-3)
        assert abs(ik.wrap_angle(q2[5] - q0[5] - 0.2)) < 0.01


def test_bad_actions_are_rejected():
    world = build_world(0, image_size=(16, 16))
    with pytest.raises(ValueError, match="shape"):
        world.step(np.zeros(6))
    with pytest.raises(ValueError, match="NaN"):
        world.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="human"):
        build_world(0, embodiment="human", image_size=(16, 16)).step(np.zeros(7))
