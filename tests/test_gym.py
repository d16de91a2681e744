"""The Gymnasium environment (sim/gym.py) against Gymnasium's checker and against the project's evaluator."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from minimotovla.evaluate import PolicySpec, rollout_episode
from minimotovla.evaluate.metrics import FLAGS
from minimotovla.evaluate.rollout import MAX_STEPS
from minimotovla.sim import EVAL_SEED_START, TASKS
from minimotovla.sim import gym as mgym

SMALL = (64, 64)


def test_every_task_has_an_id_and_the_checker_passes():
    assert mgym.IDS == [mgym.task_id(t) for t in TASKS] + [mgym.MULTI_TASK_ID]
    assert mgym.task_id("knock_over_can") == "minimotovla/WidowX-KnockOverCan-v0"
    assert all(i in gymnasium.registry for i in mgym.IDS)
    env = gymnasium.make("minimotovla/WidowX-PushButton-v0", render_mode="rgb_array", image_size=SMALL)
    check_env(env.unwrapped)                          # spaces, seeding, determinism, render: Gymnasium's own checks
    obs, info = env.reset(seed=EVAL_SEED_START)
    assert obs["image"].shape == SMALL + (3,) and obs["image"].dtype == np.uint8
    assert obs["instruction"] == TASKS["push_button"].instruction and info["scene_seed"] == EVAL_SEED_START
    assert np.array_equal(env.render(), obs["image"])
    env.close()


def _drive_expert(env, task: str, seed: int):
    """The scripted expert's chunks executed one action per ``env.step``: (success, steps, info)."""
    obs, info = env.reset(seed=seed, options={"task": task})
    policy = PolicySpec("expert").build()
    policy.reset(env.unwrapped.world, seed)
    reward = 0.0
    while True:
        chunk = policy.act({"image": obs["image"], "q": obs["q"], "instruction": obs["instruction"],
                            "t": info["step"], "world": env.unwrapped.world})
        for a in chunk:
            obs, r, terminated, truncated, info = env.step(a)
            assert env.observation_space.contains(obs)
            reward += r
            if terminated or truncated:
                assert reward == float(terminated)    # one reward of 1, at the success
                return terminated, info["step"], info


@pytest.mark.parametrize("task", ["red_cube_on_plate", "slide_red_cube_away"])
def test_the_expert_gives_the_evaluators_outcome(task):
    """Same policy, same scene seed: the environment and ``rollout_episode`` agree on success, steps and flags."""
    env = gymnasium.make(mgym.MULTI_TASK_ID)
    seed = EVAL_SEED_START + 3
    success, steps, info = _drive_expert(env, task, seed)
    ref = rollout_episode(PolicySpec("expert"), task, seed)
    env.close()
    assert (success, steps) == (ref.success, ref.steps) and ref.success
    assert {k: info[k] for k in FLAGS} == {k: getattr(ref, k) for k in FLAGS}
    assert info["reason"] == ref.reason == "success"


def test_truncated_at_the_step_limit_and_bad_input_refused():
    env = gymnasium.make("minimotovla/WidowX-KnockOverCan-v0", image_size=SMALL)
    env.reset(seed=EVAL_SEED_START)
    still = np.zeros(7, np.float32)
    for k in range(MAX_STEPS["knock_over_can"]):
        _, reward, terminated, truncated, info = env.step(still)
        assert reward == 0 and not terminated and truncated is (k == MAX_STEPS["knock_over_can"] - 1)
    assert info["reason"] == "time limit" and not info["moved_right"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(still)
    with pytest.raises(ValueError, match="must be 'knock_over_can'"):
        env.reset(options={"task": "push_button"})
    env.reset(seed=EVAL_SEED_START)
    _, _, terminated, truncated, info = env.step(np.full(7, np.nan))      # as the evaluator: a broken episode
    assert not terminated and truncated and info["reason"].startswith("policy:")
    env.close()
    with pytest.raises(ValueError, match="unknown task"):
        mgym.WidowXEnv("fly_to_the_moon")
