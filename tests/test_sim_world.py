"""The world compiles, simulates cleanly, renders consistent images and projects correctly."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.sim import (  # noqa: E402
    TASKS,
    arm,  # noqa: E402
    build_world,
)
from minimotovla.sim.scene import CUBE_HALF  # noqa: E402


def test_random_controls_for_a_second_without_warnings():
    world = build_world(0, "red_cube_on_plate", image_size=(32, 32))
    m, d = world.model, world.data
    rng = np.random.default_rng(0)
    lo, hi = m.actuator_ctrlrange.T
    for _ in range(int(1.0 / m.opt.timestep)):
        d.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(m, d)
    assert all(d.warning[i].number == 0 for i in range(len(d.warning))), "MuJoCo warnings during simulation"
    assert np.all(np.isfinite(d.qpos))


def test_arm_matches_the_spec():
    m = build_world(0, image_size=(32, 32)).model
    for joint in arm.ARM_JOINTS:
        row = next(r for r in arm.LINKS if r[3] == joint)
        np.testing.assert_allclose(m.jnt_range[m.joint(joint).id], row[5])
        np.testing.assert_allclose(m.body(row[0]).mass, row[6], rtol=1e-6)
    assert m.actuator(joint).gainprm[0] == pytest.approx(arm.KP_ARM)
    assert m.actuator("left_finger").gainprm[0] == pytest.approx(arm.KP_FINGER)
    assert all(m.body_gravcomp[m.body(b).id] == 1 for b in arm.ARM_BODIES)


def test_servos_hold_the_start_pose_within_a_millimetre():
    world = build_world(3, "red_cube_on_plate", image_size=(32, 32))
    q0 = world.ee_pose()
    for _ in range(5):
        world.step()
    assert np.linalg.norm(world.ee_pose()[:3] - q0[:3]) < 1e-3


def test_render_depth_segmentation_and_projection_agree():
    world = build_world(1, "red_cube_on_plate", image_size=(128, 128), p_optional=0.0)
    obs = world.render()
    assert obs["rgb"].shape == (128, 128, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].dtype == np.float32 and obs["seg_body"].dtype == np.int16
    top = world.body_pose("red_cube")[0] + [0, 0, CUBE_HALF]  # centre of the (visible) top face
    (u, v), z = world.project(top[None])[0][0], world.project(top[None])[1][0]
    u, v = int(round(u)), int(round(v))
    assert obs["seg_body"][v, u] == world.model.body("red_cube").id
    # the pixel's depth, lifted back to 3D, lies on the cube's top face
    p_cam = obs["depth"][v, u] * np.linalg.inv(world.K) @ [u, v, 1.0]
    p = world.T_world_cam[:3, :3] @ p_cam + world.T_world_cam[:3, 3]
    assert abs(p[2] - top[2]) < 1.5e-3 and np.all(np.abs(p[:2] - top[:2]) < CUBE_HALF)
    assert abs(obs["depth"][v, u] - z) < 0.01
    mask = world.embodiment_mask(obs["seg_body"])
    assert 0.002 < mask.mean() < 0.2, "the gripper should be visible"
    gripper = [world.model.body(b).id for b in arm.GRIPPER_BODIES]
    links = [world.model.body(b).id for b in arm.ARM_BODIES if b not in arm.GRIPPER_BODIES]
    np.testing.assert_array_equal(mask, np.isin(obs["seg_body"], gripper))   # the mask is the gripper ...
    assert np.isin(obs["seg_body"], links).any() and not (mask & np.isin(obs["seg_body"], links)).any()  # ... not the links
    R = world.T_world_cam[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_layouts_are_seeded_and_keep_the_task_objects():
    a, b = build_world(5, "stack_red_on_yellow"), build_world(5, "stack_red_on_yellow")
    c = build_world(6, "stack_red_on_yellow")
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    assert not np.allclose(a.data.qpos, c.data.qpos)
    for seed in range(10):
        for task in TASKS.values():
            assert set(task.objects) <= set(build_world(seed, task.name, image_size=(16, 16)).objects)


def test_bad_arguments_are_rejected_clearly():
    with pytest.raises(KeyError, match="unknown task"):
        build_world(0, "fly_to_the_moon")
    with pytest.raises(ValueError, match="embodiment"):
        build_world(0, embodiment="alien")
    with pytest.raises(ValueError, match="image_size"):
        build_world(0, image_size=(4, 4))
    with pytest.raises(ValueError, match="points_world"):
        build_world(0).project(np.zeros((3, 2)))
    with pytest.raises(KeyError, match="no body"):
        build_world(0).body_pose("unicorn")


def test_menagerie_loader_keeps_joint_names(tmp_path, monkeypatch):
    """A stand-in for Menagerie's trossen_wx250s/wx250s.xml (the primitive arm written as MJCF,
    without its pinch site) loads through MENAGERIE_ROOT and the expert still works."""
    from minimotovla.sim import get_task
    from minimotovla.sim.expert import RobotExpert
    from minimotovla.sim.record import rollout

    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    arm.add_arm(spec)
    spec.delete(spec.site("pinch"))
    for g in spec.geoms:
        g.material = ""
    for item in list(spec.materials) + list(spec.textures):
        spec.delete(item)
    folder = tmp_path / "trossen_wx250s"
    folder.mkdir()
    (folder / "wx250s.xml").write_text(spec.to_xml())
    monkeypatch.setenv(arm.MENAGERIE_ENV, str(tmp_path))
    world = build_world(0, "red_cube_on_plate", image_size=(32, 32))
    assert world.model.site("pinch") is not None and set(arm.ARM_BODIES) <= set(world.embodiment_bodies)
    assert rollout(world, RobotExpert(world, get_task("red_cube_on_plate"), np.random.default_rng(0)), 60)
    monkeypatch.setenv(arm.MENAGERIE_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="wx250s.xml"):
        build_world(0, image_size=(32, 32))
