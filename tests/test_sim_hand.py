"""The human hand (hand.py) and the human demonstrator (human.py)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.sim import hand as hand_lib  # noqa: E402
from minimotovla.sim.human import HumanDemonstrator, supported_tasks  # noqa: E402
from minimotovla.sim.human_path import min_jerk, quat_ypr, slerp  # noqa: E402


# ------------------------------------------------------------------ min-jerk
def _derivatives(s, h=1e-4):
    """Finite-difference (velocity, acceleration) of min_jerk(0, 1, .) at s."""
    f = lambda x: float(min_jerk(0.0, 1.0, np.clip(x, 0, 1)))  # noqa: E731
    return (f(s + h) - f(s - h)) / (2 * h), (f(s + h) - 2 * f(s) + f(s - h)) / h**2


def test_min_jerk_endpoints_midpoint_and_symmetry():
    p0, p1 = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.4, -0.1])
    np.testing.assert_allclose(min_jerk(p0, p1, 0.0), p0)
    np.testing.assert_allclose(min_jerk(p0, p1, 1.0), p1)
    np.testing.assert_allclose(min_jerk(p0, p1, 0.5), (p0 + p1) / 2, atol=1e-15)
    for s in np.linspace(0, 1, 11):  # point symmetry about the midpoint: x(s) + x(1 - s) = p0 + p1
        np.testing.assert_allclose(min_jerk(p0, p1, s) + min_jerk(p0, p1, 1 - s), p0 + p1, atol=1e-12)


def test_min_jerk_zero_velocity_and_acceleration_at_both_ends():
    for s in (1e-3, 1 - 1e-3):  # just inside the ends
        v, a = _derivatives(s)
        assert abs(v) < 1e-4 and abs(a) < 0.07  # analytic: v = 30 s^2 (1-s)^2, a = 60 s (1-s)(1-2s)
    v_mid, a_mid = _derivatives(0.5)
    assert v_mid == pytest.approx(1.875, rel=1e-6)  # peak speed = 1.875 x the mean
    assert abs(a_mid) < 1e-3
    s = np.linspace(0.01, 0.99, 50)  # monotone: no overshoot
    x = [float(min_jerk(0, 1, si)) for si in s]
    assert np.all(np.diff(x) > 0)


def test_min_jerk_rejects_bad_input():
    with pytest.raises(ValueError, match="s must be"):
        min_jerk(0.0, 1.0, 1.5)
    with pytest.raises(ValueError, match="s must be"):
        min_jerk(0.0, 1.0, float("nan"))
    with pytest.raises(ValueError, match="one shape"):
        min_jerk(np.zeros(3), np.zeros(2), 0.5)


def test_quat_ypr_and_slerp():
    q = quat_ypr(0.3, 0.5, -0.2)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    c, s = np.cos, np.sin
    Rz = np.array([[c(0.3), -s(0.3), 0], [s(0.3), c(0.3), 0], [0, 0, 1]])
    Ry = np.array([[c(0.5), 0, s(0.5)], [0, 1, 0], [-s(0.5), 0, c(0.5)]])
    Rx = np.array([[1, 0, 0], [0, c(-0.2), -s(-0.2)], [0, s(-0.2), c(-0.2)]])
    np.testing.assert_allclose(R.reshape(3, 3), Rz @ Ry @ Rx, atol=1e-12)
    mid = slerp(quat_ypr(0.0, 0, 0), quat_ypr(1.0, 0, 0), 0.5)
    np.testing.assert_allclose(mid, quat_ypr(0.5, 0, 0), atol=1e-12)


# ------------------------------------------------------------------ the hand
def _small_scene():
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    cube = spec.worldbody.add_body(name="cube", pos=[0, 0, 0.02])
    cube.add_freejoint()
    cube.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02] * 3)
    return spec


def test_hand_compiles_with_textured_visual_bodies():
    spec = _small_scene()
    bodies = hand_lib.add_hand(spec, "hand")
    model = spec.compile()
    expected = ["hand", "hand_wrist_link", "hand_forearm"] + [f"hand_{f}_{k}" for f in hand_lib.FINGERS for k in (1, 2)]
    assert hand_lib.mask_bodies(bodies) == ["hand"] + expected[3:]  # palm and fingers: what a "hand" detector sees
    assert bodies == expected
    assert all(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) >= 0 for b in bodies)
    assert model.body_mocapid[model.body("hand").id] >= 0
    hand_geoms = [g for g in range(model.ngeom) if model.body(model.geom_bodyid[g]).name in bodies]
    assert len(hand_geoms) >= 13  # palm, wrist, forearm, 10 phalanges (+ the press pad)
    assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in hand_geoms)
    images = []
    for g in hand_geoms:
        tex = model.tex(model.mat_texid[model.geom_matid[g], mujoco.mjtTextureRole.mjTEXROLE_RGB])
        images.append(model.tex_data[tex.adr[0]: tex.adr[0] + tex.height[0] * tex.width[0] * 3].reshape(-1, 3))
        assert images[-1].std(0).min() > 8, "textured, not flat"
        red, green, blue = images[-1].mean(0)
        assert red > green > blue, "skin-coloured"
    patterns = {img.tobytes() for img in images}
    assert len(patterns) >= len(hand_geoms) - 1  # every part its own pattern (the press pad shares one)
    with pytest.raises(TypeError, match="MjSpec"):
        hand_lib.add_hand("not a spec")


def test_fingers_curl_and_press_pad_switch():
    spec = _small_scene()
    hand_lib.add_hand(spec, "hand")
    model = spec.compile()
    data = mujoco.MjData(model)
    tip = model.site("hand_middle_tip").id
    heights = []
    for curl in (0.0, 0.5, 1.0):
        hand_lib.set_fingers(model, data, "hand", curl)
        mujoco.mj_kinematics(model, data)
        heights.append(data.site_xpos[tip][2] - data.xpos[model.body("hand").id][2])
    assert heights[0] > heights[1] > heights[2] - 0.02 and heights[1] < -0.03  # fingertips go down, under the palm
    angles = hand_lib.finger_angles([0, 1, 1, 1, 0.5])
    assert angles["index_1"] == 0 and angles["middle_2"] > 1.0
    with pytest.raises(ValueError, match="curl"):
        hand_lib.finger_angles(1.5)
    pad = model.geom("hand_press_pad").id
    hand_lib.set_press_contact(model, "hand", True)
    assert model.geom_contype[pad] == 1 and model.geom_conaffinity[pad] == 1
    hand_lib.set_press_contact(model, "hand", False)
    assert model.geom_contype[pad] == 0
    with pytest.raises(KeyError, match="no hand"):
        hand_lib.set_fingers(model, data, "left_hand", 0.5)


# ------------------------------------------------------------------ the demonstrator in the world
HUMAN_TASKS = ["red_cube_on_plate", "green_cube_in_basket", "blue_cube_on_towel", "stack_red_on_yellow",
               "push_button", "slide_red_cube_away", "press_button_twice", "turn_blue_cube"]


def _run(task, seed, image_size=(64, 64)):
    from minimotovla.sim import build_world

    world = build_world(seed, task, embodiment="human", image_size=image_size)
    demo = HumanDemonstrator(world, task, np.random.default_rng(seed))
    poses = []
    while not demo.done(world, world.t):
        demo.act(world, world.t)
        world.step()
        poses.append(world.data.mocap_pos[hand_lib.mocap_index(world.model, "hand")].copy())
    return world, demo, np.array(poses)


def test_supported_tasks_are_the_human_dataset_tasks():
    from minimotovla.sim import tasks_for

    assert set(tasks_for("human")) <= set(supported_tasks())
    assert set(HUMAN_TASKS) == set(tasks_for("human"))


@pytest.mark.parametrize("task", HUMAN_TASKS)
def test_human_episode_succeeds(task):
    """Two seeds per task here; the rate over more seeds is in the module report."""
    from minimotovla.sim import get_task

    for seed in (0, 1):
        world, demo, poses = _run(task, seed)
        assert get_task(task).success(world), f"{task} seed {seed} failed"
        speed = np.linalg.norm(np.diff(poses, axis=0), axis=1) * 5.0  # (T-2,) m/s
        assert 0.03 < speed.max() < 1.2  # moves, at human speeds
        world.close()


def test_same_seed_same_path_and_hand_in_segmentation():
    world_a, _, poses_a = _run("red_cube_on_plate", 3)
    world_b, _, poses_b = _run("red_cube_on_plate", 3)
    np.testing.assert_array_equal(poses_a, poses_b)
    _, _, poses_c = _run("red_cube_on_plate", 4)
    assert poses_c.shape != poses_a.shape or not np.allclose(poses_c, poses_a)
    obs = world_a.render()
    assert world_a.embodiment_mask(obs["seg_body"]).sum() > 0  # the hand is the embodiment in the mask
    hand_ids = {world_a.model.body(b).id for b in world_a.embodiment_bodies}
    assert set(np.unique(obs["seg_body"])) & hand_ids


def test_approach_differs_from_robot():
    """The arm comes from the side (about 90 degrees from the robot's reach), not from the base."""
    from minimotovla.sim import build_world, get_task
    from minimotovla.sim.human import plan_path

    world = build_world(0, "red_cube_on_plate", embodiment="human", image_size=(32, 32))
    start = plan_path(world, get_task("red_cube_on_plate"), np.random.default_rng(0)).waypoints[0].pos
    cube = world.body_pose("red_cube")[0]
    to_start, to_base = start[:2] - cube[:2], world.T_world_base[:2, 3] - cube[:2]
    angle = np.degrees(np.arccos(to_start @ to_base / np.linalg.norm(to_start) / np.linalg.norm(to_base)))
    assert 45 < angle < 135


def test_unknown_or_unsupported_task_names_supported_ones():
    from minimotovla.sim import build_world

    world = build_world(0, "red_cube_on_plate", embodiment="human", image_size=(32, 32))
    for bad in ("fly_to_the_moon", "knock_over_can"):
        with pytest.raises(ValueError, match="supported tasks: .*push_button"):
            HumanDemonstrator(world, bad, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        HumanDemonstrator(world, "red_cube_on_plate", 0)
    robot_world = build_world(0, "red_cube_on_plate", embodiment="robot", image_size=(32, 32))
    with pytest.raises(ValueError, match="embodiment='human'"):
        HumanDemonstrator(robot_world, "red_cube_on_plate", np.random.default_rng(0))


def test_record_save_load_human_episode(tmp_path):
    """End to end through the world's recorder and the episode file contract."""
    from minimotovla.datasets.episode import load_episode, save_episode
    from minimotovla.sim import build_world
    from minimotovla.sim.record import record_episode

    world = build_world(2, "push_button", embodiment="human", image_size=(48, 48))
    demo = HumanDemonstrator(world, "push_button", np.random.default_rng(2))
    ep = record_episode(world, demo, max_steps=demo.n_steps)
    assert ep.T == demo.n_steps + 1  # frame 0 plus one per control step; done() exactly at n_steps
    ep = load_episode(save_episode(ep, tmp_path / "ep.npz"))
    assert ep.success and ep.embodiment == "human" and ep.q is None and ep.actions is None
    assert "hand" in ep.embodiment_bodies and "hand_index_2" in ep.embodiment_bodies
    assert ep.mask.any(axis=(1, 2)).mean() > 0.9  # the hand is in view in (almost) every frame
    hand = ep.body_names.index("hand")
    np.testing.assert_allclose(ep.body_pos[1:, hand], _run("push_button", 2)[2], atol=1e-12)  # same path


def test_success_rates_report():
    from minimotovla.sim.human import success_rates

    ok, n, fails, (lo, mid, hi) = success_rates(["push_button"], [500_000])["push_button"]
    assert (ok, n, fails) == (1, 1, []) and 5 < lo == mid == hi <= 60
