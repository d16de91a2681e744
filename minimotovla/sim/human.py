"""The human demonstrator: a person's hand doing the tasks along human-like paths.

Stands in for the people of RH20T. Only the video of these episodes is kept
(no actions, no proprioception), so the hand is driven kinematically: a mocap
body (``hand.py``) whose pose is written once per control step, and a carried
object is attached to it kinematically (its free joint follows the hand,
gravity cancelled, until it is released just above the target).

Human-like paths. People move their hand along nearly straight paths with a
bell-shaped speed profile that minimises jerk (Flash & Hogan, 1985). Between
two waypoints p0 -> p1 taking T seconds, with s = t / T in [0, 1]:

    x(s) = p0 + (p1 - p0) (10 s^3 - 15 s^4 + 6 s^5)                   (min_jerk)

so velocity and acceleration are zero at both ends and the peak speed,
reached at s = 1/2, is 1.875 times the mean. On top of that:

- speed: every episode draws its own pace (people are slower or faster than
  the scripted robot), every segment a little more variation;
- approach: the arm comes from the side of the table (a random heading in a
  sector at right angles to the robot's reach, on the side away from the
  camera), not from the robot base;
- jitter: a smooth tremor (a few random low-frequency sinusoids, mm and
  degree sized) is added to the position and orientation.

Tasks: the four in-domain pick-and-place tasks and ``push_button`` (reach,
point, press the spring-loaded cap down past its travel through a real contact
of the index fingertip, release). An episode takes at most ``max_seconds``
(52 control steps); ``python -m minimotovla.sim.human`` measures the success
rate per task.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from . import hand as hand_lib
from .human_path import HumanPath, PathBuilder, Tremor, Waypoint, quat_mul, quat_ypr, rotate
from .tasks import TASKS, Task
from .world import CONTROL_HZ

SUPPORTED_KINDS = ("pick_place", "stack", "push_button")  # task kinds (tasks.py) a hand can demonstrate
OPEN = np.full(5, 0.1)                            # relaxed open hand: curl of (index, middle, ring, little, thumb)
POINT = np.array([0.0, 1.0, 1.0, 1.0, 0.7])       # index finger out, others curled


@dataclass(frozen=True)
class HumanConfig:
    """How the person moves (lengths in metres, times in seconds, angles in radians)."""

    mean_speed: float = 0.12            # mean hand speed of a move (its min-jerk peak is 1.875x this)
    speed_range: tuple = (0.7, 1.4)     # per-episode pace factor (the robot expert: 0.15-0.23 m/s, constant)
    segment_spread: float = 0.15        # +- relative variation of each move's duration
    min_move: float = 0.4               # shortest move (s)
    finger_time: float = 0.45           # time to close or open the fingers (s), >= one control step
    hold_time: float = 0.25             # stillness after a grasp or a press (s), >= one control step
    jitter_pos: float = 0.002           # tremor amplitude per axis (m)
    jitter_rot: float = 0.02            # tremor amplitude per axis (rad)
    jitter_band: tuple = (0.3, 1.5)     # tremor frequencies (Hz)
    sector_half: float = np.radians(40)  # half-width of the sector the arm comes from
    reach_from: float = 0.22            # horizontal start/end distance of the hand from the first object
    rest_height: float = 0.18           # palm height above the table at start and end
    hover: float = 0.08                 # pre-grasp / pre-press height above the contact pose
    carry_height: float = 0.10          # object bottom above the table top while carried
    grasp_pitch: tuple = (0.45, 0.75)   # fingers tilted down while grasping
    press_pitch: tuple = (0.9, 1.15)    # index tilted down while pressing
    roll_range: float = 0.12            # +- wrist roll
    arm_elevation: tuple = (0.25, 0.45)  # slope of the forearm up towards the shoulder
    grasp_curl: float = 0.38            # finger closure whose thumb-to-fingers gap holds a 4 cm cube
    place_noise: float = 0.004          # how far from the target centre things are put (m, per axis)
    clearance: float = 0.004            # gap under the object when it is released
    press_extra: float = 0.004          # how far past the cap's full travel the fingertip pushes
    settle: float = 0.4                 # time after the last move before done() (s)
    max_seconds: float = 10.4           # longest episode (s, settle included); slow paths are sped up to fit


def supported_tasks() -> list[str]:
    """Names of the tasks of ``TASKS`` the hand can demonstrate (kind in SUPPORTED_KINDS)."""
    return [name for name, t in TASKS.items() if t.kind in SUPPORTED_KINDS]


def check_task(task: str) -> Task:
    """The Task called ``task`` if the hand can do it, else a ValueError listing those it can."""
    if task not in TASKS or TASKS[task].kind not in SUPPORTED_KINDS:
        raise ValueError(f"human demonstrator: unsupported task {task!r}; "
                         f"supported tasks: {', '.join(supported_tasks())}")
    return TASKS[task]


# ------------------------------------------------------------------ scene geometry
def _extent(model, data, body: str) -> tuple[float, float]:
    """How far the geoms of ``body`` reach (below, above) its origin along world z (m)."""
    bid = model.body(body).id
    lo, hi = [], []
    for g in np.flatnonzero(model.geom_bodyid == bid):
        R = data.geom_xmat[g].reshape(3, 3)
        centre = data.geom_xpos[g][2] + R[2] @ model.geom_aabb[g, :3]
        half = np.abs(R[2]) @ model.geom_aabb[g, 3:]  # half height of the rotated box around the geom
        lo.append(centre - half)
        hi.append(centre + half)
    z = data.xpos[bid][2]
    return float(z - min(lo)), float(max(hi) - z)


def _surface_z(model, data, target: str, xy, exclude: str) -> float:
    """Height of the first surface of ``target`` (plate, basket floor, cube top...) below its top at ``xy``."""
    top = data.xpos[model.body(target).id][2] + _extent(model, data, target)[1] + 0.001
    geomid = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(model, data, np.array([xy[0], xy[1], top]), np.array([0.0, 0.0, -1.0]),
                         None, 1, model.body(exclude).id, geomid)
    if dist < 0:
        raise RuntimeError(f"human demonstrator: found no surface under {target!r} at {np.round(xy, 3)}")
    return float(top - dist)


def _hand_points(model, hand: str, curl) -> dict:
    """Fingertip sites and the press pad, in the hand frame, for finger closure ``curl``."""
    d = mujoco.MjData(model)
    m = hand_lib.mocap_index(model, hand)
    d.mocap_pos[m], d.mocap_quat[m] = 0.0, [1.0, 0, 0, 0]
    hand_lib.set_fingers(model, d, hand, curl)
    mujoco.mj_kinematics(model, d)
    tips = np.array([d.site_xpos[model.site(f"{hand}_{f}_tip").id] for f in hand_lib.FINGERS])  # (5, 3)
    pad = model.geom(f"{hand}_press_pad").id
    return {"tips": tips, "pad": d.geom_xpos[pad].copy(), "pad_radius": float(model.geom_size[pad, 0])}


def _approach_yaw(world, p, rng, cfg: HumanConfig) -> float:
    """World yaw of the direction the person's arm comes from (object -> shoulder).

    At right angles to the robot's reach (base -> object), on the side away
    from the camera, give or take ``sector_half``.
    """
    to_robot = world.T_world_base[:2, 3] - p[:2]
    to_cam = world.T_world_cam[:2, 3] - p[:2]
    a = np.arctan2(to_robot[1], to_robot[0])
    sides = [a + np.pi / 2, a - np.pi / 2]
    side = min(sides, key=lambda s: np.dot([np.cos(s), np.sin(s)], to_cam))
    return float(side + rng.uniform(-cfg.sector_half, cfg.sector_half))


# ------------------------------------------------------------------ plans
def plan_path(world, task: Task, rng: np.random.Generator, cfg: HumanConfig = HumanConfig(),
              hand: str = "hand") -> HumanPath:
    """The hand's whole path for ``task`` in ``world`` (drawn from ``rng``)."""
    p_obj = world.body_pose(task.obj)[0]
    pace = rng.uniform(*cfg.speed_range)
    come_from = _approach_yaw(world, p_obj, rng, cfg)
    shoulder = p_obj[:2] + cfg.reach_from * np.array([np.cos(come_from), np.sin(come_from)])
    roll = rng.uniform(-cfg.roll_range, cfg.roll_range)
    rest = Waypoint(np.array([*shoulder, cfg.rest_height]), quat_ypr(come_from + np.pi, 0.25, roll), OPEN, 0.0)
    build = PathBuilder(rng, cfg, pace, rest)
    if task.kind == "push_button":
        _plan_press(world, task, build, rng, cfg, hand, shoulder, roll)
    else:
        _plan_pick_place(world, task, build, rng, cfg, hand, shoulder, roll)
    away = 0.5 * (build.last.pos + rest.pos) + np.append(rng.normal(0, 0.02, 2), 0.0)
    build.move(away, rest.quat, OPEN)  # withdraw, half way back to where it came from
    build.fit(cfg.max_seconds - cfg.settle)
    return HumanPath(build.waypoints, Tremor(rng, cfg.jitter_pos, cfg.jitter_band),
                     Tremor(rng, cfg.jitter_rot, cfg.jitter_band))


def _heading(shoulder, xy, rng) -> float:
    """Yaw of the fingers reaching from the shoulder to ``xy``, +- 0.15 rad."""
    d = np.asarray(xy[:2]) - shoulder
    return float(np.arctan2(d[1], d[0]) + rng.uniform(-0.15, 0.15))


def _face_aligned(heading: float, obj_quat) -> float:
    """The heading nearest ``heading`` that squares the pinch with the object's faces (its yaw + k 90 deg)."""
    w, x, y, z = obj_quat
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(yaw + np.pi / 2 * np.round((heading - yaw) / (np.pi / 2)))


def _plan_pick_place(world, task, build, rng, cfg, hand, shoulder, roll) -> None:
    """Reach over the object, descend, close the fingers, lift, carry, lower, open, lift."""
    model, data = world.model, world.data
    p_obj = world.body_pose(task.obj)[0]
    below = _extent(model, data, task.obj)[0]
    pitch = rng.uniform(*cfg.grasp_pitch)
    grip = np.full(5, cfg.grasp_curl)
    tips = _hand_points(model, hand, grip)["tips"]  # (5, 3) index, middle, ring, little, thumb
    centre = 0.5 * (tips[4] + tips[:2].mean(0))  # pinch centre, thumb vs index+middle, hand frame
    q_grasp = quat_ypr(_face_aligned(_heading(shoulder, p_obj, rng), world.body_pose(task.obj)[1]), pitch, roll)
    p_grasp = p_obj - rotate(q_grasp, centre)
    back = rotate(q_grasp, [-1.0, 0, 0]) * 0.04  # come in from above and a little behind
    build.move(p_grasp + back + [0, 0, cfg.hover], q_grasp, OPEN)
    build.move(p_grasp, q_grasp, OPEN, slow=1.3)
    build.still(cfg.finger_time, grip, event="grasp")
    build.still(cfg.hold_time)  # >= one control step: the grasp fires while the hand is still
    lift = cfg.carry_height - (p_obj[2] - below)
    build.move(p_grasp + [0, 0, lift], q_grasp)
    c = world.body_pose(task.target)[0][:2] + rng.normal(0, cfg.place_noise, 2)
    z = _surface_z(model, data, task.target, c, exclude=task.obj) + below + cfg.clearance
    q_place = quat_ypr(_heading(shoulder, c, rng), pitch, roll)
    p_place = np.array([*c, z]) - rotate(q_place, centre)
    build.move(p_place + [0, 0, cfg.carry_height - (z - below)], q_place)
    build.move(p_place, q_place, slow=1.3, event="release")
    build.still(cfg.finger_time, OPEN)  # >= one control step: the release fires while the hand is still
    build.move(p_place + back + [0, 0, cfg.hover], q_place)


def _plan_press(world, task, build, rng, cfg, hand, shoulder, roll) -> None:
    """Point, reach over the button, press the cap down past its travel, hold, release."""
    model, data = world.model, world.data
    cap, travel = _button_cap(model, task.obj)
    p_cap = data.xpos[model.body(cap).id]
    cap_top = p_cap[2] + _extent(model, data, cap)[1]
    pts = _hand_points(model, hand, POINT)
    q = quat_ypr(_heading(shoulder, p_cap, rng), rng.uniform(*cfg.press_pitch), roll)
    xy = p_cap[:2] + rng.normal(0, 0.003, 2)

    def palm_for(pad_bottom_z):  # palm position putting the pad's lowest point at (xy, z)
        return np.array([*xy, pad_bottom_z + pts["pad_radius"]]) - rotate(q, pts["pad"])

    build.move(palm_for(cap_top + cfg.hover), q, POINT)
    build.move(palm_for(cap_top + 0.004), q, slow=1.2)
    build.move(palm_for(cap_top - travel - cfg.press_extra), q, slow=1.5)
    build.still(cfg.hold_time + rng.uniform(0, 0.2))
    build.move(palm_for(cap_top + cfg.hover), q)


def _button_cap(model, button: str) -> tuple[str, float]:
    """(body name, full travel in m) of the sliding part under ``button``."""
    bid = model.body(button).id
    for j in range(model.njnt):
        body = model.jnt_bodyid[j]
        if model.body_parentid[body] == bid and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            return model.body(body).name, float(np.ptp(model.jnt_range[j]))
    raise RuntimeError(f"human demonstrator: {button!r} has no sliding cap to press")


# ------------------------------------------------------------------ the demonstrator
class HumanDemonstrator:
    """A person doing ``task`` in a human world, one 5 Hz control step at a time::

        demo = HumanDemonstrator(world, "red_cube_on_plate", np.random.default_rng(seed))
        while not demo.done(world, world.t):
            demo.act(world, world.t)   # pose the hand (and a carried object)
            world.step()               # physics for one control period

    ``t`` is the control step index (time = t / CONTROL_HZ). The path is
    planned once, here, from the scene as it is; the same ``rng`` state gives
    the same path.
    """

    def __init__(self, world, task: str, rng: np.random.Generator, cfg: HumanConfig = HumanConfig(),
                 hand: str = "hand"):
        self.task = check_task(task)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator (np.random.default_rng(seed)), "
                            f"got {type(rng).__name__}")
        if hand not in world.embodiment_bodies:
            raise ValueError(f"world has no hand {hand!r}: build it with embodiment='human'")
        if self.task.kind != "push_button":
            joint = world.model.body_jntadr[world.model.body(self.task.obj).id]
            if joint < 0 or world.model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
                raise ValueError(f"human demonstrator: cannot carry {self.task.obj!r}, it has no free joint")
        self.cfg, self.hand = cfg, hand
        self._mocap = hand_lib.mocap_index(world.model, hand)
        hand_lib.set_press_contact(world.model, hand, self.task.kind == "push_button")
        self.path = plan_path(world, self.task, rng, cfg, hand)
        self.elevation = rng.uniform(*cfg.arm_elevation)
        self._pending = self.path.events()  # (time, event) not fired yet, in time order
        self._carry = None  # (body id, qpos address, dof address, position, quat in the hand frame)
        self._pose_hand(world, 0.0)
        mujoco.mj_forward(world.model, world.data)

    def act(self, world, t: int) -> None:
        """Pose the hand for control step ``t``; grasp/release when the path says so."""
        time = t / CONTROL_HZ
        pos, quat = self._pose_hand(world, time)
        while self._pending and self._pending[0][0] <= time + 1e-9:
            event = self._pending.pop(0)[1]
            if event == "grasp":
                self._attach(world, pos, quat)
            else:
                self._release(world)
        if self._carry is not None:
            self._hold(world, pos, quat)

    @property
    def n_steps(self) -> int:
        """Control steps until ``done`` (a recorder's ``max_steps`` must be at least this)."""
        return int(np.ceil((self.path.duration + self.cfg.settle) * CONTROL_HZ - 1e-6))

    def done(self, world, t: int) -> bool:
        """True once the path is over and things had ``settle`` seconds to come to rest."""
        return t >= self.n_steps

    def _pose_hand(self, world, time: float):
        pos, quat, curl = self.path.pose(time)
        world.data.mocap_pos[self._mocap], world.data.mocap_quat[self._mocap] = pos, quat
        hand_lib.set_fingers(world.model, world.data, self.hand, curl)
        hand_lib.set_wrist(world.model, world.data, self.hand, quat, self.elevation)
        return pos, quat

    def _attach(self, world, pos, quat) -> None:
        """Hold the task's object where it is now, relative to the palm."""
        model, data = world.model, world.data
        bid = model.body(self.task.obj).id
        joint = model.body_jntadr[bid]
        inv = np.array([quat[0], *-np.asarray(quat[1:])])  # the inverse of a unit quaternion
        rel_p = rotate(inv, data.xpos[bid] - pos)
        self._carry = (bid, model.jnt_qposadr[joint], model.jnt_dofadr[joint], rel_p,
                       quat_mul(inv, data.xquat[bid]))

    def _hold(self, world, pos, quat) -> None:
        """Carried object: pose follows the palm, velocity zero, gravity cancelled."""
        bid, qadr, vadr, rel_p, rel_q = self._carry
        data = world.data
        data.qpos[qadr:qadr + 3] = pos + rotate(quat, rel_p)
        data.qpos[qadr + 3:qadr + 7] = quat_mul(quat, rel_q)
        data.qvel[vadr:vadr + 6] = 0.0
        data.xfrc_applied[bid] = [0, 0, -world.model.opt.gravity[2] * world.model.body_subtreemass[bid], 0, 0, 0]

    def _release(self, world) -> None:
        if self._carry is None:
            return
        bid, _, vadr, _, _ = self._carry
        world.data.xfrc_applied[bid] = 0.0
        world.data.qvel[vadr:vadr + 6] = 0.0
        self._carry = None


# ------------------------------------------------------------------ measuring it
def success_rates(tasks, seeds, max_steps: int = 60) -> dict:
    """Human success per task over ``seeds`` (no rendering; rng seeded ``seed + 7`` as in
    ``generate.py``): task -> (successes, runs, failed seeds, (min, median, max) steps)."""
    from .record import rollout
    from .world import build_world

    out = {}
    for name in tasks:
        fails, steps = [], []
        for seed in seeds:
            world = build_world(seed, name, embodiment="human", image_size=(16, 16))
            demo = HumanDemonstrator(world, name, np.random.default_rng(seed + 7))
            if not rollout(world, demo, max_steps):
                fails.append(int(seed))
            steps.append(world.t)
        out[name] = (len(seeds) - len(fails), len(seeds), fails,
                     (min(steps), int(np.median(steps)), max(steps)))
    return out


def main(argv=None) -> int:
    """``python -m minimotovla.sim.human [--seeds N] [--start S] [--tasks a,b]``: measure the hand."""
    import argparse

    from .tasks import tasks_for

    p = argparse.ArgumentParser(prog="python -m minimotovla.sim.human", description=main.__doc__)
    p.add_argument("--seeds", type=int, default=50, help="episodes per task")
    p.add_argument("--start", type=int, default=500_000, help="first seed (default: outside every dataset)")
    p.add_argument("--tasks", default=",".join(tasks_for("human")), help="comma-separated task names")
    args = p.parse_args(argv)
    rates = success_rates(args.tasks.split(","), range(args.start, args.start + args.seeds))
    for name, (ok, n, fails, (lo, mid, hi)) in rates.items():
        print(f"{name:22s} {ok:3d}/{n:3d} = {100 * ok / n:5.1f}%  steps {lo}-{hi} (median {mid})  "
              f"failed seeds: {fails[:10]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
