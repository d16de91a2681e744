"""The hand's paths, per task kind: where the palm goes, how the fingers curl, when things are held.

``plan_path(world, task, rng)`` plans a whole episode from the scene as it is (``human.py`` plays it):
reach from the side of the table, then the kind's own moves --

- pick_place / stack: over the object, descend, close the fingers, lift, carry, lower, open, lift;
- push_button / press_button_twice: point, press the cap past its travel, hold, let it up
  (and press again, for twice);
- slide: the index fingertip against the cube's side nearest the robot, pushed along the table;
- turn: grasp the cube as for a pick, lift it a little, turn the hand an eighth of a turn about
  the vertical through the cube, set it down, open;

-- then withdraw half way back. ``HumanConfig`` holds the person's pace, tremor and reach. The
paths are minimum-jerk segments (``human_path.py``), so the hand moves as people do.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from . import hand as hand_lib
from .human_path import HumanPath, PathBuilder, Tremor, Waypoint, quat_ypr, rotate
from .tasks import Task

BUTTON_KINDS = ("push_button", "press_twice")  # the tasks done by pressing the button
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
    turn: tuple = (0.7, 0.85)           # how far the hand turns a turned cube (rad, either way; the check: 0.44)
    turn_lift: float = 0.015            # how high the cube is lifted to be turned (m)
    between: float = 0.015              # press_button_twice: fingertip this far above the cap between presses
    slide: tuple = (0.10, 0.12)         # how far the fingertip pushes a slid cube along the table (m)
    slide_height: float = 0.012         # fingertip height above the table while sliding (m)
    settle: float = 0.4                 # time after the last move before done() (s)
    max_seconds: float = 10.4           # longest episode (s, settle included); slow paths are sped up to fit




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
    if task.kind == "slide":  # pushing away from the robot: the arm comes from the robot's side of the cube
        back = world.T_world_base[:2, 3] - p_obj[:2]
        come_from = float(np.arctan2(back[1], back[0]) + rng.uniform(-cfg.sector_half, cfg.sector_half) / 2)
    shoulder = p_obj[:2] + cfg.reach_from * np.array([np.cos(come_from), np.sin(come_from)])
    roll = rng.uniform(-cfg.roll_range, cfg.roll_range)
    rest = Waypoint(np.array([*shoulder, cfg.rest_height]), quat_ypr(come_from + np.pi, 0.25, roll), OPEN, 0.0)
    build = PathBuilder(rng, cfg, pace, rest)
    if task.kind in BUTTON_KINDS:
        _plan_press(world, task, build, rng, cfg, hand, shoulder, roll)
    elif task.kind == "slide":
        _plan_slide(world, task, build, rng, cfg, hand, shoulder, roll)
    elif task.kind == "turn":
        _plan_turn(world, task, build, rng, cfg, hand, shoulder, roll)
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


def _grasp(world, task, build, rng, cfg, hand, shoulder, roll):
    """Reach over the object, descend, close the fingers on it: (heading, pitch, pinch centre in the hand
    frame, grasp orientation, palm position at the grasp, the come-in offset)."""
    p_obj = world.body_pose(task.obj)[0]
    pitch = rng.uniform(*cfg.grasp_pitch)
    grip = np.full(5, cfg.grasp_curl)
    tips = _hand_points(world.model, hand, grip)["tips"]  # (5, 3) index, middle, ring, little, thumb
    centre = 0.5 * (tips[4] + tips[:2].mean(0))  # pinch centre, thumb vs index+middle, hand frame
    heading = _face_aligned(_heading(shoulder, p_obj, rng), world.body_pose(task.obj)[1])
    q_grasp = quat_ypr(heading, pitch, roll)
    p_grasp = p_obj - rotate(q_grasp, centre)
    back = rotate(q_grasp, [-1.0, 0, 0]) * 0.04  # come in from above and a little behind
    build.move(p_grasp + back + [0, 0, cfg.hover], q_grasp, OPEN)
    build.move(p_grasp, q_grasp, OPEN, slow=1.3)
    build.still(cfg.finger_time, grip, event="grasp")
    build.still(cfg.hold_time)  # >= one control step: the grasp fires while the hand is still
    return heading, pitch, centre, q_grasp, p_grasp, back


def _plan_pick_place(world, task, build, rng, cfg, hand, shoulder, roll) -> None:
    """Reach over the object, descend, close the fingers, lift, carry, lower, open, lift."""
    model, data = world.model, world.data
    p_obj = world.body_pose(task.obj)[0]
    below = _extent(model, data, task.obj)[0]
    _, pitch, centre, q_grasp, p_grasp, back = _grasp(world, task, build, rng, cfg, hand, shoulder, roll)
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


def _plan_turn(world, task, build, rng, cfg, hand, shoulder, roll) -> None:
    """Grasp the cube, lift it a little, turn the hand about the vertical through the cube, set it down, open."""
    p_obj = world.body_pose(task.obj)[0]
    heading, pitch, centre, q_grasp, p_grasp, _ = _grasp(world, task, build, rng, cfg, hand, shoulder, roll)
    build.move(p_grasp + [0, 0, cfg.turn_lift], q_grasp, slow=1.3)
    q_turned = quat_ypr(heading + rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.turn), pitch, roll)
    p_turned = p_obj - rotate(q_turned, centre)  # the pinch centre stays over the cube's centre
    build.move(p_turned + [0, 0, cfg.turn_lift], q_turned, slow=1.5)
    build.move(p_turned + [0, 0, cfg.clearance], q_turned, slow=1.3, event="release")
    build.still(cfg.finger_time, OPEN)  # >= one control step: the release fires while the hand is still
    build.move(p_turned + rotate(q_turned, [-1.0, 0, 0]) * 0.04 + [0, 0, cfg.hover], q_turned)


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
    if task.kind == "press_twice":  # let the cap come up, press again
        build.move(palm_for(cap_top + cfg.between), q)
        build.move(palm_for(cap_top - travel - cfg.press_extra), q, slow=1.5)
        build.still(cfg.hold_time + rng.uniform(0, 0.2))
    build.move(palm_for(cap_top + cfg.hover), q)


def _plan_slide(world, task, build, rng, cfg, hand, shoulder, roll) -> None:
    """Set the index fingertip against the cube's side nearest the robot, push it along the table, lift away."""
    p_obj = world.body_pose(task.obj)[0]
    away = p_obj[:2] - world.T_world_base[:2, 3]
    away /= np.linalg.norm(away)
    half = _extent(world.model, world.data, task.obj)[0]
    tip = _hand_points(world.model, hand, POINT)["tips"][0]  # index fingertip, hand frame
    q = quat_ypr(float(np.arctan2(away[1], away[0]) + rng.uniform(-0.1, 0.1)), rng.uniform(*cfg.press_pitch), roll)

    def palm_for(xy, z):  # palm position putting the index fingertip at (xy, z)
        return np.array([*xy, z]) - rotate(q, tip)

    start = p_obj[:2] - (half + 0.006) * away  # a few mm behind the cube's face (the fingertip's own radius)
    end = start + rng.uniform(*cfg.slide) * away
    z = p_obj[2] - half + cfg.slide_height
    build.move(palm_for(start, z + cfg.hover), q, POINT)
    build.move(palm_for(start, z), q, slow=1.3, event="grasp")
    build.move(palm_for(end, z), q, slow=1.6, event="release")
    build.still(cfg.hold_time)
    build.move(palm_for(end - 0.04 * away, z + cfg.hover), q)


def _button_cap(model, button: str) -> tuple[str, float]:
    """(body name, full travel in m) of the sliding part under ``button``."""
    bid = model.body(button).id
    for j in range(model.njnt):
        body = model.jnt_bodyid[j]
        if model.body_parentid[body] == bid and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            return model.body(body).name, float(np.ptp(model.jnt_range[j]))
    raise RuntimeError(f"human demonstrator: {button!r} has no sliding cap to press")
