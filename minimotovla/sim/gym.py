"""The WidowX world as a Gymnasium environment: one id per task, and one whose task is chosen at ``reset``.

    import gymnasium as gym
    import minimotovla.sim.gym                   # registers the ids below
    env = gym.make("minimotovla/WidowX-KnockOverCan-v0", render_mode="rgb_array")
    obs, info = env.reset(seed=1_000_000)        # the evaluator's scene of that seed
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

**Ids.** ``minimotovla/WidowX-<Task>-v0`` for every task of ``sim/tasks.py: TASKS`` (``red_cube_on_plate`` ->
``WidowX-RedCubeOnPlate-v0``), and ``minimotovla/WidowX-v0``, whose task is ``reset(options={"task": name})``
(or drawn from the environment's random generator when none is given).

**One step is one control step at 5 Hz**, as the datasets and the evaluator (``evaluate/rollout.py``):

- observation ``Dict``: ``image`` the camera's RGB frame (H, W, 3) uint8, the one a policy sees
  (``rollout.render_rgb``); ``q`` the proprioception (x, y, z, roll, pitch, yaw, gripper), float64;
  ``instruction`` the task's words (a ``Text`` space);
- action ``Box`` (7,): the delta end-effector command (dx, dy, dz in m, droll, dpitch, dyaw in rad) and the
  gripper command (0 open .. 1 closed), bounded by the per-step limits of ``sim/ik.py: clip_action``;
- reward 1.0 at the step the task's success check holds, else 0 (sparse); ``terminated`` on success;
  ``truncated`` at the task's step limit (``rollout.MAX_STEPS``) or when the physics broke;
- ``info``: the task, the scene seed, the step, the partial metrics (``evaluate/metrics.py``: reached,
  touched, grasped, moved_right, moved_wrong) and, at the end, the ``reason`` the evaluator would record.

**Seeds.** ``reset(seed=s)`` builds the scene of seed ``s``, the same scene the evaluator builds for that seed
(``evaluate/seeds.py``: evaluation seeds from 1,000,000, validation seeds from 2,000,000; datasets below
1,000,000). ``reset()`` without a seed draws an evaluation seed from the environment's generator. A scripted
policy that reads the world (the expert) finds it at ``env.unwrapped.world``.
"""
from __future__ import annotations

import string

import gymnasium
import numpy as np
from gymnasium import spaces

from ..evaluate.metrics import FLAGS
from ..evaluate.rollout import MAX_STEPS, LiveEpisode, check_chunk, render_rgb
from ..evaluate.seeds import VALIDATION_SEED_START
from . import EVAL_SEED_START, TASKS
from .ik import MAX_DELTA_POS, MAX_DELTA_ROT
from .world import DEFAULT_IMAGE_SIZE

MULTI_TASK_ID = "minimotovla/WidowX-v0"
CHARSET = "".join(sorted(set(string.ascii_letters + string.digits + " ,.'-") |
                         {c for t in TASKS.values() for c in t.instruction}))   # the instructions' characters
MAX_INSTRUCTION = 200                                                           # characters
# q's bounds: the pinch within 2 m of the base (the arm reaches 0.65 m), the angles wrapped to [-pi, pi], the
# gripper's closedness 0..1 with room for the fingers' overshoot while they settle
Q_BOUND = np.array([2.0, 2.0, 2.0, np.pi, np.pi, np.pi, 1.5])


def task_id(task: str) -> str:
    """``red_cube_on_plate`` -> ``minimotovla/WidowX-RedCubeOnPlate-v0``."""
    return "minimotovla/WidowX-" + "".join(w.capitalize() for w in task.split("_")) + "-v0"


class WidowXEnv(gymnasium.Env):
    """One task (``task``) or any (``task=None``: chosen at ``reset``) of the WidowX world; the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, task: str | None = None, render_mode: str | None = None, image_size=DEFAULT_IMAGE_SIZE):
        if task is not None and task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task, self.render_mode, self.image_size = task, render_mode, tuple(int(x) for x in image_size)
        h, w = self.image_size
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "q": spaces.Box(-Q_BOUND, Q_BOUND, (7,), np.float64),
            "instruction": spaces.Text(MAX_INSTRUCTION, min_length=1, charset=CHARSET)})
        limit = np.array([MAX_DELTA_POS] * 3 + [MAX_DELTA_ROT] * 3, np.float32)
        self.action_space = spaces.Box(np.append(-limit, 0.0).astype(np.float32), np.append(limit, 1.0).astype(np.float32),
                                       dtype=np.float32)
        self.episode = None

    @property
    def world(self):
        """The episode's simulated world (``sim/world.py``), for policies that read the true state."""
        return None if self.episode is None else self.episode.world

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        task = (options or {}).get("task", self.task)
        if task is None:
            task = list(TASKS)[int(self.np_random.integers(len(TASKS)))]
        if task not in TASKS or (self.task is not None and task != self.task):
            raise ValueError(f"options['task'] must be {'a task of TASKS' if self.task is None else repr(self.task)}, "
                             f"got {task!r}")
        scene = int(seed) if seed is not None else int(self.np_random.integers(EVAL_SEED_START, VALIDATION_SEED_START))
        self.close()
        self.episode = LiveEpisode(task, scene, image_size=self.image_size)
        return self._observation(), self._info()

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        if not self.episode.running:
            raise RuntimeError("the episode has ended: call reset()")
        chunk, problem = check_chunk(np.asarray(action, dtype=np.float64)[None])   # one action: a chunk of one
        self.episode.take(chunk, problem)
        ep = self.episode
        success = ep.reason == "success"
        truncated = not success and not ep.running
        if truncated and not ep.reason:
            ep.reason = "time limit"
        return self._observation(), float(success), success, truncated, self._info()

    def render(self):
        if self.render_mode == "rgb_array" and self.episode is not None:
            return render_rgb(self.episode.world)
        return None

    def close(self):
        if self.episode is not None:
            self.episode.world.close()
            self.episode = None

    def _observation(self) -> dict:
        w = self.episode.world
        return {"image": render_rgb(w), "q": np.asarray(w.ee_pose(), np.float64), "instruction": self.episode.instruction}

    def _info(self) -> dict:
        ep = self.episode
        return {"task": ep.task.name, "scene_seed": ep.seed, "step": ep.world.t, "max_steps": MAX_STEPS[ep.task.name],
                **{k: bool(ep.progress.flags[k]) for k in FLAGS}, **({"reason": ep.reason} if ep.reason else {})}


def register_all() -> list[str]:
    """Register every task's id and the multi-task id (once); the ids."""
    ids = []
    for name in TASKS:
        ids.append(task_id(name))
        if ids[-1] not in gymnasium.registry:
            gymnasium.register(ids[-1], entry_point=WidowXEnv, kwargs={"task": name}, max_episode_steps=None)
    if MULTI_TASK_ID not in gymnasium.registry:
        gymnasium.register(MULTI_TASK_ID, entry_point=WidowXEnv, kwargs={"task": None})
    return ids + [MULTI_TASK_ID]


IDS = register_all()
