"""A procedural human hand: the embodiment of the "human video" data (RH20T here).

The paper's second source of unlabeled video is people doing tasks in front of
a static camera (RH20T). This toy world stands in for them with a right hand
built from primitive shapes and driven by a *mocap body* (a body whose pose the
program writes directly; physics never moves it)::

    <name>                  mocap body, frame at the palm centre:
                            x towards the fingertips, y towards the thumb,
                            z out of the back of the hand (the palm faces -z)
      palm  (ellipsoid)
      <name>_wrist_link     the wrist (capsule), welded to the palm (no joint)
      <name>_forearm        short capsules going back along -x (the arm enters the
                            picture from off the table), hinge <name>_wrist about y
      <name>_<finger>_1     proximal phalanx, hinge <name>_<finger>_1 at the knuckle
        <name>_<finger>_2   distal phalanx, hinge <name>_<finger>_2
    fingers: index, middle, ring, little (curl about +y) and thumb (curls
    across the palm).

Fingers curl through their hinge joints and the forearm bends at the wrist
(so a finger can point down while the arm still slopes up towards the
shoulder). No joint has an actuator: the demonstrator writes their ``qpos``
directly (:func:`set_fingers`, :func:`set_wrist`) once per control step, and
because every hand body is gravity-compensated and, with one exception,
touches nothing, the joints hold that pose while physics runs.

The mask. :func:`add_hand` returns every body (all of them are drawn), but
the *embodiment* whose mask lifting samples is the hand only, palm and
fingers (:func:`mask_bodies`), as an open-vocabulary detector prompted with
"hand" would segment it: the wrist and forearm (``ARM_PARTS``, about 60 % of
the pixels) are arm, not hand. The wrist capsule has its own welded body for
this reason only: the segmentation is per body.

Contacts. The hand is *visual*: its geoms have ``contype = conaffinity = 0``,
so it never shoves objects around (carried objects are attached kinematically
by the demonstrator; only the video is kept). The exception is the index
fingertip, ``<name>_press_pad``: :func:`set_press_contact` switches its
collisions on for pressing tasks, so the push button is pressed through a real
contact and its spring joint really travels.

Texture. A point tracker (Lucas-Kanade) cannot lock onto flat colour, and real
skin is not flat, so every hand geom wears a procedural skin texture
(:func:`skin_texture`): blotchy speckle, darker crease stripes and small
freckle marks, generated in code and added to the spec as a MuJoCo cube
texture, one tone for the hand and a different pattern for every geom.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

FINGERS = ("index", "middle", "ring", "little", "thumb")
ARM_PARTS = ("wrist_link", "forearm")  # bodies <name>_<part> behind the hand: drawn, but not in the "hand" mask


@dataclass(frozen=True)
class HandConfig:
    """Sizes of an adult right hand, in metres (hand frame as in the module docstring)."""

    palm_half: tuple = (0.047, 0.042, 0.014)     # palm ellipsoid half-axes (length, width, thickness)
    knuckle_x: float = 0.040                     # x of the finger knuckles (front edge of the palm)
    finger_y: tuple = (0.028, 0.009, -0.010, -0.028)  # y of index, middle, ring, little knuckles
    finger_len: tuple = ((0.044, 0.040), (0.048, 0.043), (0.045, 0.040), (0.035, 0.032))  # (proximal, distal)
    finger_radius: tuple = (0.0085, 0.0088, 0.0082, 0.0072)  # capsule radius of each finger
    thumb_base: tuple = (-0.008, 0.034, -0.010)  # thumb root on the palm's thumb side
    thumb_open: tuple = (0.73, 0.66, -0.10)      # thumb direction with the hand open (out to the side)
    thumb_closed: tuple = (0.50, -0.40, -0.77)   # thumb direction at full grip (under the palm, opposed)
    thumb_len: tuple = (0.040, 0.034)            # thumb segments (proximal, distal)
    thumb_radius: float = 0.0095                 # thumb capsule radius
    forearm_len: float = 0.26                    # wrist to elbow, along -x
    forearm_radius: float = 0.025                # forearm capsule radius (near the wrist)
    forearm_pieces: int = 5                      # the forearm is drawn as this many capsules in a row
    curl_max: tuple = (1.2, 1.3)                 # finger hinge angles at full grip (rad), per segment
    thumb_flex: float = 0.5                      # thumb tip joint angle at full grip (rad)


SKIN_TONES = np.array([[0.88, 0.68, 0.55], [0.78, 0.57, 0.42],
                       [0.62, 0.43, 0.30], [0.93, 0.76, 0.65]])  # a few skin colours (RGB in [0, 1])


def skin_texture(rng: np.random.Generator, size: int = 64, tone: np.ndarray | None = None) -> np.ndarray:
    """A (size, size, 3) uint8 skin image: blotches, crease stripes and freckles.

    The features are a few texels wide on purpose: the hand covers only tens of
    pixels in a 128-224 px frame, so finer detail would be averaged away.
    """
    tone = SKIN_TONES[rng.integers(len(SKIN_TONES))] if tone is None else np.asarray(tone, float)
    coarse = rng.normal(0.0, 1.0, (size // 8, size // 8))           # low-frequency blotches
    blotch = np.kron(coarse, np.ones((8, 8)))
    blotch = _box_blur(blotch, 5)
    shade = 1.0 + 0.25 * blotch / (np.abs(blotch).max() + 1e-9)     # (size, size), about 0.84..1.16
    v = np.arange(size)[:, None]
    for _ in range(3):                                              # darker skin creases
        row = rng.integers(size)
        shade -= 0.22 * (np.abs(v - row) <= 1)
    img = tone[None, None, :] * shade[..., None]                     # (size, size, 3)
    for _ in range(size // 4):                                      # small freckle marks
        r, c = rng.integers(size, size=2)
        img[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] *= 0.62
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _box_blur(x: np.ndarray, k: int) -> np.ndarray:
    """Separable box blur with wrap-around (keeps the texture tileable)."""
    for axis in (0, 1):
        x = sum(np.roll(x, s, axis=axis) for s in range(-(k // 2), k // 2 + 1)) / k
    return x


def add_hand(spec: mujoco.MjSpec, name: str = "hand", seed: int = 0,
             cfg: HandConfig = HandConfig()) -> list[str]:
    """Add the mocap hand and its skin textures/materials to ``spec``; return its body names.

    ``seed`` picks the skin tone and the texture patterns. The hand starts parked
    high above the origin; the demonstrator poses it.
    """
    if not isinstance(spec, mujoco.MjSpec):
        raise TypeError(f"spec must be a mujoco.MjSpec, got {type(spec).__name__}")
    skin = _Skin(spec, np.random.default_rng(seed))
    root = spec.worldbody.add_body(name=name, mocap=True, pos=[0, 0, 1.0])
    bodies = [name, *_add_palm_and_arm(root, name, skin, cfg)]
    for i, finger in enumerate(FINGERS[:4]):
        bodies += _add_finger(root, name, finger, skin, cfg,
                              base=(cfg.knuckle_x, cfg.finger_y[i], 0.0), quat=[1, 0, 0, 0],
                              lengths=cfg.finger_len[i], radius=cfg.finger_radius[i])
    quat, _ = thumb_frame(cfg)
    bodies += _add_finger(root, name, "thumb", skin, cfg, base=cfg.thumb_base, quat=quat,
                          lengths=cfg.thumb_len, radius=cfg.thumb_radius)
    return bodies


class _Skin:
    """Makes one skin texture + material per hand geom: one tone, a different pattern each.

    Every part gets its own pattern because a repeated one (five forearm
    pieces, four fingers side by side) lets a tracker jump to the neighbouring
    copy and still pass its forward-backward check.
    """

    def __init__(self, spec: mujoco.MjSpec, rng: np.random.Generator):
        self.spec, self.rng = spec, rng
        self.tone = SKIN_TONES[rng.integers(len(SKIN_TONES))]

    def __call__(self, geom_name: str) -> str:
        img = skin_texture(self.rng, tone=self.tone)
        tex = self.spec.add_texture(name=f"{geom_name}_skin", type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                                    width=img.shape[1], height=img.shape[0], nchannel=3)
        tex.data = img.tobytes()
        mat = self.spec.add_material(name=f"{geom_name}_skin", specular=0.15, shininess=0.2)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"{geom_name}_skin"
        return mat.name


def _visual(body, skin: _Skin, name: str, **kw):
    """A hand geom: its own skin material, no collisions, light (mass only matters for gravcomp)."""
    return body.add_geom(name=name, material=skin(name), contype=0, conaffinity=0, density=300.0, **kw)


def _add_palm_and_arm(root, name: str, skin: _Skin, cfg: HandConfig) -> list[str]:
    """Palm on the mocap body; the wrist on a welded body of its own (so the segmentation
    tells it from the palm); the forearm on its own body, hinged at the wrist. Returns
    the names of the wrist and forearm bodies."""
    root.gravcomp = 1.0
    _visual(root, skin, name=f"{name}_palm", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=list(cfg.palm_half))
    x0 = -0.6 * cfg.palm_half[0]
    wrist = root.add_body(name=f"{name}_wrist_link", gravcomp=1.0)  # no joint: moves with the palm
    _visual(wrist, skin, name=f"{name}_wrist", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=[x0, 0, 0.002, x0 - 0.03, 0, 0.003], size=[0.024, 0, 0])
    forearm = root.add_body(name=f"{name}_forearm", pos=[x0 - 0.03, 0, 0.003], gravcomp=1.0)
    forearm.add_joint(name=f"{name}_wrist", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                      range=[-1.6, 0.9], damping=0.05)
    # several short capsules, not one long one: a cube texture is mapped by direction from the
    # geom's centre, which smears it into streaks along a long capsule (bad for a tracker)
    n = cfg.forearm_pieces
    x = np.linspace(0.0, -cfg.forearm_len, n + 1)
    z = np.linspace(0.0, 0.008, n + 1)
    for k in range(n):
        r = cfg.forearm_radius * (1.0 + 0.12 * k / max(n - 1, 1))  # a little thicker towards the elbow
        _visual(forearm, skin, name=f"{name}_forearm_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[x[k], 0, z[k], x[k + 1], 0, z[k + 1]], size=[r, 0, 0])
    return [wrist.name, forearm.name]


def mask_bodies(bodies: list[str], name: str = "hand") -> list[str]:
    """The hand bodies a detector prompted with "hand" segments: palm and fingers, without
    the wrist and forearm (``ARM_PARTS``). ``bodies`` as returned by :func:`add_hand`."""
    arm = {f"{name}_{part}" for part in ARM_PARTS}
    return [b for b in bodies if b not in arm]


def thumb_frame(cfg: HandConfig = HandConfig()) -> tuple[list, float]:
    """(quat, full-grip angle) of the thumb's root frame in the hand frame.

    Its x axis is ``thumb_open`` and its z axis the hinge axis that swings x
    onto ``thumb_closed`` (their normalised cross product); the full-grip
    angle is the angle between the two directions.
    """
    a = np.asarray(cfg.thumb_open, float) / np.linalg.norm(cfg.thumb_open)
    b = np.asarray(cfg.thumb_closed, float) / np.linalg.norm(cfg.thumb_closed)
    n = np.cross(a, b) / np.linalg.norm(np.cross(a, b))
    R = np.stack([a, np.cross(n, a), n], axis=1)  # columns: the frame's x, y, z in the hand frame
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.flatten())
    return list(quat), float(np.arccos(np.clip(a @ b, -1, 1)))


def _add_finger(root, name, finger, skin, cfg, base, quat, lengths, radius) -> list[str]:
    """Two phalanges, each a body with a hinge at its root and a capsule along its +x.

    Fingers bend about their +y (towards the palm); the thumb about the z of
    its root frame (:func:`thumb_frame`), which swings it under the palm.
    """
    thumb = finger == "thumb"
    axis = [0, 0, 1] if thumb else [0, 1, 0]
    names, parent, pos = [], root, list(base)
    for k, length in enumerate(lengths, start=1):
        body = parent.add_body(name=f"{name}_{finger}_{k}", pos=pos, quat=quat if k == 1 else [1, 0, 0, 0])
        body.gravcomp = 1.0
        body.add_joint(name=f"{name}_{finger}_{k}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis,
                       range=[-0.2, 2.2], damping=0.05)
        r = radius * (0.92 if k == 2 else 1.0)
        _visual(body, skin, name=f"{name}_{finger}_{k}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0, 0, 0, length - r, 0, 0], size=[r, 0, 0])
        names.append(body.name)
        parent, pos = body, [length, 0, 0]
    parent.add_site(name=f"{name}_{finger}_tip", pos=[lengths[-1], 0, 0], size=[0.004, 0, 0], group=4)
    if finger == "index":
        # the one collidable geom, off by default: a pad at the index fingertip for pressing
        parent.add_geom(name=f"{name}_press_pad", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0],
                        pos=[lengths[-1] - radius, 0, 0], contype=0, conaffinity=0, material=f"{parent.name}_skin",
                        density=300.0, condim=3, friction=[1.0, 0.005, 0.0001])
    return names


# ------------------------------------------------------------------ pose helpers
def finger_angles(curl, cfg: HandConfig = HandConfig()) -> dict:
    """Hinge angle (rad) of every finger joint, ``"<finger>_<k>" -> angle``.

    ``curl`` is the closure in [0, 1] of each finger (index, middle, ring,
    little, thumb), or one number for all: 0 is an open hand, 1 a fist. The
    two phalanges of a finger bend together: angle_k = curl * curl_max[k].
    """
    curl = np.broadcast_to(np.asarray(curl, dtype=float), (len(FINGERS),))
    if not np.all(np.isfinite(curl)) or curl.min() < 0.0 or curl.max() > 1.0:
        raise ValueError(f"curl must be numbers in [0, 1] (one, or one per finger of {FINGERS}), got {curl}")
    angles = {}
    for c, finger in zip(curl, FINGERS):
        limits = (thumb_frame(cfg)[1], cfg.thumb_flex) if finger == "thumb" else cfg.curl_max
        for k, hi in enumerate(limits, start=1):
            angles[f"{finger}_{k}"] = float(c * hi)
    return angles


def set_fingers(model: mujoco.MjModel, data: mujoco.MjData, name: str, curl) -> None:
    """Write the finger joints of hand ``name`` for ``curl`` (``qpos``; ``qvel`` zeroed)."""
    for joint, angle in finger_angles(curl).items():
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_{joint}")
        if jid < 0:
            raise KeyError(f"model has no hand named {name!r} (joint {name}_{joint} not found)")
        data.qpos[model.jnt_qposadr[jid]] = angle
        data.qvel[model.jnt_dofadr[jid]] = 0.0


def set_wrist(model: mujoco.MjModel, data: mujoco.MjData, name: str, hand_quat, elevation: float) -> float:
    """Bend the wrist so the forearm rises towards the shoulder at ``elevation`` rad.

    With the palm pitched down by theta (fingertips below the wrist), a wrist
    angle w tilts the forearm to an elevation of theta + w above the
    horizontal, so w = elevation - theta (clipped to the joint range).
    Returns w.
    """
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(hand_quat, float))
    theta = float(np.arcsin(np.clip(-R[6], -1, 1)))  # -(z component of the hand's x axis)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_wrist")
    if jid < 0:
        raise KeyError(f"model has no hand named {name!r} (joint {name}_wrist not found)")
    w = float(np.clip(elevation - theta, *model.jnt_range[jid]))
    data.qpos[model.jnt_qposadr[jid]] = w
    data.qvel[model.jnt_dofadr[jid]] = 0.0
    return w


def set_press_contact(model: mujoco.MjModel, name: str, on: bool) -> None:
    """Switch collisions of the index fingertip pad ``<name>_press_pad`` on or off."""
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{name}_press_pad")
    if gid < 0:
        raise KeyError(f"model has no hand named {name!r} (geom {name}_press_pad not found)")
    model.geom_contype[gid] = model.geom_conaffinity[gid] = 1 if on else 0
    body = model.geom_bodyid[gid]  # the collision broadphase reads the body-level OR of its geoms
    geoms = model.geom_bodyid == body
    model.body_contype[body] = np.bitwise_or.reduce(model.geom_contype[geoms])
    model.body_conaffinity[body] = np.bitwise_or.reduce(model.geom_conaffinity[geoms])


def mocap_index(model: mujoco.MjModel, name: str) -> int:
    """Row of ``data.mocap_pos`` / ``data.mocap_quat`` that drives hand ``name``."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0 or model.body_mocapid[bid] < 0:
        raise KeyError(f"model has no mocap hand body named {name!r}")
    return int(model.body_mocapid[bid])
