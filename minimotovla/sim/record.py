"""Recording: run an agent in a world, render every control step, make an Episode.

    world = build_world(seed, task)
    agent = RobotExpert(world, get_task(task), rng)        # or human.HumanDemonstrator(world, task, rng)
    ep = record_episode(world, agent, max_steps=45)         # minimotovla.episode.Episode

Loop (5 Hz): render frame t -> ``agent.done``? -> ``a = agent.act(world, t)``
-> robot: ``world.step(a)`` (IK + servos for 1/5 s); human: the demonstrator
has moved the mocap hand (and any carried object) itself, ``world.step()``
runs the physics. After the loop the task's success check runs on the final
state. ``q`` is recorded per frame and ``actions[t]`` is the action executed
after frame ``t`` (robot only).

Depth is stored rounded to ``DEPTH_RESOLUTION`` (0.1 mm, still float32
metres): the rendered depth's last bits are noise that zlib cannot compress,
and dropping them makes episode files about a quarter smaller.
"""
from __future__ import annotations

import mujoco
import numpy as np

from ..datasets.episode import Episode
from .tasks import get_task

DEPTH_RESOLUTION = 1e-4  # m: depth is stored rounded to this (far below any tracking error)
GEOM_TYPES = {int(mujoco.mjtGeom.mjGEOM_PLANE): "plane", int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
              int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule", int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
              int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder", int(mujoco.mjtGeom.mjGEOM_BOX): "box"}


def geom_table(world) -> dict:
    """Geometry rows for the viewer: visible geoms of the table, present objects and the embodiment."""
    m = world.model
    present = {m.body(n).id for n in world.objects} | {m.body(n).id for n in world.drawn_bodies}
    present |= {m.body("button_cap").id} if "button" in world.objects else set()
    rows = [g for g in range(m.ngeom) if int(m.geom_type[g]) in GEOM_TYPES
            and (m.geom_bodyid[g] == 0 or m.geom_bodyid[g] in present)]
    rgba = np.array([m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g] for g in rows])
    return {"geom_body": m.geom_bodyid[rows].astype(np.int32), "geom_type": [GEOM_TYPES[int(m.geom_type[g])] for g in rows],
            "geom_size": m.geom_size[rows].copy(), "geom_pos": m.geom_pos[rows].copy(),
            "geom_quat": m.geom_quat[rows].copy(), "geom_rgba": rgba.reshape(-1, 4)}


class _Frames:
    """Per-frame buffers of one episode."""

    def __init__(self):
        self.rgb, self.depth, self.seg, self.pos, self.quat, self.q = [], [], [], [], [], []

    def add(self, world) -> None:
        obs = world.render()
        self.rgb.append(obs["rgb"])
        self.depth.append(obs["depth"])
        self.seg.append(obs["seg_body"])
        self.pos.append(world.data.xpos.copy())
        self.quat.append(world.data.xquat.copy())
        if world.is_robot:
            self.q.append(world.ee_pose())


def record_episode(world, agent, max_steps: int, extra: dict | None = None) -> Episode:
    """Run ``agent`` for at most ``max_steps`` control steps and return the Episode."""
    if world.task is None:
        raise ValueError("record_episode: the world was built without a task (build_world(seed, task=...))")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    frames, actions = _Frames(), []
    frames.add(world)
    for t in range(max_steps):
        if agent.done(world, t):
            break
        a = agent.act(world, t)
        if world.is_robot:
            a = np.asarray(a, dtype=float)
            world.step(a)
            actions.append(a)
        else:
            world.step()
        frames.add(world)
    return _episode(world, frames, actions, get_task(world.task.name).success(world), extra or {})


def rollout(world, agent, max_steps: int) -> bool:
    """Run ``agent`` like ``record_episode`` but without rendering; return the success flag."""
    for t in range(max_steps):
        if agent.done(world, t):
            break
        a = agent.act(world, t)
        world.step(np.asarray(a, dtype=float) if world.is_robot else None)
    return bool(world.task.success(world))


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """Depth (m) rounded to DEPTH_RESOLUTION, float32."""
    return (np.round(depth / DEPTH_RESOLUTION) * DEPTH_RESOLUTION).astype(np.float32)


def _episode(world, frames: _Frames, actions: list, success: bool, extra: dict) -> Episode:
    seg = np.stack(frames.seg)  # (T, H, W)
    ids = [world.model.body(n).id for n in world.mask_bodies]
    return Episode(
        rgb=np.stack(frames.rgb), depth=quantize_depth(np.stack(frames.depth)), mask=np.isin(seg, ids), seg_body=seg,
        K=world.K, T_world_cam=world.T_world_cam, T_world_base=world.T_world_base.copy(),
        body_names=list(world.body_names), body_pos=np.stack(frames.pos), body_quat=np.stack(frames.quat),
        **geom_table(world), instruction=world.task.instruction, task=world.task.name,
        embodiment=world.embodiment, seed=int(world.seed), success=bool(success),
        fps=5.0, embodiment_bodies=list(world.embodiment_bodies),
        q=np.stack(frames.q) if world.is_robot else None,
        actions=np.stack(actions) if world.is_robot and actions else None,
        extra={"objects": sorted(world.objects), "mask_bodies": list(world.mask_bodies), **extra}).validate()
