"""Every success check says yes on a constructed success state and no on near misses."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.sim import TASKS, build_world, get_task, tasks_for  # noqa: E402
from minimotovla.sim.scene import CUBE_HALF, OBJECTS  # noqa: E402
from minimotovla.sim.tasks import DATASETS, KINDS, can_tilt, released  # noqa: E402

PICK_PLACE = [n for n, t in TASKS.items() if t.kind == "pick_place"]


def _world(task, seed=0):
    return build_world(seed, task, image_size=(16, 16), p_optional=0.0)


def _put(world, name, pos, yaw=0.0, settle=True):
    world.set_object_pose(name, np.asarray(pos, float), [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    mujoco.mj_forward(world.model, world.data)
    if settle:
        world.settle(0.3)


def test_table_is_consistent():
    for name, task in TASKS.items():
        assert task.kind in KINDS and task.obj in OBJECTS
        assert task.target is None or task.target in OBJECTS
        assert set(task.datasets) <= set(DATASETS) and task.instruction
    assert set(tasks_for("labeled")) == {"red_cube_on_plate", "green_cube_in_basket", "blue_cube_on_towel",
                                          "stack_red_on_yellow"}
    assert "knock_over_can" in tasks_for("unlabeled") and "knock_over_can" not in tasks_for("labeled")
    assert "push_button" in tasks_for("human") and "push_button" not in tasks_for("unlabeled")
    assert not TASKS["red_cube_in_cup"].datasets
    with pytest.raises(KeyError, match="unknown task"):
        get_task("juggle")
    with pytest.raises(ValueError, match="dataset"):
        tasks_for("youtube")


@pytest.mark.parametrize("name", PICK_PLACE)
def test_pick_place_checks(name):
    task = TASKS[name]
    world = _world(name)
    c = world.body_pose(task.target)[0]
    support = c[2] + OBJECTS[task.target].height + CUBE_HALF
    _put(world, task.obj, [c[0], c[1], support + 0.002], yaw=0.3)
    assert task.success(world), "cube resting at the target's centre"
    _put(world, task.obj, [c[0] + 0.5 * OBJECTS[task.target].inner, c[1], support + 0.002])
    assert task.success(world), "cube resting inside the footprint, off centre"
    _put(world, task.obj, [c[0] + OBJECTS[task.target].inner + 0.06, c[1], CUBE_HALF])
    assert not task.success(world), "cube beside the target"
    _put(world, task.obj, [c[0], c[1], support + 0.05], settle=False)
    assert not task.success(world), "cube hovering above the target (held)"


def test_stack_check():
    task, world = TASKS["stack_red_on_yellow"], _world("stack_red_on_yellow")
    y = world.body_pose("yellow_cube")[0]
    _put(world, "red_cube", y + [0.004, -0.003, 2 * CUBE_HALF + 0.001], yaw=0.2)
    assert task.success(world)
    _put(world, "red_cube", y + [0.05, 0.0, 0.0])
    assert not task.success(world), "side by side is not stacked"
    _put(world, "red_cube", y + [0.0, 0.0, 0.12], settle=False)
    assert not task.success(world), "hovering high above is not stacked"


def test_released_sees_the_gripper():
    world = _world("red_cube_on_plate")
    pad = world.data.geom_xpos[world.model.body("left_finger_link").geomadr[0]]
    _put(world, "red_cube", pad + [0.0, 0.0, 0.0], settle=False)
    assert not released(world, "red_cube")
    assert not TASKS["red_cube_on_plate"].success(world)


def test_button_check_follows_the_spring_joint():
    task, world = TASKS["push_button"], _world("push_button")
    world.step()
    assert world.button_travel < 1e-3 and not task.success(world)
    jnt = world.model.joint("button_travel")
    world.data.qpos[world.model.jnt_qposadr[jnt.id]] = -0.011  # pressed in by 11 mm
    world.step()
    assert task.success(world), "pressing past half the travel counts"
    for _ in range(3):
        world.step()
    assert world.button_travel < 1e-3, "the spring pushes the cap back up"
    assert task.success(world), "a press during the episode still counts at the end"


def test_can_check():
    task, world = TASKS["knock_over_can"], _world("knock_over_can")
    assert not task.success(world) and can_tilt(world) < 0.05
    p = world.body_pose("can")[0]
    for angle, expected in ((np.radians(30), False), (np.radians(90), True)):
        world.set_object_pose("can", p, [np.cos(angle / 2), np.sin(angle / 2), 0, 0])
        mujoco.mj_forward(world.model, world.data)
        assert can_tilt(world) == pytest.approx(angle, abs=1e-6)
        assert task.success(world) == expected
