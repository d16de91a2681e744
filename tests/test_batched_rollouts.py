"""Worlds side by side (evaluate/batched.py): every episode's outcome is the one it has alone.

The one-world path (``rollout_episode``: ``reset`` + ``act``) against ``evaluate`` with several worlds
per worker (and two workers): success, steps, the partial flags and the reason of every episode, for
the scripted expert, the random policy and a tiny trained checkpoint with and without boxes; the
trained policy's chunks are compared bit for bit, one world against the same world in a batch.
"""
import shutil

import numpy as np
import pytest
import torch

from minimotovla.evaluate import Policy, PolicySpec, evaluate, rollout_episode
from minimotovla.evaluate.batched import run_worlds
from minimotovla.evaluate.rollout import LiveEpisode, render_rgb
from minimotovla.sim import EVAL_SEED_START, build_world

SMALL = (32, 32)
TASKS = ["push_button", "red_cube_on_plate"]


def _rows(rows):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _alone(spec, episodes, **kw):
    """The one-world path, episode by episode, for the (task, seed) of each row."""
    return [rollout_episode(spec, e["task"], e["seed"], **kw).outcome() for e in episodes]


def test_the_observation_is_the_rgb_pass_of_the_full_render():
    world = build_world(EVAL_SEED_START + 3, "red_cube_on_plate")
    for _ in range(3):
        np.testing.assert_array_equal(render_rgb(world), world.render()["rgb"])
        world.step(np.array([0.02, 0.01, -0.01, 0.0, 0.0, 0.2, 1.0]))


@pytest.mark.parametrize("spec", [PolicySpec("expert"), PolicySpec("random", options={"chunk": 3})],
                         ids=["expert", "random"])
def test_worlds_side_by_side_give_each_episode_its_one_world_outcome(spec):
    kw = dict(record_videos=0, progress=False, image_size=SMALL)
    many = evaluate(spec, TASKS, 3, workers=1, worlds=4, **kw)              # 6 episodes: worlds drop out and refill
    assert _rows(many["episodes"]) == _rows(_alone(spec, many["episodes"], image_size=SMALL))
    assert many["worlds"] == 4
    two = evaluate(spec, TASKS, 3, workers=2, worlds=2, **kw)
    assert _rows(two["episodes"]) == _rows(many["episodes"])
    if spec.kind == "expert":
        assert all(e["success"] for e in many["episodes"])


class BrokenSometimes(Policy):
    """Crashes in the episodes of one seed, acts in the others (a policy with reset and act only)."""

    name = "broken sometimes"

    def reset(self, world, seed):
        self.bad = seed == EVAL_SEED_START + 1

    def act(self, obs):
        if self.bad and obs["t"] >= 2:
            raise RuntimeError("the policy crashed")
        return np.zeros((2, 7))


def test_a_broken_episode_fails_alone_among_worlds():
    jobs = [("push_button", EVAL_SEED_START + k, 6, False, SMALL) for k in range(3)]
    got = dict(run_worlds(BrokenSometimes(), enumerate(jobs), worlds=3))
    assert [got[k].reason for k in range(3)] == ["time limit", "policy: act raised RuntimeError (the policy crashed)",
                                                 "time limit"]
    assert [got[k].steps for k in range(3)] == [6, 2, 6]


def test_the_classroom_networks_compute_an_image_alike_in_any_batch():
    """The classroom VLM (ResNet stem, whose convolutions choose their algorithm by the batch) and its
    Predictor, made batch-invariant as a policy makes them: one frame alone and among six, bit for bit."""
    from minimotovla.model import MotoVLA
    from minimotovla.model.config import model_config
    from minimotovla.train.policy import _batch_invariant

    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = MotoVLA(model_config("classroom", vocab_size=64), io=("actions",)).eval()
    _batch_invariant(model)
    g = torch.Generator().manual_seed(1)
    image = torch.rand(6, 3, 160, 160, generator=g)
    tokens, valid = torch.randint(4, 64, (6, 9), generator=g), torch.ones(6, 9, dtype=torch.bool)
    state, noise = torch.randn(6, 7, generator=g), torch.randn(6, 4, 7, generator=g)
    with torch.no_grad():
        many = model.sample(image, tokens, valid, state, io="actions", noise=noise)
        for k in (0, 3, 5):
            one = model.sample(image[k:k + 1], tokens[k:k + 1], valid[k:k + 1], state[k:k + 1], io="actions",
                               noise=noise[k:k + 1])
            assert torch.equal(one[0], many[k])
            assert torch.equal(model.vlm.encode_image(image[k:k + 1])[0], model.vlm.encode_image(image)[k])


# ------------------------------------------------------------------ a tiny trained policy
@pytest.fixture(scope="module")
def checkpoints(tiny_datasets, tmp_path_factory):
    """Tiny stage-2 checkpoints (2 steps) without and with boxes: {"plain": path, "boxes": path}."""
    from minimotovla.train import stage2 as s2
    from minimotovla.train.stage0 import train_stage0

    home = tmp_path_factory.mktemp("batched_home")
    shutil.copytree(tiny_datasets, home / "datasets" / "tiny")
    torch.set_num_threads(1)
    train_stage0("tiny", root=home, progress=False, evaluate=False)
    out = {}
    for name, boxes in (("plain", False), ("boxes", True)):
        run = s2.train_stage2("tiny", "pi0", root=home, steps=2, boxes=boxes, progress=False)
        out[name] = str(shutil.copy(run["path"], home / f"{name}.pt"))
    return out


@pytest.mark.parametrize("kind", ["plain", "boxes"])
def test_a_trained_policy_gives_each_world_its_own_chunk_bit_for_bit(checkpoints, kind):
    """act_many over five worlds (two instructions of different lengths) against act on each alone."""
    from minimotovla.train.policy import load_policy

    policy = load_policy(checkpoints[kind])
    jobs = [(task, EVAL_SEED_START + k) for task in TASKS for k in range(2)] + [("knock_over_can", EVAL_SEED_START)]
    live = [LiveEpisode(task, seed) for task, seed in jobs]
    obs = [ep.observe() for ep in live]
    eps = [policy.new_episode(ep.world, ep.seed) for ep in live]
    first, second = policy.act_many(obs, eps), policy.act_many(obs, eps)   # two decisions of every episode
    for k, ep in enumerate(live):
        policy.reset(ep.world, ep.seed)
        np.testing.assert_array_equal(policy.act(obs[k]), first[k])
        np.testing.assert_array_equal(policy.act(obs[k]), second[k])
        assert not np.array_equal(first[k], second[k])                  # each decision draws its own noise


@pytest.mark.parametrize("kind", ["plain", "boxes"])
def test_a_trained_policy_has_the_same_outcomes_side_by_side(checkpoints, kind):
    spec = PolicySpec("checkpoint", checkpoints[kind])
    many = evaluate(spec, TASKS, 3, workers=1, worlds=4, record_videos=0, progress=False, max_steps=12)
    assert _rows(many["episodes"]) == _rows(_alone(spec, many["episodes"], max_steps=12))


def test_a_world_whose_instruction_the_policy_refuses_fails_alone(checkpoints):
    from minimotovla.train.policy import load_policy

    policy = load_policy(checkpoints["boxes"])
    live = [LiveEpisode("push_button", EVAL_SEED_START + k) for k in range(2)]
    obs = [ep.observe() for ep in live]
    obs[1] = {**obs[1], "instruction": "fly to the moon"}
    out = policy.act_many(obs, [policy.new_episode(ep.world, ep.seed) for ep in live])
    assert out[0].shape == (4, 7) and isinstance(out[1], Exception) and "moon" in str(out[1])


def test_the_cached_detector_answers_as_the_uncached_one(checkpoints):
    """greedy_cached (rollouts) against stage 0's greedy_answers (training's detector labels)."""
    from minimotovla.model.vlm import images_from_uint8
    from minimotovla.train import grounding
    from minimotovla.train.policy import load_policy
    from minimotovla.train.stage0_eval import greedy_answers

    policy = load_policy(checkpoints["boxes"])
    frames = [LiveEpisode(task, EVAL_SEED_START + k).observe()["image"] for task in TASKS for k in range(3)]
    images = images_from_uint8(np.stack(frames))
    prompts = [p for _ in frames for p in ("detect red cube", "detect plate")]
    index = torch.arange(len(frames)).repeat_interleave(2)
    want = greedy_answers(policy.detector, policy.tok, images[index], prompts, max_new=4)
    assert grounding.greedy_cached(policy.detector, policy.tok, images, index, prompts, max_new=4) == want
    one = grounding.greedy_cached(policy.detector, policy.tok, images[:1], index[:2], prompts[:2], max_new=4)
    assert one == want[:2]


def test_rollout_speed_reports_episodes_per_second():
    from minimotovla.evaluate.speed import rollout_speed

    r = rollout_speed("random", episodes=2, workers=1, worlds=2, tasks=["push_button"], max_steps=4)
    assert r["episodes"] == 2 and r["episodes_per_s"] > 0 and r["worlds"] == 2 and r["workers"] == 1
