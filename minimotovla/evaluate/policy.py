"""The policy interface of closed-loop evaluation, and the two policies built in.

A policy sees one observation per call and answers with a *chunk* of actions,
all of which are executed (one per 5 Hz control step) before it is asked again::

    class Policy:
        name: str                                   # display name, e.g. "MotoVLA (R + H)"
        def reset(self, world, seed: int) -> None   # a new episode; world.task is the task
        def act(self, obs: dict) -> np.ndarray      # (k, 7) actions, k >= 1

A policy may also answer many worlds in one call (``batched.py`` steps worlds
side by side; ``train.policy.ActionPolicy`` does, batching its networks)::

        def new_episode(self, world, seed: int) -> object          # the episode's own state
        def act_many(self, observations: list, episodes: list) -> list
            # one chunk per observation, or the exception that world's observation raised

and must then give every world the chunk ``reset`` + ``act`` would give it alone.
A policy without them is asked world by world, one copy of it per live world.

``obs`` holds ``image`` ((H, W, 3) uint8, rendered at the dataset image size),
``q`` (``world.ee_pose()``, (7,)), ``instruction``, ``t`` (the control step) and
``world`` (the World itself: only privileged, oracle policies may read it). An
action is ``(dx, dy, dz, droll, dpitch, dyaw, gripper closedness in [0, 1])``,
the convention of ``sim/ik.py`` and of the recorded datasets.

A policy may carry ``used_seeds`` (a set of ints: the scene seeds it trained or
validated on); evaluation refuses to roll out on any of them (``seeds.py``).

:class:`PolicySpec` is the picklable recipe that worker processes build their
own policy from: ``expert`` (the scripted ``sim.expert.RobotExpert`` driven
through the same code, one action per chunk: the oracle that checks the
harness), ``random`` (uniform random actions within ``ik.clip_action``'s limits)
and ``checkpoint`` (a trained policy: ``train.policy.load_policy(path, **options)``,
imported only when such a spec is built).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..sim.expert import RobotExpert
from ..sim.ik import MAX_DELTA_POS, MAX_DELTA_ROT
from ..utils import BadInput

KINDS = ("expert", "random", "checkpoint")
EXPERT_RNG_OFFSET = 7  # the expert's noise generator is seeded with seed + 7, as in sim/generate and success_rates
RANDOM_CHUNK = 4  # actions per chunk of the random policy (the model's chunk length c)


class Policy:
    """Base class: override ``reset`` and ``act`` (see the module docstring)."""

    name: str = "policy"

    def reset(self, world, seed: int) -> None:
        """Start a new episode in ``world`` (``world.task`` is the task)."""

    def act(self, obs: dict) -> np.ndarray:
        """The next chunk of actions, (k, 7) with k >= 1."""
        raise NotImplementedError


class ExpertPolicy(Policy):
    """The scripted robot expert as a policy (privileged: it reads ``obs["world"]``).

    Once the expert's plan is done it holds still, so an episode runs to its
    step limit exactly like ``sim.record.rollout`` stops there."""

    name = "expert"

    def reset(self, world, seed: int) -> None:
        self.expert = RobotExpert(world, world.task, np.random.default_rng(seed + EXPERT_RNG_OFFSET))

    def act(self, obs: dict) -> np.ndarray:
        world, t = obs["world"], obs["t"]
        if self.expert.done(world, t):
            return np.concatenate([np.zeros(6), [obs["q"][6]]])[None]  # (1, 7): hold the pose and the grip
        return np.asarray(self.expert.act(world, t), dtype=float)[None]  # (1, 7)


class RandomPolicy(Policy):
    """Uniform random delta actions within the per-step limits, random gripper; seeded per episode."""

    name = "random"

    def __init__(self, chunk: int = RANDOM_CHUNK):
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise BadInput(f"random policy: chunk must be a positive integer, got {chunk!r}")
        self.chunk = chunk

    def reset(self, world, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        hi = np.array([MAX_DELTA_POS] * 3 + [MAX_DELTA_ROT] * 3 + [1.0])
        lo = np.concatenate([-hi[:6], [0.0]])
        return self.rng.uniform(lo, hi, size=(self.chunk, 7))  # (k, 7)


@dataclass(frozen=True)
class PolicySpec:
    """How to build a policy, picklable, so that every worker process builds its own."""

    kind: str  # "expert", "random" or "checkpoint"
    path: str | None = None  # the checkpoint file (kind "checkpoint" only)
    options: dict = field(default_factory=dict)  # keyword arguments of the policy (random: chunk; checkpoint: load_policy's)

    @classmethod
    def parse(cls, text: str, options: dict | None = None) -> PolicySpec:
        """``expert``, ``random`` or a checkpoint path, as given on the command line."""
        if text in ("expert", "random"):
            return cls(text, None, dict(options or {}))
        return cls("checkpoint", str(text), dict(options or {}))

    def to_dict(self) -> dict:
        return asdict(self)

    def build(self) -> Policy:
        """A fresh policy; bad settings and missing or corrupt checkpoints raise BadInput."""
        if self.kind not in KINDS:
            raise BadInput(f"policy kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.kind == "expert":
            if self.options:
                raise BadInput(f"the expert policy takes no options, got {sorted(self.options)}")
            return ExpertPolicy()
        if self.kind == "random":
            unknown = sorted(set(self.options) - {"chunk"})
            if unknown:
                raise BadInput(f"the random policy takes only the option chunk, got {unknown}")
            return RandomPolicy(**self.options)
        return load_checkpoint_policy(self.path, self.options)


def load_checkpoint_policy(path, options: dict) -> Policy:
    """``train.policy.load_policy(path, **options)``: a stage-2 checkpoint as a policy (BadInput otherwise)."""
    if not path or not Path(path).is_file():
        raise BadInput(f"policy {path!r} is neither expert, random nor a checkpoint file (not found)")
    from ..train.policy import load_policy  # torch and the model load only for a checkpoint

    policy = load_policy(path, **options)
    if not all(callable(getattr(policy, m, None)) for m in ("reset", "act")):
        raise BadInput(f"checkpoint {path}: load_policy returned a {type(policy).__name__}, not a Policy")
    return policy
