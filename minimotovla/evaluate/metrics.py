"""Partial progress of one rollout: how far a failed episode got.

Success alone says little about a policy that almost works, so every episode
also records five flags, each true if it held *at any control step*:

- ``reached``: the pinch site came within ``REACH_DIST`` of the task object's
  surface (the object as a vertical cylinder: cubes, the can, the button cap);
- ``touched``: an arm or finger geom touched the task object (``World.in_contact``
  with ``world.embodiment_bodies``, the links and fingers of ``sim/arm.py``);
- ``grasped``: the object was lifted more than ``LIFT_HEIGHT`` above its start
  height while touching the gripper;
- ``moved_right``: the task object moved more than ``MOVE_DIST`` (the button:
  pressed at all, ``PRESS_ANY``; the can: also tilted by ``TILT_ANY``; the
  towel, which cannot move: wiped over for ``MOVE_DIST``, ``sim/history.py``);
- ``moved_wrong``: some other object moved (the same test on every other object).
"""
from __future__ import annotations

import numpy as np

from ..sim.scene import CAN_HALF_HEIGHT, CAN_RADIUS, CUBE_HALF, OBJECTS
from ..sim.tasks import can_tilt

REACH_DIST = 0.03  # m: pinch site to the object's surface that counts as "reached"
LIFT_HEIGHT = 0.02  # m: lift above the start height, while touching, that counts as "grasped"
MOVE_DIST = 0.02  # m: displacement of an object's centre that counts as "moved"
PRESS_ANY = 0.001  # m: button travel beyond its start that counts as "pressed at all"
TILT_ANY = np.radians(10.0)  # can tilt that counts as "tilted at all"
FLAGS = ("reached", "touched", "grasped", "moved_right", "moved_wrong")

# body -> (radius, z below the body origin, z above it): the object as a vertical cylinder
_SHAPES = {"can": (CAN_RADIUS, CAN_HALF_HEIGHT, CAN_HALF_HEIGHT),
           "button": (OBJECTS["button"].inner, 0.0, OBJECTS["button"].height),
           "towel": (OBJECTS["towel"].inner, 0.0, OBJECTS["towel"].height)}


def _shape(name: str) -> tuple[float, float, float]:
    return _SHAPES.get(name, (CUBE_HALF, CUBE_HALF, CUBE_HALF))


def surface_distance(world, name: str, point) -> float:
    """Distance (m) from a world ``point`` to ``name``'s cylinder (0 inside)."""
    c = world.body_pose(name)[0]
    r, below, above = _shape(name)
    dr = max(0.0, float(np.hypot(*(point[:2] - c[:2]))) - r)
    dz = max(0.0, point[2] - (c[2] + above), (c[2] - below) - point[2])
    return float(np.hypot(dr, dz))


def _touch_bodies(name: str) -> list[str]:
    return [name, "button_cap"] if name == "button" else [name]


class Progress:
    """The five flags of one episode, updated after every action (``update``)."""

    def __init__(self, world, task):
        self.obj = task.obj
        self.start = {name: world.body_pose(name)[0] for name in world.objects}
        self.travel0 = world.button_travel
        self.flags = dict.fromkeys(FLAGS, False)

    def changed(self, world, name: str) -> bool:
        """``name`` moved more than MOVE_DIST, or (button) was pressed, or (can) tilted."""
        if name == "button":
            return world.button_travel_max - self.travel0 > PRESS_ANY
        moved = np.linalg.norm(world.body_pose(name)[0] - self.start[name]) > MOVE_DIST
        return bool(moved or (name == "can" and can_tilt(world) > TILT_ANY))

    def update(self, world) -> None:
        f, obj = self.flags, self.obj
        pinch = world.data.site_xpos[world.model.site("pinch").id]
        touching = any(world.in_contact(b, world.embodiment_bodies) for b in _touch_bodies(obj))
        lifted = world.body_pose(obj)[0][2] - self.start[obj][2] > LIFT_HEIGHT
        f["reached"] |= surface_distance(world, obj, pinch) < REACH_DIST
        f["touched"] |= touching
        f["grasped"] |= bool(touching and lifted)
        f["moved_right"] |= self.changed(world, obj) or (obj == "towel" and world.history.wiped > MOVE_DIST)
        f["moved_wrong"] |= any(self.changed(world, o) for o in world.objects if o != obj)
