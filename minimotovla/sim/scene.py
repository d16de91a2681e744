"""The table-top scene: table, objects, lights and the fixed third-person camera.

World frame: MuJoCo's, z up, origin at the centre of the table top (z = 0 is
the table surface). The robot base sits at the table's back edge,
``BASE_POS`` (pure translation, so base axes = world axes). The camera looks
at the table and the arm from the front and above, like BridgeData's.

Objects (name = body name)::

    red_cube, green_cube, blue_cube, yellow_cube   free 4 cm cubes
    can                                            free cylinder (knock it over)
    plate, basket, towel, cup                      static targets (mocap bodies)
    button                                         static base; child ``button_cap`` on the
                                                   spring-loaded slide joint ``button_travel``

One compiled model holds *every* object; a world "removes" an object by
parking it out of sight (behind the camera, on the floor), so a new scene is
only a new ``MjData`` and the renderer can be reused (``world.py``). Static
objects are mocap bodies so that their pose, too, lives in ``MjData``.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .textures import TEXTURE_SIZE, add_speckle_material, add_texture_material, speckle, stripes

BASE_POS = np.array([-0.32, 0.0, 0.0])  # robot base in the world (on the table)
TABLE_HALF = (0.45, 0.6, 0.02)  # half sizes of the table slab (m)
FLOOR_Z = -0.76  # floor height (table top is z = 0)
CUBE_HALF = 0.02  # cubes are 4 cm
LANE_REACH = 0.48  # m from the base within which a slid cube's lane ends (sample_layout)
LANE_NEAR = 0.25  # m from the base a slid cube starts at least (closer, the folded arm sags when it pushes)
LANE_BACK = 0.09  # m of the lane behind a slid cube, on the robot's side (the gripper comes down there)
CUBE_MASS = 0.03  # kg
CAN_RADIUS, CAN_HALF_HEIGHT = 0.03, 0.05
BUTTON_TRAVEL = 0.012  # full travel of the button cap (m)
CAMERA = dict(pos=(0.42, 0.28, 0.42), lookat=(-0.2, 0.0, 0.15), fovy=60.0)  # the third-person camera
CAMERA_NAME = "front"
OFFSCREEN = 512  # largest renderable image side (pixels)
CUBE_COLOURS = {"red": (0.85, 0.12, 0.1, 1), "green": (0.15, 0.7, 0.2, 1),
                "blue": (0.15, 0.3, 0.9, 1), "yellow": (0.95, 0.82, 0.1, 1)}


@dataclass(frozen=True)
class ObjectInfo:
    """What the layout sampler and the tasks need to know about an object."""

    kind: str  # "free" (has a free joint) or "static" (a mocap body)
    radius: float  # footprint radius for non-overlapping placement (m)
    height: float  # height of its top surface (static) or of its centre (free) above the table (m)
    inner: float = 0.0  # half-width of the region something placed "on/in" it must land in (m)


OBJECTS = {
    "red_cube": ObjectInfo("free", 0.035, CUBE_HALF, CUBE_HALF),
    "green_cube": ObjectInfo("free", 0.035, CUBE_HALF, CUBE_HALF),
    "blue_cube": ObjectInfo("free", 0.035, CUBE_HALF, CUBE_HALF),
    "yellow_cube": ObjectInfo("free", 0.035, CUBE_HALF, CUBE_HALF),
    "can": ObjectInfo("free", 0.04, CAN_HALF_HEIGHT),
    "plate": ObjectInfo("static", 0.075, 0.012, 0.06),
    "basket": ObjectInfo("static", 0.085, 0.006, 0.055),
    "towel": ObjectInfo("static", 0.08, 0.006, 0.065),
    "cup": ObjectInfo("static", 0.066, 0.006, 0.046),
    "button": ObjectInfo("static", 0.05, 0.04, 0.022),
}


def look_at_quat(pos, lookat) -> np.ndarray:
    """MuJoCo camera quaternion (camera looks along its -z, y up) for a look-at."""
    fwd = np.subtract(lookat, pos) / np.linalg.norm(np.subtract(lookat, pos))
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    mat = np.stack([right, up, -fwd], axis=1)  # columns: camera x, y, z in the world
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.flatten())
    return quat


def add_table_and_camera(spec: mujoco.MjSpec) -> None:
    """Floor, table, back wall, lights, the camera; fast-render visual settings."""
    spec.visual.quality.shadowsize = 1024
    spec.visual.quality.offsamples = 0  # no multisampling: ~20x faster offscreen rendering
    spec.visual.quality.numslices, spec.visual.quality.numstacks = 16, 6  # coarser capsules: 3x faster, same look
    spec.visual.global_.offwidth = spec.visual.global_.offheight = OFFSCREEN
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    wood = add_texture_material(spec, "table", speckle(TEXTURE_SIZE, 0.25, 3), (0.62, 0.5, 0.36, 1),
                                kind=mujoco.mjtTexture.mjTEXTURE_2D, texrepeat=(6, 6))
    world = spec.worldbody
    # a box, not an infinite plane: MuJoCo draws planes as fine grids, 20x slower here
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_BOX, size=[4, 4, 0.05], pos=[0, 0, FLOOR_Z - 0.05],
                   rgba=[0.35, 0.37, 0.4, 1])
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                   pos=[0, 0, -TABLE_HALF[2]], material=wood, friction=[0.8, 0.005, 0.0001])
    world.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 1.5, 0.8], pos=[-0.75, 0, 0.0],
                   rgba=[0.78, 0.8, 0.82, 1], contype=0, conaffinity=0)
    world.add_light(name="top", pos=[0.2, 0.1, 1.6], dir=[0, 0, -1], diffuse=[0.55, 0.55, 0.55],
                    castshadow=False)
    world.add_camera(name=CAMERA_NAME, pos=list(CAMERA["pos"]), quat=list(look_at_quat(CAMERA["pos"], CAMERA["lookat"])),
                     fovy=CAMERA["fovy"])


def add_objects(spec: mujoco.MjSpec) -> None:
    """Every object of OBJECTS, at the origin (``world.py`` places or parks them)."""
    for colour, rgba in CUBE_COLOURS.items():
        _add_cube(spec, f"{colour}_cube", rgba, seed=20 + len(colour))
    _add_can(spec)
    _add_plate(spec)
    _add_basket(spec)
    _add_towel(spec)
    _add_cup(spec)
    _add_button(spec)


def _box(body, half, pos, material, **kw):
    return body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), material=material, **kw)


def _add_cube(spec, name, rgba, seed):
    mat = add_speckle_material(spec, name, rgba, contrast=0.45, seed=seed)
    body = spec.worldbody.add_body(name=name)
    body.add_freejoint(name=f"{name}_joint")
    geom = _box(body, [CUBE_HALF] * 3, [0, 0, 0], mat, mass=CUBE_MASS)
    geom.friction = [1.2, 0.01, 0.001]
    geom.condim = 4


def _add_can(spec):
    mat = add_speckle_material(spec, "can", (0.72, 0.74, 0.78, 1), contrast=0.5, seed=31)
    band = add_speckle_material(spec, "can_band", (0.1, 0.55, 0.6, 1), contrast=0.4, seed=32)
    body = spec.worldbody.add_body(name="can")
    body.add_freejoint(name="can_joint")
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[CAN_RADIUS, CAN_HALF_HEIGHT, 0], material=mat,
                  mass=0.06, friction=[1.0, 0.005, 0.0001])
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[CAN_RADIUS + 0.001, 0.02, 0], pos=[0, 0, 0.01],
                  material=band, contype=0, conaffinity=0, mass=0)


def _static(spec, name):
    return spec.worldbody.add_body(name=name, mocap=True)


def _add_plate(spec):
    mat = add_speckle_material(spec, "plate", (0.93, 0.93, 0.9, 1), contrast=0.15, seed=41)
    rim = add_speckle_material(spec, "plate_rim", (0.55, 0.65, 0.8, 1), contrast=0.2, seed=42)
    body = _static(spec, "plate")
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.072, 0.006, 0], pos=[0, 0, 0.006], material=rim)
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.0062, 0], pos=[0, 0, 0.006], material=mat,
                  contype=0, conaffinity=0)


def _add_basket(spec):
    mat = add_texture_material(spec, "basket", stripes(TEXTURE_SIZE, 4, 0.5, 51), (0.62, 0.42, 0.22, 1))
    body = _static(spec, "basket")
    _box(body, [0.07, 0.07, 0.003], [0, 0, 0.003], mat)
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = [0.005, 0.075, 0.027] if sx else [0.07, 0.005, 0.027]
        _box(body, half, [0.07 * sx, 0.07 * sy, 0.027], mat)


def _add_towel(spec):
    mat = add_texture_material(spec, "towel", stripes(TEXTURE_SIZE, 8, 0.35, 61), (0.95, 0.6, 0.55, 1))
    body = _static(spec, "towel")
    _box(body, [0.07, 0.07, 0.003], [0, 0, 0.003], mat, friction=[1.2, 0.01, 0.001])


def _add_cup(spec, n_walls: int = 12):
    mat = add_speckle_material(spec, "cup", (0.55, 0.85, 0.85, 1), contrast=0.3, seed=71)
    body = _static(spec, "cup")
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.058, 0.003, 0], pos=[0, 0, 0.003], material=mat)
    for k in range(n_walls):
        a = 2 * np.pi * k / n_walls
        geom = _box(body, [0.004, 0.0155, 0.032], [0.054 * np.cos(a), 0.054 * np.sin(a), 0.035], mat)
        geom.quat = [np.cos(a / 2), 0, 0, np.sin(a / 2)]  # wall turned to face the centre


def _add_button(spec):
    base_mat = add_speckle_material(spec, "button_base", (0.3, 0.3, 0.33, 1), contrast=0.4, seed=81)
    cap_mat = add_speckle_material(spec, "button_cap", (0.75, 0.2, 0.75, 1), contrast=0.3, seed=82)
    body = _static(spec, "button")
    _box(body, [0.035, 0.035, 0.012], [0, 0, 0.012], base_mat)
    cap = body.add_body(name="button_cap", pos=[0, 0, 0.024], gravcomp=1)
    cap.add_joint(name="button_travel", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                  range=[-BUTTON_TRAVEL, 0], stiffness=150.0, damping=1.0, springref=0.0)
    cap.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.022, 0.008, 0], pos=[0, 0, 0.008],
                 material=cap_mat, mass=0.01)
    spec.add_exclude(bodyname1="button", bodyname2="button_cap")


def sample_layout(rng: np.random.Generator, required: list[str], p_optional: float = 0.5,
                  tries: int = 200, lane: float = 0.0) -> dict[str, np.ndarray]:
    """Non-overlapping table positions: object -> (x, y, yaw) in the world.

    ``required`` objects are placed first and always; each other object is
    present with probability ``p_optional`` (if it fits). Positions are drawn
    in the arm's comfortable workspace (0.18-0.44 m in front of the base).
    ``lane`` > 0 keeps a lane that long clear in front of the first required
    object, away from the robot base (the path a slid cube takes), and
    ``LANE_BACK`` behind it (where the gripper comes down to push); the object
    then starts at least ``LANE_NEAR`` from the base and its lane ends within
    ``LANE_REACH`` (where the arm, neither folded nor stretched, pushes along the table).
    """
    optional = [n for n in OBJECTS if n not in required and rng.random() < p_optional]
    placed: dict[str, np.ndarray] = {}
    for name in list(required) + [str(n) for n in rng.permutation(optional)]:
        reach = (LANE_NEAR, LANE_REACH - lane) if lane > 0 and name == required[0] else (0.0, np.inf)
        pose = _place_one(rng, name, placed, tries, _lane(placed, required, lane), reach)
        if pose is None and name in required:
            raise RuntimeError(f"could not place required object {name!r}; the table is too crowded")
        if pose is not None:
            placed[name] = pose
    return placed


def _lane(placed, required, length):
    """(start, end, half width) of the lane to keep clear, once its object is placed, else None."""
    if length <= 0 or not required or required[0] not in placed:
        return None
    p = placed[required[0]][:2]
    away = (p - BASE_POS[:2]) / np.linalg.norm(p - BASE_POS[:2])
    return p - LANE_BACK * away, p + length * away, OBJECTS[required[0]].radius


def _segment_distance(q, a, b) -> float:
    """Distance from point ``q`` to the segment a-b (2-D)."""
    ab = b - a
    s = np.clip((q - a) @ ab / (ab @ ab), 0.0, 1.0)
    return float(np.linalg.norm(q - (a + s * ab)))


def _place_one(rng, name, placed, tries, lane=None, reach=(0.0, np.inf)):
    r = OBJECTS[name].radius
    for _ in range(tries):
        x = BASE_POS[0] + rng.uniform(0.18 + r * 0.5, 0.44 - r * 0.5)
        y = rng.uniform(-0.22 + r * 0.5, 0.22 - r * 0.5)
        apart = all(np.hypot(x - p[0], y - p[1]) > r + OBJECTS[o].radius + 0.015 for o, p in placed.items())
        clear = lane is None or _segment_distance(np.array([x, y]), *lane[:2]) > r + lane[2] + 0.015
        if apart and clear and reach[0] <= np.hypot(x - BASE_POS[0], y - BASE_POS[1]) <= reach[1]:
            return np.array([x, y, rng.uniform(-np.pi, np.pi)])
    return None


def parking_spot(index: int) -> np.ndarray:
    """Out-of-sight spot (behind the camera, on the floor) for absent object ``index``."""
    return np.array([2.5, -2.0 + 0.4 * index, FLOOR_Z])
