"""The scripted robot expert: waypoints, followed closed-loop with delta-EE actions.

Agent protocol (shared with ``human.HumanDemonstrator``): ``act(world, t)``
is called once per control step, ``done(world, t)`` says when to stop. The
robot expert's ``act`` returns the 7-vector action (dx, dy, dz, droll,
dpitch, dyaw, gripper) that the recorder executes with ``world.step``.

Waypoints (pinch pose in the base frame, gripper closedness), per task kind:

- pick_place / stack: above the object -> descend -> close -> lift ->
  carry above the target -> lower -> open -> retreat up;
- knock_over: gripper closed, to the side of the can -> lower to push height
  -> sweep through the can sideways -> lift;
- push_button: gripper closed, above the cap -> press down -> back up;
- press_twice: the same, half way up in between, pressed again;
- turn: grasp the cube as for a pick -> lift it a little -> turn the wrist
  an eighth of a turn (either way) -> set it down -> open -> retreat up;
- slide: gripper closed, its broad side to the cube, lowered on the robot's
  side of the cube -> pushed along the table away from the robot -> lifted;
- wipe: gripper closed, lowered onto one side of the towel -> rubbed across
  it and back, three strokes -> lifted.

At each step the action moves towards the current waypoint by at most the
episode's speed (drawn per episode: about 3-4.5 cm per step, slower near
contact), levels the gripper (roll = pitch = 0), turns the yaw, and adds
small Gaussian noise; a waypoint is passed once the pinch is within its
tolerance and, for grasp/release waypoints, the gripper has had its steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .arm import FINGERTIP, finger_to_gripper
from .ik import MAX_DELTA_ROT, wrap_angle
from .scene import BUTTON_TRAVEL, CAN_HALF_HEIGHT, CUBE_HALF, OBJECTS

CARRY_Z = 0.14  # pinch height while carrying (m above the table): clears every object
HOVER = 0.08  # pre-grasp height above the grasp pose (m)
OPEN_FINGER_REACH = 0.05  # open fingers' outer faces, from the pinch axis (m)
PAD_THICKNESS = 0.012  # finger pad thickness (m), see arm.py
PRESS_EXTRA = 0.003  # the press aims this far below the cap's full travel (m): it stays bottomed out
TURN_ANGLE = np.pi / 4  # how far a turned cube is turned (rad): an eighth of a turn, the most a cube can show
TURN_LIFT = 0.015  # how high a cube is lifted to be turned (m): clear of the table's friction, far below a carry
PUSH_HEIGHT = 0.012  # fingertips' height above the table while sliding a cube (below its centre: no tipping)
PUSH_GAP = 0.065  # start of a slide: pinch this far behind the cube's centre (m)
PUSH_TRAVEL = 0.15  # pinch travel of a slide (the cube moves about this minus the gap, plus its half size)
WIPE_STROKE = 0.09  # length of one wiping stroke across the towel (m)
WIPE_DEPTH = 0.003  # fingertips this far into the towel's top while wiping (m): light contact


@dataclass
class Waypoint:
    """A pinch target in the base frame."""

    pos: np.ndarray  # (3,) m
    yaw: float  # rad
    gripper: float  # closedness in [0, 1]
    tol: float = 0.01  # position tolerance to pass it (m)
    hold: int = 0  # extra control steps to stay once reached (grasp / release)
    slow: bool = False  # move at reduced speed (near contact)
    carry: str | None = None  # body held in the gripper: aim so that *it* (not the pinch) reaches pos in xy


@dataclass
class ExpertConfig:
    """Randomisation of the scripted expert."""

    speed: tuple = (0.03, 0.045)  # per-episode max translation per step (m)
    slow_factor: float = 0.6  # speed multiplier on slow (contact) segments
    noise: float = 0.0015  # std of Gaussian noise on the translation (m)
    waypoint_noise: float = 0.002  # std of noise on grasp/place waypoint positions (m)
    max_opening: float = 0.35  # largest decrease of gripper closedness per step


class RobotExpert:
    """Scripted WidowX expert for one task in one world."""

    def __init__(self, world, task, rng: np.random.Generator, cfg: ExpertConfig = ExpertConfig()):
        if not world.is_robot:
            raise ValueError("RobotExpert needs a robot world (embodiment='robot')")
        self.task, self.rng, self.cfg = task, rng, cfg
        self.speed = rng.uniform(*cfg.speed)
        self.waypoints = self._plan(world)
        self.i, self.held = 0, 0

    # ------------------------------------------------------------ planning
    def _base(self, world, body: str) -> np.ndarray:
        return world.body_pose(body)[0] - world.T_world_base[:3, 3]

    def _noisy(self, p) -> np.ndarray:
        return np.asarray(p, float) + self.rng.normal(0, self.cfg.waypoint_noise, 3) * [1, 1, 0.3]

    def _plan(self, world) -> list[Waypoint]:
        kind = self.task.kind
        if kind in ("pick_place", "stack"):
            return self._plan_pick_place(world)
        if kind == "knock_over":
            return self._plan_knock_over(world)
        if kind in ("push_button", "press_twice"):
            return self._plan_push_button(world)
        if kind == "slide":
            return self._plan_slide(world)
        if kind == "wipe":
            return self._plan_wipe(world)
        if kind == "turn":
            return self._plan_turn(world)
        raise ValueError(f"RobotExpert: no plan for task kind {kind!r}")

    def _grasp_yaw(self, world, body: str) -> float:
        """Cube yaw folded into [-pi/4, pi/4) (a cube looks the same every 90 degrees),
        or that plus 90 degrees if the open fingers then keep further from other objects."""
        w, x, y, z = world.body_pose(body)[1]
        yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        yaw = float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)
        alt = yaw + (np.pi / 2 if yaw < 0 else -np.pi / 2)
        return max((yaw, alt), key=lambda a: self._finger_clearance(world, body, a))

    def _finger_clearance(self, world, body: str, yaw: float) -> float:
        """Smallest gap between the open fingers around ``body`` and any other object (m)."""
        c = world.body_pose(body)[0][:2]
        closing = np.array([-np.sin(yaw), np.cos(yaw)])  # the fingers slide along the pinch y axis
        fingers = [c + s * OPEN_FINGER_REACH * closing for s in (-1, 1)]
        gaps = [np.linalg.norm(f - world.body_pose(o)[0][:2]) - OBJECTS[o].radius
                for o in world.objects if o != body for f in fingers]
        return min(gaps, default=1.0)

    def _release_closedness(self) -> float:
        """How far to open when releasing: fully, unless the open fingers would not
        fit inside the target (the cup), then just enough to let the cube go."""
        inner = OBJECTS[self.task.target].inner if self.task.kind == "pick_place" else 1.0
        finger = (2 * 0.9 * inner - 2 * PAD_THICKNESS) / 2  # left finger position whose pads fit inside
        return finger_to_gripper(max(finger, CUBE_HALF + 0.003))

    @staticmethod
    def _grasp_waypoints(grasp, yaw: float) -> list[Waypoint]:
        """Open above ``grasp`` -> descend to it -> close (a pick's first moves)."""
        return [Waypoint(np.array([*grasp[:2], grasp[2] + HOVER]), yaw, 0.0, tol=0.012),
                Waypoint(grasp, yaw, 0.0, tol=0.005, slow=True),
                Waypoint(grasp, yaw, 1.0, tol=0.01, hold=2)]

    def _plan_pick_place(self, world) -> list[Waypoint]:
        obj, tgt = self._base(world, self.task.obj), self._base(world, self.task.target)
        yaw = self._grasp_yaw(world, self.task.obj)
        if self.task.kind == "stack":
            place_z = tgt[2] + 2 * CUBE_HALF + 0.006
        else:
            place_z = OBJECTS[self.task.target].height + CUBE_HALF + 0.012
        release = self._release_closedness()
        grasp = self._noisy([obj[0], obj[1], obj[2] + 0.002])
        place = self._noisy([tgt[0], tgt[1], place_z])
        return [
            *self._grasp_waypoints(grasp, yaw),
            Waypoint(np.array([*grasp[:2], CARRY_Z]), yaw, 1.0, tol=0.015),
            Waypoint(np.array([*place[:2], CARRY_Z]), yaw, 1.0, tol=0.006, carry=self.task.obj),
            Waypoint(place, yaw, 1.0, tol=0.005, slow=True, carry=self.task.obj),
            Waypoint(place, yaw, release, tol=0.01, hold=2),
            Waypoint(np.array([*place[:2], place[2] + 0.06]), yaw, release, tol=0.015),
        ]

    def _plan_knock_over(self, world) -> list[Waypoint]:
        can = self._base(world, "can")
        radial = can[:2] / np.linalg.norm(can[:2])
        side = np.array([-radial[1], radial[0]]) * (1 if can[1] < 0 else -1)  # sweep towards y = 0
        z = 1.5 * CAN_HALF_HEIGHT + FINGERTIP  # fingertips at 3/4 of the can's height
        start, end = can[:2] - 0.075 * side, can[:2] + 0.07 * side
        yaw = float(np.arctan2(side[1], side[0]))  # fingers' broad side faces the sweep
        yaw = float(wrap_angle(yaw + np.pi / 2))
        yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)
        return [
            Waypoint(np.array([*start, CARRY_Z]), yaw, 1.0, tol=0.015),
            Waypoint(np.array([*start, z]), yaw, 1.0, tol=0.008, slow=True),
            Waypoint(np.array([*end, z]), yaw, 1.0, tol=0.012),
            Waypoint(np.array([*end, CARRY_Z]), yaw, 1.0, tol=0.015),
        ]

    def _plan_push_button(self, world) -> list[Waypoint]:
        cap = self._base(world, "button")
        top = OBJECTS["button"].height
        press = np.array([cap[0], cap[1], top - BUTTON_TRAVEL - PRESS_EXTRA + FINGERTIP])  # past the full travel
        yaw = self._grasp_yaw(world, "button")
        down = [Waypoint(press, yaw, 1.0, tol=0.007, slow=True, hold=1)]
        if self.task.kind == "press_twice":  # up until the cap is free, down again
            down += [Waypoint(press + [0, 0, 0.03], yaw, 1.0, tol=0.006), *down]
        return [Waypoint(press + [0, 0, HOVER], yaw, 1.0, tol=0.012), *down,
                Waypoint(press + [0, 0, HOVER], yaw, 1.0, tol=0.015)]

    @staticmethod
    def _broadside_yaw(direction) -> float:
        """Gripper yaw whose closed fingers' broad side faces a motion along ``direction`` (xy)."""
        yaw = float(wrap_angle(np.arctan2(direction[1], direction[0]) + np.pi / 2))
        return float((yaw + np.pi / 2) % np.pi - np.pi / 2)

    def _plan_slide(self, world) -> list[Waypoint]:
        cube = self._base(world, self.task.obj)
        away = cube[:2] / np.linalg.norm(cube[:2])  # the base frame's origin is the robot base
        z = PUSH_HEIGHT + FINGERTIP
        start, end = cube[:2] - PUSH_GAP * away, cube[:2] + (PUSH_TRAVEL - PUSH_GAP) * away
        yaw = self._broadside_yaw(away)
        return [
            Waypoint(np.array([*start, CARRY_Z]), yaw, 1.0, tol=0.015),
            Waypoint(np.array([*start, z]), yaw, 1.0, tol=0.006, slow=True),
            Waypoint(np.array([*end, z]), yaw, 1.0, tol=0.01, slow=True),
            Waypoint(np.array([*end, CARRY_Z]), yaw, 1.0, tol=0.015),
        ]

    def _plan_wipe(self, world) -> list[Waypoint]:
        towel = self._base(world, self.task.obj)
        across = np.array([-towel[1], towel[0]]) / np.linalg.norm(towel[:2])  # at right angles to the reach
        z = OBJECTS[self.task.obj].height - WIPE_DEPTH + FINGERTIP
        a, b = towel[:2] - 0.5 * WIPE_STROKE * across, towel[:2] + 0.5 * WIPE_STROKE * across
        yaw = self._broadside_yaw(across)
        rub = [Waypoint(np.array([*p, z]), yaw, 1.0, tol=0.012, slow=True) for p in (b, a, b)]
        return [Waypoint(np.array([*a, CARRY_Z]), yaw, 1.0, tol=0.015),
                Waypoint(np.array([*a, z]), yaw, 1.0, tol=0.006, slow=True), *rub,
                Waypoint(np.array([*b, CARRY_Z]), yaw, 1.0, tol=0.015)]

    def _plan_turn(self, world) -> list[Waypoint]:
        obj = self._base(world, self.task.obj)
        yaw = self._grasp_yaw(world, self.task.obj)
        grasp = self._noisy([obj[0], obj[1], obj[2] + 0.002])
        up, down = grasp + [0, 0, TURN_LIFT], grasp + [0, 0, 0.004]
        turned = yaw + self.rng.choice([-1.0, 1.0]) * TURN_ANGLE
        release = self._release_closedness()
        return [
            *self._grasp_waypoints(grasp, yaw),
            Waypoint(up, yaw, 1.0, tol=0.006, slow=True),
            Waypoint(up, turned, 1.0, tol=0.006, hold=2),
            Waypoint(down, turned, 1.0, tol=0.006, slow=True),
            Waypoint(down, turned, release, tol=0.01, hold=2),
            Waypoint(down + [0, 0, 0.06], turned, release, tol=0.015),
        ]

    # ------------------------------------------------------------ acting
    def act(self, world, t: int) -> np.ndarray:
        """The next action (7,) towards the current waypoint."""
        q = world.ee_pose()
        wp = self._current(q, world)
        step = self.speed * (self.cfg.slow_factor if wp.slow else 1.0)
        d = self._aim(wp, world) - q[:3]
        d = d * min(1.0, step / (np.linalg.norm(d) + 1e-9)) + self.rng.normal(0, self.cfg.noise, 3)
        rot = np.clip([-q[3], -q[4], wrap_angle(wp.yaw - q[5])], -MAX_DELTA_ROT, MAX_DELTA_ROT)
        g = max(wp.gripper, q[6] - self.cfg.max_opening)  # open gently: a snapping finger can flick the cube
        return np.concatenate([d, rot, [g]])

    def _aim(self, wp: Waypoint, world) -> np.ndarray:
        """Pinch target for ``wp``: shifted by the carried object's offset from the pinch."""
        if wp.carry is None:
            return wp.pos
        offset = world.ee_pose()[:2] - (world.body_pose(wp.carry)[0][:2] - world.T_world_base[:2, 3])
        return wp.pos + np.array([*offset, 0.0])

    def _current(self, q, world) -> Waypoint:
        """Advance past reached waypoints (after their hold steps); return the active one."""
        while self.i < len(self.waypoints) - 1:
            wp = self.waypoints[self.i]
            if np.linalg.norm(self._aim(wp, world) - q[:3]) > wp.tol:
                break
            if self.held < wp.hold:
                self.held += 1
                break
            self.i, self.held = self.i + 1, 0
        return self.waypoints[self.i]

    def done(self, world, t: int) -> bool:
        """True once the last waypoint is reached."""
        last = self.waypoints[-1]
        return self.i == len(self.waypoints) - 1 and np.linalg.norm(last.pos - world.ee_pose()[:3]) < last.tol


def success_rates(tasks, seeds, max_steps: int = 60) -> dict:
    """Expert success rate per task over ``seeds`` (no rendering): task -> (successes, runs, failed seeds)."""
    from .record import rollout
    from .tasks import get_task
    from .world import build_world

    out = {}
    for name in tasks:
        fails = []
        for seed in seeds:
            world = build_world(seed, name, image_size=(16, 16))
            if not rollout(world, RobotExpert(world, get_task(name), np.random.default_rng(seed + 7)), max_steps):
                fails.append(int(seed))
        out[name] = (len(seeds) - len(fails), len(seeds), fails)
    return out


def main(argv=None) -> int:
    """``python -m minimotovla.sim.expert [--seeds N] [--start S] [--tasks a,b]``: measure the expert."""
    import argparse

    from .tasks import TASKS

    p = argparse.ArgumentParser(prog="python -m minimotovla.sim.expert", description=main.__doc__)
    p.add_argument("--seeds", type=int, default=50, help="episodes per task")
    p.add_argument("--start", type=int, default=500_000, help="first seed (default: outside every dataset)")
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names")
    args = p.parse_args(argv)
    rates = success_rates(args.tasks.split(","), range(args.start, args.start + args.seeds))
    for name, (ok, n, fails) in rates.items():
        print(f"{name:22s} {ok:3d}/{n:3d} = {100 * ok / n:5.1f}%  failed seeds: {fails[:10]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
