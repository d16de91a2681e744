"""The task table: every task is one ``Task`` entry in ``TASKS``.

Each entry says what a demonstrator (robot expert or human hand) needs:

- ``kind``: ``pick_place`` (move ``obj`` onto/into ``target``), ``stack``
  (the same with a cube as target), ``push_button`` (press ``obj``, the
  button, down), ``knock_over`` (push ``obj``, the can, over), and the motions
  no labeled task contains: ``slide`` (push ``obj`` along the table, away from
  the robot, without lifting it), ``press_twice`` (press the button, let it
  up, press again), ``turn`` (grasp a cube, turn it an eighth of a turn in
  place, put it back down) and ``wipe`` (rub the closed gripper back and forth over ``obj``, the towel).
- ``obj``: body to move / press / knock (``world.objects`` keys are body names).
- ``target``: body it must end on or in (``None`` for push_button / knock_over).
- ``success(world) -> bool``: the SIMPLER-style check, on the final state.
- ``datasets``: which generated datasets contain demonstrations of it:
  ``labeled`` (robot, with actions), ``unlabeled`` (robot video, no actions),
  ``human`` (hand video). ``red_cube_in_cup`` is in none: evaluation only.

Success checks (SIMPLER's spirit: position inside the target's footprint and
a height window at the end, and the gripper/hand has let go):

- on/in: the object's centre is inside the target's inner footprint (a disc
  for plate and cup, a square for basket and towel, in the target's own
  frame), its height above the target's support surface is within
  ``[half - 0.01, half + 0.02]`` m (``half`` = the cube's half size), and it
  touches no embodiment body.
- stack: the red cube's centre is within 2 cm (xy) of the yellow cube's and
  3.5-5 cm above it, released.
- push_button: the button's travel went past ``PRESS_THRESHOLD`` (half its
  travel) at some control step (``world.button_travel_max``).
- knock_over: the can's axis is tilted more than 60 degrees from vertical.
- slide: the cube's centre moved at least ``SLIDE_DIST`` away from the robot
  base (along the base-to-cube direction at the start), it never rose more
  than ``MAX_RISE`` above its start height (a pick lifts it), released.
- press_twice: two presses (``history.py``: down past half the travel, back
  up above a quarter of it, down again).
- turn: the cube's yaw changed by at least ``TURN_MIN`` (folded to a
  quarter turn: a cube looks the same every 90 degrees), it is still upright
  and within ``TURN_STAY`` of where it started, resting on the table, released.
- wipe: the pinch travelled ``WIPE_DIST`` over the towel while touching it.

The last four read ``world.history`` (``history.py``), the record of what the
episode did so far; the others read the state at the moment they are checked.

Adding a task is one entry, e.g.
``Task("green_cube_on_plate", "put the green cube on the plate", "pick_place", "green_cube", "plate",
on_target("green_cube", "plate", "disc"), ())``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .history import PRESS
from .scene import BASE_POS, CUBE_HALF, OBJECTS

KINDS = ("pick_place", "stack", "push_button", "knock_over", "slide", "press_twice", "turn", "wipe")
DATASETS = ("labeled", "unlabeled", "human")
PRESS_THRESHOLD = PRESS  # m of button travel that counts as a press (half its travel)
SLIDE_DIST = 0.06  # m the slid cube must move away from the robot
MAX_RISE = 0.01  # m a slid cube may rise above its start height (a grasp-and-lift goes higher)
TURN_MIN = np.radians(25.0)  # yaw change that counts as turned (the demonstrators turn 45 degrees, the most there is)
TURN_STAY = 0.03  # m a turned cube may move (xy) from where it started (a pick-and-place carries it further)
WIPE_DIST = 0.15  # m of pinch travel over the towel while touching it
TILT_THRESHOLD = np.radians(60.0)  # can tilt that counts as knocked over
Z_WINDOW = (-0.01, 0.02)  # allowed height of the object's centre above "resting on the support" (m)


@dataclass(frozen=True)
class Task:
    """One task: instruction, what to move where, and how success is checked."""

    name: str  # identifier used everywhere (files, manifests, CLI)
    instruction: str  # the language instruction l
    kind: str  # one of KINDS
    obj: str  # body the demonstrator moves / presses / knocks over
    target: str | None  # body it must end on/in (None for every kind but pick_place / stack)
    success: Callable  # success(world) -> bool on the final state
    datasets: tuple  # which of DATASETS demonstrate it

    @property
    def objects(self) -> list[str]:
        """Bodies that must be on the table for this task."""
        return [self.obj] + ([self.target] if self.target else [])


def _yaw(quat) -> float:
    w, x, y, z = quat
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def released(world, obj: str) -> bool:
    """True if ``obj`` touches no embodiment body (the gripper/hand let go)."""
    return not world.in_contact(obj, world.embodiment_bodies)


def on_target(obj: str, target: str, shape: str) -> Callable:
    """Success check: ``obj`` rests inside ``target``'s footprint (``disc`` or ``square``)."""
    inner, support = OBJECTS[target].inner, OBJECTS[target].height

    def check(world) -> bool:
        p, _ = world.body_pose(obj)
        c, q = world.body_pose(target)
        yaw = _yaw(q)
        d = p[:2] - c[:2]
        local = np.array([np.cos(yaw) * d[0] + np.sin(yaw) * d[1], -np.sin(yaw) * d[0] + np.cos(yaw) * d[1]])
        inside = np.hypot(*local) < inner if shape == "disc" else bool(np.all(np.abs(local) < inner))
        dz = p[2] - (c[2] + support + CUBE_HALF)
        return bool(inside and Z_WINDOW[0] <= dz <= Z_WINDOW[1] and released(world, obj))

    check.__doc__ = f"{obj} inside the {shape} footprint of {target}, resting on it, released"
    return check


def stacked(top: str, bottom: str) -> Callable:
    """Success check: ``top`` cube sits on ``bottom`` cube, released."""
    def check(world) -> bool:
        p, _ = world.body_pose(top)
        b, _ = world.body_pose(bottom)
        dz = p[2] - b[2]
        return bool(np.hypot(*(p[:2] - b[:2])) < CUBE_HALF and 0.035 <= dz <= 0.05 and released(world, top))

    check.__doc__ = f"{top} stacked on {bottom}, released"
    return check


def button_pressed(world) -> bool:
    """Success check: the button went down past PRESS_THRESHOLD during the episode."""
    return bool(world.history.travel_max > PRESS_THRESHOLD)


def can_tilt(world) -> float:
    """Angle (rad) between the can's axis and the vertical."""
    w, x, y, z = world.body_pose("can")[1]
    axis_z = 1 - 2 * (x * x + y * y)  # z-component of the can's rotated z axis
    return float(np.arccos(np.clip(axis_z, -1.0, 1.0)))


def knocked_over(world) -> bool:
    """Success check: the can is tilted more than 60 degrees."""
    return can_tilt(world) > TILT_THRESHOLD


def slid_away(obj: str) -> Callable:
    """Success check: ``obj`` slid SLIDE_DIST away from the robot, never lifted, released."""
    def check(world) -> bool:
        p0, p = world.history.start[obj], world.body_pose(obj)[0]
        away = (p0[:2] - BASE_POS[:2]) / np.linalg.norm(p0[:2] - BASE_POS[:2])  # base -> object at the start
        return bool((p - p0)[:2] @ away >= SLIDE_DIST and world.history.rise[obj] <= MAX_RISE
                    and released(world, obj))

    check.__doc__ = f"{obj} slid at least {SLIDE_DIST} m away from the robot, never lifted, released"
    return check


def pressed_twice(world) -> bool:
    """Success check: the button was pressed twice (released in between)."""
    return world.history.presses >= 2


def quarter_turn(angle: float) -> float:
    """``angle`` (rad) folded into [-pi/4, pi/4): a cube's yaw seen by someone who cannot tell its faces apart."""
    return float((angle + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def turned(obj: str) -> Callable:
    """Success check: ``obj`` turned TURN_MIN about the vertical, upright, in place, resting, released."""
    def check(world) -> bool:
        (p0, q0), (p, q) = (world.history.start[obj], world.history.start_quat[obj]), world.body_pose(obj)
        upright = 1 - 2 * (q[1] ** 2 + q[2] ** 2) > np.cos(np.radians(15.0))  # the cube's z axis near vertical
        return bool(abs(quarter_turn(_yaw(q) - _yaw(q0))) >= TURN_MIN and upright
                    and np.hypot(*(p - p0)[:2]) <= TURN_STAY and abs(p[2] - p0[2]) <= 0.005 and released(world, obj))

    check.__doc__ = f"{obj} turned at least {np.degrees(TURN_MIN):.0f} degrees in place, upright, released"
    return check


def wiped(world) -> bool:
    """Success check: the pinch rubbed WIPE_DIST over the towel while touching it."""
    return world.history.wiped >= WIPE_DIST


_IN_DOMAIN = ("labeled", "unlabeled", "human")
TASKS = {t.name: t for t in [
    Task("red_cube_on_plate", "put the red cube on the plate", "pick_place", "red_cube", "plate",
         on_target("red_cube", "plate", "disc"), _IN_DOMAIN),
    Task("green_cube_in_basket", "put the green cube in the basket", "pick_place", "green_cube", "basket",
         on_target("green_cube", "basket", "square"), _IN_DOMAIN),
    Task("blue_cube_on_towel", "put the blue cube on the towel", "pick_place", "blue_cube", "towel",
         on_target("blue_cube", "towel", "square"), _IN_DOMAIN),
    Task("stack_red_on_yellow", "stack the red cube on the yellow cube", "stack", "red_cube", "yellow_cube",
         stacked("red_cube", "yellow_cube"), _IN_DOMAIN),
    Task("knock_over_can", "knock over the can", "knock_over", "can", None, knocked_over, ("unlabeled",)),
    Task("push_button", "push the button", "push_button", "button", None, button_pressed, ("human",)),
    Task("red_cube_in_cup", "put the red cube in the cup", "pick_place", "red_cube", "cup",
         on_target("red_cube", "cup", "disc"), ()),
    # motions no labeled task contains (appended: a task's evaluation seeds follow its place here)
    Task("slide_red_cube_away", "slide the red cube away", "slide", "red_cube", None,
         slid_away("red_cube"), ("human",)),
    Task("press_button_twice", "press the button twice", "press_twice", "button", None, pressed_twice, ("human",)),
    Task("turn_blue_cube", "turn the blue cube", "turn", "blue_cube", None, turned("blue_cube"), ("human",)),
    Task("wipe_towel", "wipe the towel", "wipe", "towel", None, wiped, ("unlabeled",)),
]}
# the tasks whose motion no labeled task contains, shown in video only: the transfer experiment's questions
# (docs/experiments.md); the leave-task-out control's stage 1 reads none of their videos
NEW_MOTIONS = ("slide_red_cube_away", "press_button_twice", "turn_blue_cube", "wipe_towel")


def get_task(name: str) -> Task:
    """The task called ``name``, or a clear error listing the known ones."""
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]


def tasks_for(dataset: str) -> list[str]:
    """Names of the tasks demonstrated in ``dataset`` (labeled / unlabeled / human)."""
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    return [n for n, t in TASKS.items() if dataset in t.datasets]
