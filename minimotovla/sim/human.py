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

Tasks: the four in-domain pick-and-place tasks; ``push_button`` (reach,
point, press the spring-loaded cap down past its travel through a real contact
of the index fingertip, release), ``press_button_twice`` (the same, up, and
again); ``turn_blue_cube`` (grasped as for a pick, lifted a little, turned
with the hand about the vertical, set down where it was); ``slide_red_cube_away`` (the index fingertip set against the cube's side
nearest the robot, then pushed along the table away from it: the cube follows
the fingertip kinematically, on the table, turning with nothing). An episode takes at most ``max_seconds``
(52 control steps); ``python -m minimotovla.sim.human`` measures the success
rate per task.
"""
from __future__ import annotations

import mujoco
import numpy as np

from . import hand as hand_lib
from .human_path import quat_mul, rotate
from .human_plans import BUTTON_KINDS, OPEN, POINT, HumanConfig, plan_path  # noqa: F401  (the hand's API)
from .tasks import TASKS, Task
from .world import CONTROL_HZ

SUPPORTED_KINDS = ("pick_place", "stack", *BUTTON_KINDS, "slide", "turn")  # task kinds (tasks.py) a hand can demonstrate


def supported_tasks() -> list[str]:
    """Names of the tasks of ``TASKS`` the hand can demonstrate (kind in SUPPORTED_KINDS)."""
    return [name for name, t in TASKS.items() if t.kind in SUPPORTED_KINDS]


def check_task(task: str) -> Task:
    """The Task called ``task`` if the hand can do it, else a ValueError listing those it can."""
    if task not in TASKS or TASKS[task].kind not in SUPPORTED_KINDS:
        raise ValueError(f"human demonstrator: unsupported task {task!r}; "
                         f"supported tasks: {', '.join(supported_tasks())}")
    return TASKS[task]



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
        if self.task.kind not in BUTTON_KINDS:
            joint = world.model.body_jntadr[world.model.body(self.task.obj).id]
            if joint < 0 or world.model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
                raise ValueError(f"human demonstrator: cannot carry {self.task.obj!r}, it has no free joint")
        self.cfg, self.hand = cfg, hand
        self._mocap = hand_lib.mocap_index(world.model, hand)
        hand_lib.set_press_contact(world.model, hand, self.task.kind in BUTTON_KINDS)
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
        self._slide_offset = data.xpos[bid][:2] - pos[:2]  # a slid object keeps this offset from the palm (xy)
        self._carry = (bid, model.jnt_qposadr[joint], model.jnt_dofadr[joint], rel_p,
                       quat_mul(inv, data.xquat[bid]))

    def _hold(self, world, pos, quat) -> None:
        """Carried object: pose follows the palm, velocity zero, gravity cancelled. A slid one
        keeps its height and turn and follows the palm's horizontal moves only."""
        bid, qadr, vadr, rel_p, rel_q = self._carry
        data = world.data
        if self.task.kind == "slide":
            data.qpos[qadr:qadr + 2] = pos[:2] + self._slide_offset
        else:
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
