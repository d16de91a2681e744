"""A world = the compiled scene + one randomised layout + the camera renderer.

    world = build_world(seed=3, task="red_cube_on_plate")   # robot (WidowX) by default
    world = build_world(seed=3, task="push_button", embodiment="human")
    obs = world.render()           # rgb (H, W, 3) uint8, depth (H, W) float32 m, seg_body (H, W) int16
    uv, z = world.project(points)  # world points (N, 3) -> pixels (N, 2) and camera depth (N,)
    world.step(action)             # robot: execute one 5 Hz delta-EE action (see ik.py)
    world.step()                   # human: physics only (the demonstrator moves the mocap hand)

Speed: the MjModel of each embodiment is compiled once per process and
shared by every world (treat ``world.model`` as read-only); absent objects
are parked out of sight, so a layout lives entirely in ``world.data``. The
offscreen renderer for each (model, image size) is cached too, so
``build_world`` costs a few milliseconds after the first call (no
recompilation, no new GL context; most of it is 0.1 s of settling physics).
``world.close()`` drops the world's data; ``close_renderers()`` frees all
GL contexts. Import ``minimotovla.sim`` before ``mujoco`` (or set
``MUJOCO_GL=egl`` yourself) so that headless rendering is selected.

The robot starts each episode in a random top-down pose above the table
(``_reset_arm``), fingers open. ``world.t`` counts control steps;
``world.history`` (``history.py``) records what the episode did so far (the
button's presses and holds, how high objects rose, the wiping distance), for
the checks that are about how a task was done.

Camera: ``K`` (3, 3) intrinsics with pixel centres at integer coordinates;
``T_world_cam`` (4, 4) camera-to-world in OpenCV axes (x right, y down, z
forward). ``depth`` is the z-coordinate in that camera frame (metres), the
same ``z`` that ``project`` returns. ``seg_body[v, u]`` is the body id
(index into ``body_names``) of the geom seen at pixel (u, v), -1 for none.
"""
from __future__ import annotations

import os
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from ..geometry import matrix_to_rpy, project_world, rpy_to_matrix, yaw_quat  # noqa: E402
from . import arm, ik, scene  # noqa: E402
from .history import History  # noqa: E402
from .render import CameraRenderer  # noqa: E402
from .tasks import get_task  # noqa: E402

EMBODIMENTS = ("robot", "human")
CONTROL_HZ = 5.0  # control (and video) rate, as in Bridge
TIMESTEP = 0.004  # physics step (s); implicitfast is stable here at 4 ms
DEFAULT_IMAGE_SIZE = (160, 160)  # (H, W) of rendered frames (the classroom datasets use the same)
P_OPTIONAL = 0.5  # probability that each non-task object is on the table
SLIDE_LANE = 0.14  # m in front of a slid cube (away from the robot) that no other object may take

_MODELS: dict[tuple, tuple] = {}  # (embodiment, Menagerie root) -> (MjModel, embodiment body names)
_RENDERERS: dict[tuple, CameraRenderer] = {}  # (pid, embodiment, H, W) -> renderer


def compile_model(embodiment: str = "robot"):
    """(MjModel, embodiment body names) for ``embodiment``; compiled once per process."""
    if embodiment not in EMBODIMENTS:
        raise ValueError(f"embodiment must be one of {EMBODIMENTS}, got {embodiment!r}")
    key = (embodiment, str(arm.find_menagerie() or ""))
    if key not in _MODELS:
        spec = mujoco.MjSpec()
        spec.modelname = f"minimotovla_{embodiment}"
        spec.compiler.degree = False  # all angles in radians
        spec.option.timestep = TIMESTEP
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        scene.add_table_and_camera(spec)
        scene.add_objects(spec)
        if embodiment == "robot":
            bodies = arm.add_arm(spec, base_pos=scene.BASE_POS)
        else:
            from .hand import add_hand
            bodies = add_hand(spec, "hand")
        with warnings.catch_warnings():  # Menagerie is attached with an empty prefix (same names) on purpose
            warnings.filterwarnings("ignore", message="Attaching a spec with an empty prefix")
            _MODELS[key] = (spec.compile(), list(bodies))
    return _MODELS[key]


def _renderer(embodiment: str, model, H: int, W: int) -> CameraRenderer:
    key = (os.getpid(), id(model), H, W)
    if key not in _RENDERERS:
        _RENDERERS[key] = CameraRenderer(model, scene.CAMERA_NAME, H, W)
    return _RENDERERS[key]


def close_renderers() -> None:
    """Free every cached offscreen renderer (GL context) of this process."""
    for key in [k for k in _RENDERERS if k[0] == os.getpid()]:
        _RENDERERS.pop(key).close()


def build_world(seed: int, task: str | None = None, embodiment: str = "robot",
                image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, p_optional: float = P_OPTIONAL) -> World:
    """A randomised scene for ``seed``: the task's objects always, others with
    probability ``p_optional``; the robot starts in a random top-down pose."""
    H, W = (int(s) for s in image_size)
    if not (16 <= H <= scene.OFFSCREEN and 16 <= W <= scene.OFFSCREEN):
        raise ValueError(f"image_size must be (H, W) with 16 <= H, W <= {scene.OFFSCREEN}, got {image_size}")
    model, bodies = compile_model(embodiment)
    return World(model, bodies, int(seed), get_task(task) if task else None, embodiment, (H, W), p_optional)


def _hand_mask_bodies(bodies: list[str]) -> list[str]:
    from .hand import mask_bodies
    return mask_bodies(bodies)


class World:
    """One scene: MjModel (shared), MjData (own), layout, camera, renderer."""

    def __init__(self, model, embodiment_bodies, seed, task, embodiment, image_size, p_optional):
        self.model, self.data = model, mujoco.MjData(model)
        self.seed, self.task, self.embodiment, self.image_size = seed, task, embodiment, image_size
        self.drawn_bodies = list(embodiment_bodies)  # every body of the arm or hand (the viewer draws them)
        # the bodies that touch things: the whole arm + gripper, or the hand's palm and fingers (hand.py)
        self.embodiment_bodies = self.drawn_bodies if self.is_robot else _hand_mask_bodies(self.drawn_bodies)
        # the bodies of the mask lifting samples: the gripper (arm.GRIPPER_BODIES), or the hand's palm and fingers
        self.mask_bodies = ([b for b in self.drawn_bodies if b in arm.GRIPPER_BODIES] if self.is_robot
                            else list(self.embodiment_bodies))
        self.rng = np.random.default_rng(seed)
        self.body_names = [model.body(i).name or "world" for i in range(model.nbody)]
        self.T_world_base = np.eye(4)
        self.T_world_base[:3, 3] = scene.BASE_POS
        self.n_substeps = int(round(1.0 / (CONTROL_HZ * TIMESTEP)))
        self._ik_data = mujoco.MjData(model)
        self._button_qadr = model.jnt_qposadr[model.joint("button_travel").id]
        self._arm_qadr = [model.jnt_qposadr[model.joint(j).id] for j in arm.ARM_JOINTS] if self.is_robot else []
        required = task.objects if task else []
        lane = SLIDE_LANE if task is not None and task.kind == "slide" else 0.0  # the slid cube's path stays clear
        self.layout = scene.sample_layout(self.rng, required, p_optional, lane=lane)
        self.objects = {name: name for name in self.layout}
        self._place_objects()
        if self.is_robot:
            self._reset_arm()
        mujoco.mj_forward(model, self.data)
        self.settle()
        self.history = History(self)  # what the episode did so far (history.py)
        self.t = 0  # control steps taken

    # ------------------------------------------------------------ layout
    @property
    def is_robot(self) -> bool:
        return self.embodiment == "robot"

    def _place_objects(self) -> None:
        for i, name in enumerate(scene.OBJECTS):
            info = scene.OBJECTS[name]
            if name in self.layout:
                x, y, yaw = self.layout[name]
                pos = np.array([x, y, info.height if info.kind == "free" else 0.0])
            else:
                pos, yaw = scene.parking_spot(i) + [0, 0, info.height if info.kind == "free" else 0], 0.0
            self.set_object_pose(name, pos, yaw_quat(yaw), forward=False)

    def set_object_pose(self, name: str, pos, quat, forward: bool = True) -> None:
        """Place a free object (its free joint, velocity zeroed) or a static one (its
        mocap body); ``forward`` recomputes poses and contacts (``mj_forward``)."""
        body = self.model.body(name)
        if self.model.body_mocapid[body.id] >= 0:
            self.data.mocap_pos[self.model.body_mocapid[body.id]] = pos
            self.data.mocap_quat[self.model.body_mocapid[body.id]] = quat
        else:
            joint = self.model.joint(f"{name}_joint")
            adr, vadr = self.model.jnt_qposadr[joint.id], self.model.jnt_dofadr[joint.id]
            self.data.qpos[adr:adr + 7] = np.concatenate([pos, quat])
            self.data.qvel[vadr:vadr + 6] = 0.0
        if forward:
            mujoco.mj_forward(self.model, self.data)

    def _reset_arm(self) -> None:
        """Random top-down start pose above the workspace, fingers open."""
        for j, v in arm.HOME.items():
            self.data.qpos[self.model.jnt_qposadr[self.model.joint(j).id]] = v
        start = np.array([0.22, 0.0, 0.19]) + self.rng.uniform([-0.03, -0.06, -0.02], [0.03, 0.06, 0.03])
        R = rpy_to_matrix([0.0, 0.0, self.rng.uniform(-0.3, 0.3)])
        res = self.solve_ik(start, R)
        if not res.ok:
            raise ik.IKError(f"start pose {start} unreachable (error {res.pos_err * 1000:.1f} mm)")
        self.data.qpos[self._arm_qadr] = res.qpos
        self.data.ctrl[:6] = res.qpos
        self._set_fingers(arm.FINGER_RANGE[1])

    def _set_fingers(self, x: float) -> None:
        for name, sign in (("left_finger", 1), ("right_finger", -1)):
            self.data.qpos[self.model.jnt_qposadr[self.model.joint(name).id]] = sign * x
        self.data.ctrl[6] = x

    def settle(self, seconds: float = 0.1) -> None:
        """Let objects come to rest (a few physics steps, controls unchanged)."""
        for _ in range(int(seconds / TIMESTEP)):
            mujoco.mj_step(self.model, self.data)

    # ------------------------------------------------------------ state
    def body_pose(self, name: str):
        """(pos (3,), quat wxyz (4,)) of body ``name`` in the world."""
        try:
            bid = self.model.body(name).id
        except KeyError:
            raise KeyError(f"no body named {name!r}; bodies: {', '.join(self.body_names)}") from None
        return self.data.xpos[bid].copy(), self.data.xquat[bid].copy()

    @property
    def free_objects(self) -> list[str]:
        """The objects on the table that can move (cubes, the can), in layout order."""
        return [o for o in self.layout if scene.OBJECTS[o].kind == "free"]

    @property
    def button_travel(self) -> float:
        """How far the button cap is pressed in (m, >= 0)."""
        return float(-self.data.qpos[self._button_qadr])

    @property
    def button_travel_max(self) -> float:
        """The deepest button travel so far this episode (m)."""
        return self.history.travel_max

    def ee_pose(self) -> np.ndarray:
        """Proprioception q (7,): pinch position and roll/pitch/yaw in the base frame, gripper closedness."""
        if not self.is_robot:
            raise ValueError("ee_pose: the human embodiment has no proprioception")
        sid = self.model.site("pinch").id
        pos = self.data.site_xpos[sid] - self.T_world_base[:3, 3]
        rpy = matrix_to_rpy(self.data.site_xmat[sid].reshape(3, 3))
        g = arm.finger_to_gripper(self.data.qpos[self.model.jnt_qposadr[self.model.joint("left_finger").id]])
        return np.concatenate([pos, rpy, [g]])

    def in_contact(self, body_a: str, bodies_b) -> bool:
        """True if any geom of ``body_a`` touches a geom of a body in ``bodies_b``."""
        a = self.model.body(body_a).id
        b = {self.model.body(n).id for n in bodies_b}
        gb = self.model.geom_bodyid
        for c in self.data.contact[: self.data.ncon]:
            pair = (gb[c.geom1], gb[c.geom2])
            if (pair[0] == a and pair[1] in b) or (pair[1] == a and pair[0] in b):
                return True
        return False

    # ------------------------------------------------------------ control
    def solve_ik(self, pos_base, R_base, strict: bool = False) -> ik.IKResult:
        """IK for the pinch site to a pose in the base frame (scratch data, current q as start).
        ``strict=True`` raises IKError for an unreachable target."""
        self._ik_data.qpos[:] = self.data.qpos
        res = ik.solve_ik(self.model, self._ik_data, "pinch", arm.ARM_JOINTS,
                          np.asarray(pos_base) + self.T_world_base[:3, 3], R_base)
        if strict and not res.ok:
            raise ik.IKError(f"target {np.round(pos_base, 3)} (base frame) is unreachable: "
                             f"closest is {res.pos_err * 1000:.1f} mm / {np.degrees(res.rot_err):.1f} deg away")
        return res

    def step(self, action=None) -> None:
        """One control period (1/5 s). Robot: execute ``action`` (7,) via IK and the
        servos (``None`` holds the current targets). Human: physics only."""
        if action is not None:
            if not self.is_robot:
                raise ValueError("step(action): the human embodiment takes no actions")
            pos, R = ik.action_target(self.ee_pose(), action)
            self.last_ik = self.solve_ik(pos, R)
            q_from, q_to = self.data.ctrl[:6].copy(), self.last_ik.qpos
            self.data.ctrl[6] = arm.gripper_to_finger(ik.clip_action(action)[6])
        ramp = max(1, self.n_substeps // 4)  # targets ramp over the first quarter, then the servos settle
        for k in range(self.n_substeps):
            if action is not None and k < ramp:
                self.data.ctrl[:6] = q_from + (q_to - q_from) * (k + 1) / ramp
            mujoco.mj_step(self.model, self.data)
            self.history.physics(-float(self.data.qpos[self._button_qadr]))
        self.history.control(self)
        self.t += 1

    # ------------------------------------------------------------ camera
    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole intrinsics of the rendered image (square pixels)."""
        H, W = self.image_size
        fovy = np.radians(self.model.cam_fovy[self.model.camera(scene.CAMERA_NAME).id])
        f = 0.5 * H / np.tan(0.5 * fovy)
        return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) camera-to-world, OpenCV axes (MuJoCo's camera y, z flipped)."""
        cid = self.model.camera(scene.CAMERA_NAME).id
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = self.data.cam_xpos[cid]
        return T

    def project(self, points_world):
        """World points (N, 3) -> (uv (N, 2) pixels, z (N,) camera depth)."""
        p = np.asarray(points_world, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {p.shape}")
        return project_world(p, self.K, self.T_world_cam)

    def render(self) -> dict:
        """rgb (H, W, 3) uint8, depth (H, W) float32 metres, seg_body (H, W) int16 (see render.py)."""
        return _renderer(self.embodiment, self.model, *self.image_size).render(self.data)

    def embodiment_mask(self, seg_body) -> np.ndarray:
        """(H, W) bool: pixels that show the gripper (``mask_bodies``), or the hand (palm and fingers, not the forearm)."""
        ids = [self.model.body(n).id for n in self.mask_bodies]
        return np.isin(seg_body, ids)

    def close(self) -> None:
        """Drop this world's data (the shared renderer stays cached; see close_renderers)."""
        self.data = None
