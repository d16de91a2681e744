"""Many worlds side by side: one policy call per decision for all of them.

    jobs = [(task, seed, max_steps, record, image_size), ...]
    for index, res in run_worlds(policy, enumerate(jobs), worlds=8):
        ...                                               # as episodes end, not in job order

Up to ``worlds`` episodes are live at once, each a ``rollout.LiveEpisode`` (its own fresh world,
step limit, flags and recording). At every decision all live worlds are observed, the policy answers
all of them in one call (``act_many``), and each world executes its whole chunk; a world whose
episode ends (success, time limit, a broken chunk or physics) drops out and the next job's world
takes its place. Everything that decides an episode is its own: its world, its seed, and (for a
trained policy, ``train/policy.py``) its noise generator and a batch-invariant computation, so an
episode's outcome is the one ``rollout_episode`` gives it alone (``tests/test_batched_rollouts.py``).

A policy without ``act_many`` (the expert, random, privileged policies) is asked world by world, one
copy of it per live world (``_OnePerWorld``), so that episodes never share a policy's state.
Failures stay per episode, as in ``rollout.py``: a world whose observation the policy refuses gets
that exception back and fails; if the batched call itself raises, every world of that call fails
with the reason a single ``act`` would have given.

All worlds of a process render with the one shared offscreen renderer (``sim/world.py``): one
renderer per world draws the same pixels at the same cost (6.4 ms of CPU per 160 x 160 RGB frame
either way, 16 worlds, measured 2026-12-21) and holds 16 GL contexts.

Measured 2026-12-21 on a 2-core AMD EPYC shared with other runs (load average up to 3.6), the code
before worlds side by side (``f0abf28``, whose single worker ran torch on its two default threads)
against this one: a classroom pi0 (B) policy with boxes (``train --stage 2 --variant pi0 --preset
classroom --boxes --steps 300``), ``evaluate CKPT --episodes 24`` (168 episodes, 8845 control steps,
2 videos per task), whole process, median of the runs:

    --workers 1:  251 s before worlds side by side (0.52-0.98 episodes/s), 97 s with 16 worlds (1.75-1.83)
    --workers 2:  159 s before (0.85-2.11 episodes/s), 42 s with 16 worlds (2.35-4.43, 4.18 median)

(the ranges are the runs' own ``episodes_per_second``; every one of the 168 episodes had the same
outcome both ways). 16 worlds against 8 (3 tasks x 8 episodes, one worker): 0.96 of the time.
Of one worker's CPU time with 16 worlds (py-spy, the same 168 episodes): physics 33 % (stepping
27 %, IK 7 %), the policy 37 % (detector 18 %, VLM prefix 11 %, Euler steps 7 %), recording the
videos 16 %, progress flags 4 %, rendering the observations 4 %.
"""
from __future__ import annotations

import copy
from collections import deque
from collections.abc import Iterable, Iterator

from .rollout import EpisodeResult, LiveEpisode, act_failure, check_chunk


class _OnePerWorld:
    """``act_many`` for a policy that has only ``reset`` and ``act``: a copy of it per live episode."""

    def __init__(self, policy):
        self.policy, self.free = policy, []

    def new_episode(self, world, seed: int):
        p = self.free.pop() if self.free else copy.deepcopy(self.policy)
        p.reset(world, seed)
        return p

    def end_episode(self, p) -> None:
        self.free.append(p)

    @staticmethod
    def act_many(observations: list, copies: list) -> list:
        out = []
        for obs, p in zip(observations, copies):
            try:
                out.append(p.act(obs))
            except Exception as exc:  # noqa: BLE001 -- fails that world's episode only
                out.append(exc)
        return out


def batched(policy):
    """``policy`` if it answers many worlds in one call, else a wrapper that asks it world by world."""
    return policy if callable(getattr(policy, "act_many", None)) else _OnePerWorld(policy)


def _answer(chunk) -> tuple:
    """(checked chunk, "") or (None, reason) for one world's answer (a chunk or an exception)."""
    return (None, act_failure(chunk)) if isinstance(chunk, BaseException) else check_chunk(chunk)


def run_worlds(policy, jobs: Iterable, worlds: int, stop=None) -> Iterator[tuple[int, EpisodeResult]]:
    """Roll out ``jobs``, (index, (task, seed, max_steps, record, image_size)) pairs, with up to ``worlds``
    worlds side by side; yields (index, EpisodeResult) as episodes end. ``jobs`` is read lazily, one job
    whenever a world is free, so it may be a queue that other worker processes read too. ``stop`` (a
    function, optional) is asked before every decision: True ends the rollouts there, the live episodes
    abandoned (Ctrl-C, ``interrupts.py``)."""
    agent = batched(policy)
    source = iter(jobs)
    live: deque = deque()                                      # (index, LiveEpisode, the policy's episode state)
    exhausted = False
    while True:
        if stop is not None and stop():
            for _, ep, _ in live:
                ep.world.close()
            return
        while not exhausted and len(live) < worlds:
            item = next(source, None)
            if item is None:
                exhausted = True
                break
            index, (task, seed, max_steps, record, image_size, *instruction) = item   # (+ another phrasing)
            ep = LiveEpisode(task, seed, max_steps, record, image_size, *instruction)
            live.append((index, ep, agent.new_episode(ep.world, ep.seed)))
        if not live:
            return
        observations = [ep.observe() for _, ep, _ in live]
        try:
            answers = agent.act_many(observations, [state for _, _, state in live])
        except Exception as exc:  # noqa: BLE001 -- the call failed as a whole: each of its worlds fails
            answers = [exc] * len(live)
        for (_, ep, _), chunk in zip(live, answers):
            ep.take(*_answer(chunk))
        still = deque()
        for index, ep, state in live:
            if ep.running:
                still.append((index, ep, state))
                continue
            if hasattr(agent, "end_episode"):
                agent.end_episode(state)
            yield index, ep.finish(policy)
        live = still
