"""The scripted expert succeeds, and the same seed gives the same episode."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.sim import TASKS, build_world, get_task  # noqa: E402
from minimotovla.sim.expert import RobotExpert, success_rates  # noqa: E402
from minimotovla.sim.record import record_episode  # noqa: E402

SEEDS = range(900_000, 900_003)  # a handful, outside every dataset and evaluation range


def test_expert_succeeds_on_every_task():
    rates = success_rates(list(TASKS), SEEDS)
    total = sum(ok for ok, _, _ in rates.values()) / sum(n for _, n, _ in rates.values())
    assert total >= 0.9, rates
    for name, (ok, n, fails) in rates.items():
        assert ok >= n - 1, f"{name}: expert failed seeds {fails}"


def _record(seed, task="red_cube_on_plate"):
    world = build_world(seed, task, image_size=(32, 32))
    return record_episode(world, RobotExpert(world, get_task(task), np.random.default_rng(seed)), 60)


def test_same_seed_same_episode():
    a, b, c = _record(4), _record(4), _record(5)
    for name in ("rgb", "depth", "seg_body", "q", "actions", "body_pos"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.T != c.T or not np.array_equal(a.rgb, c.rgb)
    assert a.success and a.actions.shape == (a.T - 1, 7) and 20 <= a.T <= 60
    assert a.mask.any(axis=(1, 2)).all(), "the arm is visible in every frame"


def test_expert_refuses_a_human_world():
    world = build_world(0, "red_cube_on_plate", embodiment="human", image_size=(16, 16))
    with pytest.raises(ValueError, match="robot"):
        RobotExpert(world, get_task("red_cube_on_plate"), np.random.default_rng(0))
