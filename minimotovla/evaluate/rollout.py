"""One closed-loop episode: a policy in a fresh world until success or the step limit.

    res = rollout_episode(PolicySpec("random"), "red_cube_on_plate", seed=1_000_000)
    res.success, res.steps, res.reached, res.reason

Loop (5 Hz, as the datasets): render the observation (the camera's RGB pass,
``render_rgb``) -> ``policy.act`` gives a chunk (k, 7) -> execute every action
of it, one per control step (``world.step``), checking the task's success after
each; stop at the first success or at the step limit. The whole chunk is
executed, as in the paper. ``LiveEpisode`` holds one episode in progress;
``rollout_episode`` steps one, ``batched.run_worlds`` many side by side.

Step limits (``MAX_STEPS``): SIMPLER gives Bridge tasks 60 control steps. The
scripted expert, measured on 20 evaluation seeds per task, succeeds after
21-43 steps on pick/place and stack, so those keep SIMPLER's 60; it presses
the button or knocks the can over after 8-21 steps, so those get 40 (about
twice that). The motions no labeled task shows, on 20 evaluation seeds: it
presses the button twice after 11-19 steps (40), turns the cube after 18-24,
slides it after 14-26 and wipes the towel after 18-28 (60).

Nothing a policy or the physics does crashes a run: an action chunk of the
wrong shape, NaN or inf, an exception in ``act``, NaN in the state, MuJoCo's
instability warnings (it resets the state itself on a bad qpos/qvel/qacc) or
an exception in ``world.step`` ends the episode as a failure whose ``reason``
says why ("policy: ...", "physics: ..."). Otherwise ``reason`` is "success" or
"time limit". The same (policy, task, seed) always gives the same result.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..datasets.episode import EpisodeError
from ..geometry import matrix_to_rpy, rpy_to_matrix
from ..sim import TASKS, build_world, get_task
from ..sim.ik import clip_action
from ..sim.record import _episode, _Frames  # the recorder's own frame buffers, so rollouts are Episode files too
from ..sim.world import DEFAULT_IMAGE_SIZE, _renderer  # the shared renderer: render_rgb draws its RGB pass
from .metrics import FLAGS, Progress
from .policy import PolicySpec

STEPS_BY_KIND = {"pick_place": 60, "stack": 60, "knock_over": 40, "push_button": 40,  # see the module docstring
                 "slide": 60, "press_twice": 40, "turn": 60, "wipe": 60}
MAX_STEPS = {name: STEPS_BY_KIND[t.kind] for name, t in TASKS.items()}  # task -> control steps
_UNSTABLE = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                              mujoco.mjtWarning.mjWARN_BADQACC)]


@dataclass
class EpisodeResult:
    """Outcome of one rollout (and, when recorded, everything needed to replay it)."""

    task: str  # task name
    seed: int  # scene seed
    success: bool  # the task's success check held after some action
    steps: int  # control steps taken
    reached: bool  # the pinch came within metrics.REACH_DIST of the task object (the flags: metrics.py)
    touched: bool  # the arm or fingers touched the task object
    grasped: bool  # the task object was lifted while touched
    moved_right: bool  # the task object moved (button: pressed; can: also tilted)
    moved_wrong: bool  # some other object moved
    reason: str  # "success", "time limit", or "policy: ..." / "physics: ..." for a broken episode
    seconds: float  # wall-clock time from its world's creation to its end (side by side: the other worlds' turns too)
    frames: np.ndarray | None = None  # recorded: (T, H, W, 3) uint8, T = frames kept (steps + 1 if not broken)
    q: np.ndarray | None = None  # recorded: (T, 7) proprioception per frame
    actions: np.ndarray | None = None  # recorded: (T - 1, 7) executed (clipped) actions
    chunks: list = field(default_factory=list)  # recorded: predicted chunks, each (k, 7) as returned
    chunk_steps: list = field(default_factory=list)  # recorded: the control step each chunk was predicted at
    episode: object = None  # recorded: the rollout as a datasets.episode.Episode (None if under 2 frames)

    def outcome(self) -> dict:
        """The JSON-able row of this episode (no arrays)."""
        return {"task": self.task, "seed": self.seed, "success": self.success, "steps": self.steps,
                **{k: getattr(self, k) for k in FLAGS}, "reason": self.reason, "seconds": round(self.seconds, 3)}


def chunk_poses(q, chunk) -> np.ndarray:
    """(k, 7) poses the chunk's (clipped) actions lead to from ``q``, in q's convention:
    positions and Euler angles integrated as ``ik.action_target`` applies them, gripper as commanded."""
    a = np.stack([clip_action(x) for x in chunk])  # (k, 7)
    out = np.empty_like(a)
    out[:, :3] = np.asarray(q[:3]) + np.cumsum(a[:, :3], axis=0)
    rpy = np.asarray(q[3:6]) + np.cumsum(a[:, 3:6], axis=0)
    out[:, 3:6] = [matrix_to_rpy(rpy_to_matrix(r)) for r in rpy]  # wrapped like world.ee_pose
    out[:, 6] = a[:, 6]
    return out


def check_chunk(chunk) -> tuple[np.ndarray | None, str]:
    """``(chunk as a float (k, 7) array, "")`` or ``(None, reason)`` for a broken one."""
    try:
        c = np.asarray(chunk, dtype=float)
    except (TypeError, ValueError) as exc:
        return None, f"policy: action chunk is not numeric ({exc})"
    if c.ndim != 2 or c.shape[1] != 7 or len(c) < 1:
        return None, f"policy: action chunk has shape {c.shape}, expected (k, 7) with k >= 1"
    if not np.all(np.isfinite(c)):
        return None, "policy: action chunk contains NaN or inf"
    return c, ""


def _physics_problem(world, warnings_before: list) -> str:
    d = world.data
    for name in ("qpos", "qvel"):
        if not np.all(np.isfinite(getattr(d, name))):
            return f"physics: NaN or inf in {name}"
    for w, before in zip(_UNSTABLE, warnings_before):
        if d.warning[w].number > before:
            return f"physics: MuJoCo {mujoco.mjtWarning(w).name[7:]} warning (unstable, state reset)"
    return ""


def _step(world, action) -> str:
    """Execute one action; "" or the reason the physics broke."""
    before = [world.data.warning[w].number for w in _UNSTABLE]
    try:
        world.step(action)
    except Exception as exc:  # noqa: BLE001 -- a broken simulation ends the episode, never the run
        return f"physics: {type(exc).__name__} in world.step ({exc})"
    return _physics_problem(world, before)


def render_rgb(world) -> np.ndarray:
    """The observation (H, W, 3) uint8: the RGB pass of ``world.render()`` alone.

    ``World.render`` draws a second pass (segmentation and depth) that a policy never sees; the
    first pass is drawn here with the same shared renderer, scene options and camera, so the pixels
    are the same (``tests/test_batched_rollouts.py`` compares them)."""
    r = _renderer(world.embodiment, world.model, *world.image_size)
    r.gl.make_current()
    mujoco.mjv_updateScene(world.model, world.data, r.opt, None, r.cam, mujoco.mjtCatBit.mjCAT_ALL, r.scene)
    rgb = np.empty((r.H, r.W, 3), np.uint8)
    mujoco.mjr_render(r.rect, r.scene, r.ctx)
    mujoco.mjr_readPixels(rgb, None, r.rect, r.ctx)
    return rgb[::-1].copy()


def _ask(policy, obs) -> tuple[np.ndarray | None, str]:
    try:
        chunk = policy.act(obs)
    except Exception as exc:  # noqa: BLE001 -- a failing policy fails its episode, never the run
        return None, act_failure(exc)
    return check_chunk(chunk)


def act_failure(exc: BaseException) -> str:
    """The ``reason`` of an episode whose policy raised ``exc`` when asked for a chunk."""
    return f"policy: act raised {type(exc).__name__} ({exc})"


def _run_chunk(world, task, chunk, limit: int, progress: Progress, frames, actions: list) -> str:
    """Execute ``chunk`` up to control step ``limit``: "success", a problem, or "" (go on)."""
    for a in chunk[: limit - world.t]:
        problem = _step(world, a)
        if problem:
            return problem
        progress.update(world)
        if frames is not None:                            # recorded: the executed (clipped) action and the frame
            actions.append(clip_action(a))
            frames.add(world)
        if task.success(world):
            return "success"
    return ""


class LiveEpisode:
    """One episode in progress: its fresh world, step limit, flags and (recorded) buffers.

    ``observe()`` -> ask the policy -> ``take(chunk, reason)`` while ``running``; then ``finish``.
    ``rollout_episode`` steps one of these, ``batched.run_worlds`` many side by side."""

    def __init__(self, task, seed: int, max_steps: int | None = None, record: bool = False,
                 image_size=DEFAULT_IMAGE_SIZE, instruction: str | None = None):
        self.t0 = time.perf_counter()
        self.task = get_task(task) if isinstance(task, str) else task
        self.instruction = self.task.instruction if instruction is None else str(instruction)  # another phrasing
        self.seed = int(seed)
        self.max_steps = MAX_STEPS[self.task.name] if max_steps is None else int(max_steps)
        self.world = build_world(self.seed, self.task.name, image_size=image_size)
        self.progress, self.frames = Progress(self.world, self.task), _Frames() if record else None
        if record:
            self.frames.add(self.world)
        self.chunks, self.chunk_steps, self.actions, self.reason = [], [], [], ""

    @property
    def running(self) -> bool:
        return self.world.t < self.max_steps and not self.reason

    def observe(self) -> dict:
        """The policy's observation (the policy interface, ``policy.py``)."""
        w = self.world
        image = self.frames.rgb[-1] if self.frames is not None else render_rgb(w)
        return {"image": image, "q": w.ee_pose(), "instruction": self.instruction, "t": w.t, "world": w}

    def take(self, chunk: np.ndarray | None, reason: str = "") -> None:
        """Execute the policy's checked chunk, or end the episode with ``reason`` (chunk None)."""
        if chunk is None:
            self.reason = reason
            return
        self.chunks.append(chunk)
        self.chunk_steps.append(self.world.t)
        self.reason = _run_chunk(self.world, self.task, chunk, self.max_steps, self.progress, self.frames,
                                 self.actions)

    def finish(self, policy) -> EpisodeResult:
        """The episode's result (with the recording, if kept); the world is closed."""
        reason, w = self.reason or "time limit", self.world
        res = EpisodeResult(self.task.name, self.seed, reason == "success", w.t, **self.progress.flags,
                            reason=reason, seconds=time.perf_counter() - self.t0)
        if self.frames is not None:
            _keep_recording(res, w, self.frames, self.actions, self.chunks, self.chunk_steps, policy)
        w.close()
        return res


def rollout_episode(policy, task, seed: int, max_steps: int | None = None, record: bool = False,
                    image_size=DEFAULT_IMAGE_SIZE) -> EpisodeResult:
    """Run ``policy`` (a Policy, or a PolicySpec to build) on ``task`` in scene ``seed``: one world.

    ``max_steps`` defaults to ``MAX_STEPS[task]``; ``record`` keeps frames, q, actions,
    the predicted chunks and an Episode; ``image_size`` (H, W) of the observations."""
    policy = policy.build() if isinstance(policy, PolicySpec) else policy
    ep = LiveEpisode(task, seed, max_steps, record, image_size)
    policy.reset(ep.world, ep.seed)
    while ep.running:
        ep.take(*_ask(policy, ep.observe()))
    return ep.finish(policy)


def _keep_recording(res, world, frames, actions, chunks, chunk_steps, policy) -> None:
    res.frames, res.q = np.stack(frames.rgb), np.stack(frames.q)
    res.actions = np.stack(actions) if actions else np.zeros((0, 7))
    res.chunks, res.chunk_steps = chunks, chunk_steps
    if len(frames.rgb) >= 2:
        extra = {"policy": getattr(policy, "name", type(policy).__name__), **res.outcome()}
        try:
            res.episode = _episode(world, frames, actions, res.success, extra)
        except EpisodeError:  # a broken state that the Episode format refuses: keep the outcome, skip the file
            res.episode = None
