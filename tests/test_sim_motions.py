"""The tasks about how something is done: the episode's history and the checks that read it.

References: a synthetic button travel whose presses are known by hand; constructed cube
states; and the demonstrators themselves (each passes its task, and a motion of the labeled
repertoire -- a single push, a grasp and lift, a place on the towel -- fails the new checks).
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.sim import TASKS, build_world, get_task, tasks_for  # noqa: E402
from minimotovla.sim.expert import RobotExpert  # noqa: E402
from minimotovla.sim.history import PRESS, RELEASE, History, touches  # noqa: E402
from minimotovla.sim.record import rollout  # noqa: E402
from minimotovla.sim.scene import BASE_POS, CUBE_HALF, OBJECTS  # noqa: E402
from minimotovla.sim.tasks import MAX_RISE, SLIDE_DIST, TURN_MIN, TURN_STAY, WIPE_DIST, quarter_turn  # noqa: E402

NEW = ["slide_red_cube_away", "press_button_twice", "turn_blue_cube", "wipe_towel"]


def _world(task, seed=0, p_optional=0.0):
    return build_world(seed, task, image_size=(16, 16), p_optional=p_optional)


def test_new_tasks_are_video_only():
    for name in NEW:
        assert name in TASKS and "labeled" not in TASKS[name].datasets
    assert {"slide_red_cube_away", "press_button_twice", "turn_blue_cube"} <= set(tasks_for("human"))
    assert "wipe_towel" in tasks_for("unlabeled") and "wipe_towel" not in tasks_for("human")
    assert list(TASKS)[:7] == ["red_cube_on_plate", "green_cube_in_basket", "blue_cube_on_towel",
                               "stack_red_on_yellow", "knock_over_can", "push_button", "red_cube_in_cup"]


def test_history_counts_presses_by_hand():
    h = History(_world("push_button"))
    down, half_up, up = 1.5 * PRESS, 0.5 * (PRESS + RELEASE), 0.5 * RELEASE
    for travel in [up] * 5 + [down] * 30 + [half_up] * 3 + [down] * 20 + [up] * 4 + [down] * 10 + [up]:
        h.physics(travel)
    # the dip to half way up does not end the press (hysteresis)
    assert h.presses == 2 and h.travel_max == pytest.approx(down)


def test_slide_check():
    task, world = TASKS["slide_red_cube_away"], _world("slide_red_cube_away")
    p0 = world.history.start["red_cube"]
    away = np.append((p0[:2] - BASE_POS[:2]) / np.linalg.norm(p0[:2] - BASE_POS[:2]), 0.0)
    assert not task.success(world)
    world.set_object_pose("red_cube", p0 + (SLIDE_DIST + 0.01) * away, [1, 0, 0, 0])
    world.step()
    assert task.success(world), "slid along the table, far enough"
    world.set_object_pose("red_cube", p0 + (SLIDE_DIST - 0.02) * away, [1, 0, 0, 0])
    world.step()
    assert not task.success(world), "not far enough"
    world.set_object_pose("red_cube", p0 - (SLIDE_DIST + 0.01) * away, [1, 0, 0, 0])
    world.step()
    assert not task.success(world), "towards the robot"
    lifted = _world("slide_red_cube_away")
    lifted.set_object_pose("red_cube", p0 + [0, 0, MAX_RISE + 0.03], [1, 0, 0, 0])
    lifted.history.control(lifted)  # the end of a control step with the cube held up (a grasp and lift)
    lifted.set_object_pose("red_cube", p0 + (SLIDE_DIST + 0.01) * away, [1, 0, 0, 0])
    lifted.step()
    assert lifted.history.rise["red_cube"] > MAX_RISE and not task.success(lifted), "lifted on the way"


def _yaw_quat(yaw):
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def test_quarter_turn_folds_a_cubes_symmetry():
    cases = [(0.1, 0.1), (np.pi / 2 + 0.1, 0.1), (-np.pi / 2 - 0.1, -0.1), (np.pi, 0.0),
             (np.pi / 4 + 0.01, -np.pi / 4 + 0.01)]
    for a, want in cases:
        assert quarter_turn(a) == pytest.approx(want, abs=1e-12)
    assert TURN_MIN < np.pi / 4, "the most a cube can show turned"



def test_turn_check():
    task, world = TASKS["turn_blue_cube"], _world("turn_blue_cube")
    p0, q0 = world.history.start["blue_cube"], world.history.start_quat["blue_cube"]
    yaw0 = 2 * np.arctan2(q0[3], q0[0])
    assert not task.success(world), "as it started"
    for turn, shift, ok, why in [(np.radians(40), 0.0, True, "turned in place"),
                                 (-np.radians(40), 0.01, True, "turned the other way, a little off"),
                                 (np.radians(15), 0.0, False, "turned too little"),
                                 (np.pi / 2, 0.0, False, "a quarter turn looks like none"),
                                 (np.radians(40), TURN_STAY + 0.02, False, "carried away")]:
        world.set_object_pose("blue_cube", p0 + [shift, 0, 0], _yaw_quat(yaw0 + turn))
        world.step()
        assert task.success(world) == ok, why
    tipped = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # on its side
    world.set_object_pose("blue_cube", p0 + [0, 0, 0.0], tipped)
    world.step()
    assert not task.success(world), "tipped over, not turned"


def test_the_slid_cubes_lane_is_clear_and_within_reach():
    from minimotovla.sim.scene import LANE_BACK, LANE_NEAR, LANE_REACH
    from minimotovla.sim.world import SLIDE_LANE

    for seed in range(40):
        world = build_world(seed, "slide_red_cube_away", image_size=(16, 16))
        p = world.layout["red_cube"][:2]
        away = (p - BASE_POS[:2]) / np.linalg.norm(p - BASE_POS[:2])
        assert LANE_NEAR <= np.linalg.norm(p - BASE_POS[:2]) <= LANE_REACH - SLIDE_LANE + 1e-9
        for o, q in world.layout.items():
            if o != "red_cube":  # nothing on the segment from LANE_BACK behind the cube to SLIDE_LANE in front
                s = np.clip((q[:2] - p) @ away, -LANE_BACK, SLIDE_LANE)
                assert np.linalg.norm(q[:2] - (p + s * away)) > OBJECTS[o].radius + OBJECTS["red_cube"].radius


def test_touches_the_towel_geometry():
    world = _world("wipe_towel")
    c, _ = world.body_pose("towel")
    top = c[2] + OBJECTS["towel"].height
    assert touches(world, "towel", top + 0.001, c[:2])
    assert not touches(world, "towel", top + 0.01, c[:2]), "hovering 1 cm above"
    assert not touches(world, "towel", top, c[:2] + [0.1, 0.1]), "beside the towel"


def _expert(task, seed, as_task=None):
    world = build_world(seed, task, image_size=(16, 16))
    ok = rollout(world, RobotExpert(world, get_task(as_task or task), np.random.default_rng(seed)), 60)
    return world, ok


@pytest.mark.parametrize("seed", [900_010, 900_011])
def test_the_labeled_repertoire_does_not_pass_the_new_checks(seed):
    world, _ = _expert("press_button_twice", seed, as_task="push_button")  # a single push of the button
    assert TASKS["push_button"].success(world) and world.history.presses == 1
    assert not TASKS["press_button_twice"].success(world)
    world, placed = _expert("blue_cube_on_towel", seed)  # a place on the towel is no wipe, and no turn
    assert placed and world.history.wiped < WIPE_DIST and not TASKS["wipe_towel"].success(world)
    assert not TASKS["turn_blue_cube"].success(world)
    world, ok = _expert("turn_blue_cube", seed)
    assert ok
    world, ok = _expert("wipe_towel", seed)
    assert ok and world.history.wiped >= WIPE_DIST


def test_a_pick_and_place_of_the_cube_is_no_slide():
    """The expert picks the red cube and puts it on a plate set 14 cm beyond it: far enough, but lifted."""
    world = _world("slide_red_cube_away", seed=900_012)
    p0 = world.history.start["red_cube"]
    away = np.append((p0[:2] - BASE_POS[:2]) / np.linalg.norm(p0[:2] - BASE_POS[:2]), 0.0)
    world.set_object_pose("plate", np.append((p0 + 0.14 * away)[:2], 0.0), [1, 0, 0, 0])
    world.layout["plate"] = np.append((p0 + 0.14 * away)[:2], 0.0)
    mujoco.mj_forward(world.model, world.data)
    rollout(world, RobotExpert(world, get_task("red_cube_on_plate"), np.random.default_rng(0)), 60)
    assert TASKS["red_cube_on_plate"].success(world), "the expert's pick and place worked"
    moved = (world.body_pose("red_cube")[0] - p0) @ away
    assert moved > SLIDE_DIST and world.history.rise["red_cube"] > MAX_RISE + CUBE_HALF
    assert not TASKS["slide_red_cube_away"].success(world)
