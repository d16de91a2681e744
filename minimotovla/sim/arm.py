"""The WidowX 250 S arm, built from primitive shapes with MjSpec.

Numbers (offsets, joint axes and ranges, masses, servo gains) come from
``docs/widowx250s.md`` (the Menagerie ``trossen_wx250s`` model). Every body
frame is unrotated at q = 0, where the arm points straight forward (+x) at
shoulder height; the links are drawn as capsules/boxes/cylinders between the
frame origins, so the kinematics are exact and only the looks are simplified.

The end-effector is the ``pinch`` site between the finger pads (0.108 m along
the gripper link). Its frame is rotated so that the *identity* orientation
means "fingers pointing straight down, fingers closing along the base y axis":
a top-down grasp has roll = pitch = 0 and the yaw is the grasp's heading, so
the (roll, pitch, yaw) of proprioception and actions stay far from the Euler
singularity during table-top work.

Gripper closedness g in [0, 1] (0 open, 1 closed) maps linearly onto the left
finger's position: 0.037 m (74 mm opening) ... 0.015 m (30 mm); the right
finger mirrors it through an equality constraint.

Optional: ``add_arm(spec, menagerie_root=...)`` (or ``$MENAGERIE_ROOT``) loads
the full-detail Menagerie meshes instead; they use the same joint and body
names, and a pinch site is added the same way, so nothing else changes.
"""
from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from .textures import add_speckle_material

MENAGERIE_ENV = "MENAGERIE_ROOT"  # optional path to a mujoco_menagerie checkout

# body, parent, offset from parent, joint, axis, range, mass (kg)  -- docs/widowx250s.md
LINKS = [
    ("base_link", None, (0, 0, 0), None, None, None, 0.539),
    ("shoulder_link", "base_link", (0, 0, 0.072), "waist", (0, 0, 1), (-3.14158, 3.14158), 0.481),
    ("upper_arm_link", "shoulder_link", (0, 0, 0.03865), "shoulder", (0, 1, 0), (-1.88496, 1.98968), 0.431),
    ("upper_forearm_link", "upper_arm_link", (0.04975, 0, 0.25), "elbow", (0, 1, 0), (-2.14675, 1.6057), 0.235),
    ("lower_forearm_link", "upper_forearm_link", (0.175, 0, 0), "forearm_roll", (1, 0, 0), (-3.14158, 3.14158), 0.221),
    ("wrist_link", "lower_forearm_link", (0.075, 0, 0), "wrist_angle", (0, 1, 0), (-1.74533, 2.14675), 0.085),
    ("gripper_link", "wrist_link", (0.065, 0, 0), "wrist_rotate", (1, 0, 0), (-3.14158, 3.14158), 0.110),
]
ARM_JOINTS = [row[3] for row in LINKS[1:]]  # the six servoed joints, base to wrist
FINGER_RANGE = (0.015, 0.037)  # left finger travel (m); the right finger is its mirror
FINGERTIP = 0.018  # the fingertips reach this far below the pinch site (m)
FINGER_MASS = 0.016
PINCH_POS = (0.108, 0, 0)  # pinch site on gripper_link
HOME = {"waist": 0.0, "shoulder": -0.96, "elbow": 1.16, "forearm_roll": 0.0,
        "wrist_angle": -0.3, "wrist_rotate": 0.0}
KP_ARM, KP_FINGER, DAMPING_RATIO, FORCE_LIMIT = 50.0, 200.0, 0.95, 35.0
ARMATURE, FRICTIONLOSS = 0.1, 0.1
ARM_BODIES = [row[0] for row in LINKS] + ["left_finger_link", "right_finger_link"]
# The mask lifting samples on a robot video: the gripper and the wrist link it hangs from, what a detector
# prompted with "robot gripper" segments (the paper's points are on the gripper, as on the hand). The links
# behind it are drawn and collide, but move differently from the gripper (docs/deviations.md, "The mask").
GRIPPER_BODIES = ["wrist_link", "gripper_link", "left_finger_link", "right_finger_link"]

# Looks: (geom type, size, fromto or pos) per link; links are dark, fingers light.
_CAPSULE, _BOX, _CYL = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER
LOOKS = {
    "base_link": [(_CYL, (0.055, 0.036, 0), dict(pos=(0, 0, 0.036)))],
    "shoulder_link": [(_CYL, (0.045, 0.02, 0), dict(pos=(0, 0, 0.018)))],
    "upper_arm_link": [(_CAPSULE, (0.022, 0, 0), dict(fromto=(0, 0, 0, 0.04975, 0, 0.25))),
                       (_CYL, (0.028, 0.03, 0), dict(pos=(0, 0, 0), zaxis=(0, 1, 0)))],
    "upper_forearm_link": [(_CAPSULE, (0.02, 0, 0), dict(fromto=(0, 0, 0, 0.175, 0, 0))),
                           (_CYL, (0.026, 0.028, 0), dict(pos=(0, 0, 0), zaxis=(0, 1, 0)))],
    "lower_forearm_link": [(_CAPSULE, (0.018, 0, 0), dict(fromto=(0, 0, 0, 0.075, 0, 0)))],
    "wrist_link": [(_CAPSULE, (0.017, 0, 0), dict(fromto=(0, 0, 0, 0.05, 0, 0))),
                   (_CYL, (0.022, 0.024, 0), dict(pos=(0, 0, 0), zaxis=(0, 1, 0)))],
    "gripper_link": [(_BOX, (0.025, 0.045, 0.016), dict(pos=(0.045, 0, 0)))],
}


def _add_geom(body, gtype, size, material, **where):
    """One visual+collision geom on ``body``; ``where`` is pos / fromto / zaxis."""
    geom = body.add_geom(type=gtype, size=list(size) + [0] * (3 - len(size)), material=material)
    if "fromto" in where:
        geom.fromto = list(where["fromto"])
    if "pos" in where:
        geom.pos = list(where["pos"])
    if "zaxis" in where:
        geom.quat = zaxis_quat(where["zaxis"])
    return geom


def zaxis_quat(z) -> list[float]:
    """Quaternion turning the geom's z axis (a cylinder's axis) onto direction ``z``."""
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, np.asarray(z, dtype=float))
    return list(quat)


def _add_finger(parent, side: str, material: str):
    """A finger: slide joint along y, a pad box whose inner face is at y = 0, so
    the opening between the pads is 2 x the left finger's position."""
    sign = 1.0 if side == "left" else -1.0
    body = parent.add_body(name=f"{side}_finger_link", pos=[0.066, 0, 0], gravcomp=1)
    lo, hi = FINGER_RANGE
    body.add_joint(name=f"{side}_finger", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0],
                   range=[lo, hi] if sign > 0 else [-hi, -lo], armature=ARMATURE, frictionloss=FRICTIONLOSS)
    pad = _add_geom(body, _BOX, (0.026, 0.006, 0.014), material, pos=(0.034, sign * 0.006, 0))
    pad.friction = [1.5, 0.02, 0.002]
    pad.condim = 4
    pad.priority = 1  # the pad's friction wins in contacts
    pad.mass = FINGER_MASS
    return body


def add_arm(spec: mujoco.MjSpec, base_pos=(0, 0, 0), menagerie_root: str | None = None) -> list[str]:
    """Add the WidowX 250 S (bodies, joints, servos, pinch site) to ``spec``.

    Returns the names of the embodiment bodies (links and fingers). With a
    Menagerie checkout (``menagerie_root`` or ``$MENAGERIE_ROOT``) the meshes
    are used instead of primitive shapes.
    """
    root = find_menagerie(menagerie_root)
    if root:
        return _add_menagerie_arm(spec, root, base_pos)
    dark = add_speckle_material(spec, "arm_dark", rgba=(0.32, 0.32, 0.35, 1), contrast=0.85, seed=11)
    light = add_speckle_material(spec, "arm_light", rgba=(0.85, 0.85, 0.82, 1), contrast=0.6, seed=12)
    bodies = {None: spec.worldbody}
    for name, parent, offset, joint, axis, rng, mass in LINKS:
        pos = np.add(base_pos, offset) if parent is None else offset
        body = bodies[parent].add_body(name=name, pos=list(pos), gravcomp=1)
        if joint:
            body.add_joint(name=joint, axis=list(axis), range=list(rng), armature=ARMATURE,
                           frictionloss=FRICTIONLOSS)
        for gtype, size, where in LOOKS[name]:
            _add_geom(body, gtype, size, dark, **where)
        _set_mass(body, mass)
        bodies[name] = body
    _add_stripes(bodies["upper_arm_link"], bodies["upper_forearm_link"], light)
    gripper = bodies["gripper_link"]
    for side in ("left", "right"):
        _add_finger(gripper, side, light)
    gripper.add_site(name="pinch", pos=list(PINCH_POS), quat=_pinch_quat(), size=[0.005, 0, 0],
                     rgba=[1, 0, 0, 0])
    _add_actuators_and_constraints(spec)
    return list(ARM_BODIES)


def _volume(geom) -> float:
    """Volume of a primitive geom (capsule / cylinder given by size or fromto, box)."""
    r = geom.size[0]
    half = np.linalg.norm(np.subtract(geom.fromto[3:], geom.fromto[:3])) / 2 if not np.isnan(geom.fromto[0]) \
        else geom.size[1]
    if geom.type == _BOX:
        return 8 * geom.size[0] * geom.size[1] * geom.size[2]
    cylinder = np.pi * r**2 * 2 * half
    return cylinder + (4 / 3 * np.pi * r**3 if geom.type == _CAPSULE else 0.0)


def _set_mass(body, mass: float) -> None:
    """Split the link's mass (docs/widowx250s.md) over its geoms by volume; MuJoCo
    then computes the inertia from the shapes."""
    geoms = list(body.geoms)
    volumes = np.array([_volume(g) for g in geoms])
    for g, v in zip(geoms, volumes):
        g.mass = mass * v / volumes.sum()


def _add_stripes(upper_arm, forearm, material: str) -> None:
    """Light bands on the dark links: the real arm has them too, and they give
    a point tracker something to hold on to."""
    for t in (0.35, 0.7):
        p = np.array([0.04975, 0, 0.25]) * t
        _add_geom(upper_arm, _CYL, (0.0235, 0.006, 0), material, pos=tuple(p), zaxis=(0.04975, 0, 0.25))
    _add_geom(forearm, _CYL, (0.0215, 0.006, 0), material, pos=(0.11, 0, 0), zaxis=(1, 0, 0))
    for geom in (upper_arm.geoms[-2], upper_arm.geoms[-1], forearm.geoms[-1]):
        geom.contype = geom.conaffinity = 0  # bands are looks only
        geom.mass = 0.0


def _pinch_quat() -> list[float]:
    """Pinch frame = gripper frame rotated by -90 deg about y: its identity
    orientation points the fingers (gripper +x) straight down."""
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 1.0, 0.0]), -np.pi / 2)
    return list(quat)


def _add_actuators_and_constraints(spec: mujoco.MjSpec) -> None:
    """Position servos (kp, damping ratio 0.95, +-35 N m), finger mirror, exclusions."""
    for row in LINKS[1:]:
        _add_servo(spec, row[3], KP_ARM, row[5])
    _add_servo(spec, "left_finger", KP_FINGER, FINGER_RANGE)
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1="right_finger", name2="left_finger",
                      data=[0, -1, 0, 0, 0] + [0] * 7)
    spec.add_exclude(bodyname1="base_link", bodyname2="shoulder_link")
    spec.add_exclude(bodyname1="base_link", bodyname2="upper_arm_link")  # the turret, not modelled, separates them
    spec.add_exclude(bodyname1="left_finger_link", bodyname2="right_finger_link")


def _add_servo(spec, joint: str, kp: float, ctrlrange) -> None:
    """A position servo: force = kp (target - q) - kv qdot, with kv chosen by
    MuJoCo for the given damping ratio; control range = joint range."""
    act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=kp, dampratio=DAMPING_RATIO)
    act.ctrlrange = list(ctrlrange)
    act.ctrllimited = True
    act.forcerange = [-FORCE_LIMIT, FORCE_LIMIT]
    act.forcelimited = True


def gripper_to_finger(g) -> float:
    """Closedness g in [0, 1] -> left finger target (m)."""
    lo, hi = FINGER_RANGE
    return hi - float(np.clip(g, 0.0, 1.0)) * (hi - lo)


def finger_to_gripper(x) -> float:
    """Left finger position (m) -> closedness in [0, 1]."""
    lo, hi = FINGER_RANGE
    return float(np.clip((hi - x) / (hi - lo), 0.0, 1.0))


def find_menagerie(menagerie_root: str | None = None) -> Path | None:
    """The Menagerie checkout to load meshes from (argument, else ``$MENAGERIE_ROOT``), or None."""
    root = menagerie_root or os.environ.get(MENAGERIE_ENV)
    return Path(root) if root else None


def _add_menagerie_arm(spec: mujoco.MjSpec, root: Path, base_pos) -> list[str]:
    """Attach Menagerie's ``trossen_wx250s/wx250s.xml`` (same joint and body
    names, its own servos and meshes), add the pinch site and gravity
    compensation. Its keyframes are dropped (the world sets its own pose)."""
    path = root / "trossen_wx250s" / "wx250s.xml"
    if not path.is_file():
        raise FileNotFoundError(f"{MENAGERIE_ENV}={root} has no trossen_wx250s/wx250s.xml")
    arm = mujoco.MjSpec.from_file(str(path))
    for key in list(arm.keys):
        arm.delete(key)
    frame = spec.worldbody.add_frame(pos=list(base_pos))
    spec.attach(arm, frame=frame, prefix="")
    missing = [j for j in ARM_JOINTS + ["left_finger", "right_finger"] if spec.joint(j) is None]
    if missing:
        raise ValueError(f"{path} lacks the joints {missing}; expected Menagerie's wx250s joint names")
    spec.body("gripper_link").add_site(name="pinch", pos=list(PINCH_POS), quat=_pinch_quat(),
                                       size=[0.005, 0, 0], rgba=[1, 0, 0, 0])
    names = [b.name for b in spec.bodies if b.name in ARM_BODIES or b.name.startswith(("gripper", "ee_"))]
    for name in names:
        spec.body(name).gravcomp = 1
    return names
