"""What happened during an episode so far: the record some success checks read.

Most checks look at the final state (is the cube on the plate?). A few tasks are about
*how* something was done, which the final state cannot tell:

- ``push_button``, ``press_button_twice``: the button's presses. A press starts when the
  cap goes down past ``PRESS`` (half its travel) and ends when it comes back up above
  ``RELEASE`` (a quarter of it): ``presses`` counts them, ``travel_max`` is the deepest
  travel (m). Read at every physics step (4 ms), so no press is missed.
- ``slide_red_cube_away``: ``rise[obj]``, the highest its centre went above where it
  started (m): a slide never lifts the cube (a pick does). ``start`` and ``start_quat``
  hold every free object's pose at the start (``turn_blue_cube`` compares its yaw with it).
- ``wipe_towel``: ``wiped``, the horizontal distance (m) the pinch travelled between
  control steps at both ends of which the gripper touched the towel: the fingertips
  over the towel's top and within ``TOUCH`` of it. (A geometric test, not the
  simulator's contacts: a finger skimming the cloth touches and leaves it many times
  within one control step.)

``World.step`` updates it: ``physics`` after every physics step, ``control`` after every
control step. It is plain numbers, so it costs a few microseconds per step.
"""
from __future__ import annotations

import numpy as np

from .arm import FINGERTIP
from .scene import BUTTON_TRAVEL, OBJECTS

PRESS = 0.5 * BUTTON_TRAVEL    # m of button travel past which the button counts as pressed
RELEASE = 0.25 * BUTTON_TRAVEL  # m of travel above which (coming back up) a press has ended
WIPED_BODY = "towel"           # the body whose rubbing ``wiped`` measures
TOUCH = 0.003                  # m above the towel's top within which the fingertips touch it


class History:
    """The running record of one episode (see the module docstring)."""

    def __init__(self, world):
        self.travel_max = world.button_travel  # deepest button travel so far (m)
        self.presses = 0                       # completed or current presses
        self._down = False                     # the cap is inside a press (down past PRESS, not yet up past RELEASE)
        self.start = {o: world.body_pose(o)[0] for o in world.free_objects}  # where each free object began
        self.start_quat = {o: world.body_pose(o)[1] for o in world.free_objects}  # and its orientation (w, x, y, z)
        self.rise = dict.fromkeys(self.start, 0.0)                            # highest rise above that (m)
        self.wiped = 0.0                       # pinch travel while touching the towel (m)
        self._touch_xy = None                  # pinch xy at the last control step that touched the towel

    def physics(self, travel: float) -> None:
        """After one physics step: the button's ``travel`` (m, >= 0)."""
        self.travel_max = max(self.travel_max, travel)
        if travel > PRESS and not self._down:
            self._down, self.presses = True, self.presses + 1
        elif travel < RELEASE:
            self._down = False

    def control(self, world) -> None:
        """After one control step: object heights and the wiping distance."""
        for o, p0 in self.start.items():
            self.rise[o] = max(self.rise[o], float(world.body_pose(o)[0][2] - p0[2]))
        if world.is_robot and WIPED_BODY in world.layout:
            pinch = world.data.site_xpos[world.model.site("pinch").id]
            xy = pinch[:2].copy()
            if touches(world, WIPED_BODY, pinch[2] - FINGERTIP, xy):
                if self._touch_xy is not None:
                    self.wiped += float(np.linalg.norm(xy - self._touch_xy))
                self._touch_xy = xy
            else:
                self._touch_xy = None


def touches(world, body: str, tip_z: float, xy) -> bool:
    """Fingertips at height ``tip_z`` over ``xy`` touch the top of the flat ``body`` (towel, square)."""
    c, q = world.body_pose(body)
    yaw = 2 * np.arctan2(q[3], q[0])  # a flat object is only turned about z
    d = np.asarray(xy) - c[:2]
    local = np.array([np.cos(yaw) * d[0] + np.sin(yaw) * d[1], -np.sin(yaw) * d[0] + np.cos(yaw) * d[1]])
    top = c[2] + OBJECTS[body].height
    return bool(np.all(np.abs(local) < OBJECTS[body].inner) and tip_z <= top + TOUCH)
