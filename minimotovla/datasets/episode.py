"""Episodes on disk: one compressed ``.npz`` per episode plus a ``manifest.json``.

This file is the contract between the simulator (which writes episodes), the
lifting pipeline, the datasets and the viewer (which read them).

Conventions
-----------
- Frames are recorded once per control step (``fps`` Hz, 5 Hz as in Bridge).
- World frame: MuJoCo's (z up). The robot base frame is ``T_world_base``.
- Camera frame: **OpenCV convention** (x right, y down, z forward, metres).
  ``T_world_cam`` maps camera-frame points to world points; ``K`` is the
  3x3 pinhole intrinsics of the rendered image (pixel centres at integer
  coordinates: a point projects to ``u = fx x/z + cx``).
- Quaternions are MuJoCo's ``(w, x, y, z)``.
- ``q`` (proprioception) is ``(x, y, z, roll, pitch, yaw, gripper)``: the
  pinch-site pose in the robot base frame and gripper closedness in [0, 1]
  (0 open, 1 closed). ``actions[t]`` is the 7-vector executed after frame
  ``t`` (delta xyz in metres, delta roll/pitch/yaw in radians, gripper
  closedness), so ``len(actions) == T - 1``. Human episodes have neither.
- ``seg_body[t, v, u]`` is the index into ``body_names`` of the body seen at
  pixel (u, v), or -1 for none; ``mask`` is True on what a detector of the
  embodiment segments: the gripper (``extra["mask_bodies"]``, ``sim/arm.py:
  GRIPPER_BODIES``) or the hand's palm and fingers. ``embodiment_bodies`` are
  the bodies that touch things (the whole arm and gripper, or the hand).
- Geometry for the viewer: one row per geom, posed by its body's pose.

Arrays (T frames, H x W images, B bodies, G geoms)::

    rgb        (T, H, W, 3) uint8       depth     (T, H, W) float32, metres
    mask       (T, H, W) bool           seg_body  (T, H, W) int16
    K          (3, 3) float64           T_world_cam, T_world_base (4, 4) float64
    body_pos   (T, B, 3) float64        body_quat (T, B, 4) float64
    geom_body  (G,) int32               geom_type (G,) str (box, sphere, capsule, cylinder, ellipsoid, plane)
    geom_size  (G, 3) float64           geom_pos  (G, 3), geom_quat (G, 4), geom_rgba (G, 4)
    q          (T, 7) float64 | None    actions   (T-1, 7) float64 | None

Loading checks the file before it is decompressed (every array's declared size, dtype and axes,
``ARRAY_RULES``, and the memory budget: ``datasets/npz.py``), then the type and range of every
metadata field (``META_SCHEMA``, ``datasets/schema.py``), then the shapes against each other.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..utils import BadInput, atomic_write_text, cut, read_json, safe_child
from . import schema as sc
from .npz import build_checked, load_npz, save_npz

EMBODIMENTS = ("robot", "human")
FORMAT_VERSION = 1


class EpisodeError(ValueError):
    """A missing, corrupt, truncated or inconsistent episode (file)."""


@dataclass
class Episode:
    """One recorded episode. See the module docstring for every field's meaning."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    seg_body: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray
    T_world_base: np.ndarray
    body_names: list
    body_pos: np.ndarray
    body_quat: np.ndarray
    geom_body: np.ndarray
    geom_type: list
    geom_size: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_rgba: np.ndarray
    instruction: str
    task: str
    embodiment: str
    seed: int
    success: bool
    fps: float = 5.0
    embodiment_bodies: list = field(default_factory=list)
    q: np.ndarray | None = None
    actions: np.ndarray | None = None
    extra: dict = field(default_factory=dict)  # free-form JSON-able metadata (dataset, preset, ...)

    @property
    def T(self) -> int:
        """Number of frames."""
        return int(self.rgb.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the frames."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])

    def validate(self) -> Episode:
        """Check every shape and value the contract promises; raise EpisodeError."""
        _check_shapes(self)
        _check_values(self)
        return self


_META_FIELDS = ("body_names", "geom_type", "instruction", "task", "embodiment", "seed",
                "success", "fps", "embodiment_bodies", "extra")
_OPTIONAL_ARRAYS = ("q", "actions")


def _shape_err(name, arr, expected):
    raise EpisodeError(f"episode field {name!r} has shape {tuple(np.shape(arr))}, expected {expected}")


def _check_shapes(ep: Episode) -> None:
    if ep.rgb.ndim != 4 or ep.rgb.shape[-1] != 3 or ep.rgb.dtype != np.uint8:
        raise EpisodeError(f"rgb must be (T, H, W, 3) uint8, got {ep.rgb.shape} {ep.rgb.dtype}")
    T, H, W = ep.rgb.shape[:3]
    B, G = len(ep.body_names), len(ep.geom_type)
    expected = {"depth": (T, H, W), "mask": (T, H, W), "seg_body": (T, H, W), "K": (3, 3),
                "T_world_cam": (4, 4), "T_world_base": (4, 4), "body_pos": (T, B, 3),
                "body_quat": (T, B, 4), "geom_body": (G,), "geom_size": (G, 3),
                "geom_pos": (G, 3), "geom_quat": (G, 4), "geom_rgba": (G, 4)}
    for name, shape in expected.items():
        if np.shape(getattr(ep, name)) != shape:
            _shape_err(name, getattr(ep, name), shape)
    if ep.q is not None and np.shape(ep.q) != (T, 7):
        _shape_err("q", ep.q, (T, 7))
    if ep.actions is not None and np.shape(ep.actions) != (T - 1, 7):
        _shape_err("actions", ep.actions, (T - 1, 7))


def _check_values(ep: Episode) -> None:
    if ep.embodiment not in EMBODIMENTS:
        raise EpisodeError(f"embodiment must be one of {EMBODIMENTS}, got {ep.embodiment!r}")
    if ep.T < 2:
        raise EpisodeError(f"an episode needs at least 2 frames, got {ep.T}")
    for name in ("depth", "body_pos", "body_quat", "K", "T_world_cam"):
        if not np.all(np.isfinite(getattr(ep, name))):
            raise EpisodeError(f"episode field {name!r} contains NaN or inf")
    if ep.seg_body.min() < -1 or ep.seg_body.max() >= len(ep.body_names):
        raise EpisodeError("seg_body holds indices outside body_names")
    unknown = set(ep.embodiment_bodies) - set(ep.body_names)
    if unknown:
        raise EpisodeError(f"embodiment_bodies not in body_names: {sorted(unknown)}")


def save_episode(ep: Episode, path: str | Path) -> Path:
    """Validate and write ``ep`` to ``path`` (``.npz``) atomically."""
    ep.validate()
    path = Path(path)
    meta = {name: getattr(ep, name) for name in _META_FIELDS}
    meta["seed"], meta["success"], meta["fps"] = int(ep.seed), bool(ep.success), float(ep.fps)
    meta["format_version"] = FORMAT_VERSION
    arrays = {f.name: getattr(ep, f.name) for f in fields(ep)
              if f.name not in _META_FIELDS and f.name not in _OPTIONAL_ARRAYS}
    arrays.update({k: getattr(ep, k) for k in _OPTIONAL_ARRAYS if getattr(ep, k) is not None})
    arrays["mask"] = np.asarray(ep.mask, dtype=bool)
    arrays["seg_body"] = np.asarray(ep.seg_body, dtype=np.int16)
    arrays["depth"] = np.asarray(ep.depth, dtype=np.float32)
    return save_npz(path, meta, arrays)


GEOM_TYPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid", "plane")
SEED_MAX = 2**63 - 1
NAMES = sc.list_of(sc.text(nonempty=True))
# the metadata of an episode file: every field's type and range (datasets/schema.py)
META_SCHEMA = {"body_names": NAMES, "geom_type": sc.list_of(sc.text(GEOM_TYPES)),
               "instruction": sc.text(nonempty=True), "task": sc.text(nonempty=True),
               "embodiment": sc.text(EMBODIMENTS), "seed": sc.integer(0, SEED_MAX), "success": sc.flag,
               "fps": sc.number(0, 1000, low_open=True), "embodiment_bodies": NAMES, "extra": sc.obj,
               "format_version": sc.integer(FORMAT_VERSION, FORMAT_VERSION)}
EXTRA_SCHEMA = {"dataset": sc.text(), "objects": NAMES, "mask_bodies": NAMES}  # the keys of extra that are read
FLOAT = "fiu"  # a number: float, or int where a writer used ints
# the arrays: (dtype kinds, number of axes), checked from the .npy headers before decompressing (datasets/npz.py)
ARRAY_RULES = {"rgb": ("u", 4), "depth": (FLOAT, 3), "mask": ("b", 3), "seg_body": ("iu", 3), "K": (FLOAT, 2),
               "T_world_cam": (FLOAT, 2), "T_world_base": (FLOAT, 2), "body_pos": (FLOAT, 3),
               "body_quat": (FLOAT, 3), "geom_body": ("iu", 1), "geom_size": (FLOAT, 2), "geom_pos": (FLOAT, 2),
               "geom_quat": (FLOAT, 2), "geom_rgba": (FLOAT, 2), "q": (FLOAT, 2), "actions": (FLOAT, 2)}


def check_meta(meta: dict, path) -> dict:
    """The metadata of episode file ``path`` against :data:`META_SCHEMA`; EpisodeError naming the field."""
    where = f"episode file {path}"
    sc.check_fields(meta, META_SCHEMA, EpisodeError, where)
    sc.check_fields(meta.get("extra", {}), EXTRA_SCHEMA, EpisodeError, f"{where}: extra")
    return meta


def load_episode(path: str | Path) -> Episode:
    """Read and validate an episode file; clear EpisodeError if missing/corrupt."""
    data, meta = load_npz(path, EpisodeError, "episode", ARRAY_RULES)
    check_meta(meta, path)
    meta.pop("format_version", None)
    missing = [f.name for f in fields(Episode)
               if f.name not in data and f.name not in meta and f.name not in _OPTIONAL_ARRAYS]
    if missing:
        raise EpisodeError(f"episode file {path} lacks fields {missing}")
    return build_checked(Episode, data, meta, EpisodeError, "episode", path)


def load_scene(path: str | Path, seed: int | None = None) -> dict:
    """Only where the bodies are (``body_names``, ``body_pos`` (T, B, 3)), the camera (``K``, ``T_world_cam``)
    and the ``image_size`` (H, W) of an episode file, its images not decompressed (box centres,
    ``sim/boxes.py``). ``seed``: the episode must have this seed (as :func:`load_frames`)."""
    from .npz import array_shapes

    data, meta = load_npz(path, EpisodeError, "episode", ARRAY_RULES, only=("body_pos", "K", "T_world_cam"))
    check_meta(meta, path)
    missing = [k for k in ("body_pos", "K", "T_world_cam") if k not in data]
    rgb = array_shapes(path, EpisodeError, "episode").get("rgb")
    if missing or rgb is None or len(rgb) != 4:
        raise EpisodeError(f"episode file {path} lacks fields {missing or ['rgb']}")
    if data["body_pos"].shape != (rgb[0], len(meta["body_names"]), 3):
        raise EpisodeError(f"episode file {path}: body_pos must be (T, {len(meta['body_names'])}, 3) with T = "
                           f"{rgb[0]} frames, got {data['body_pos'].shape}")
    if data["K"].shape != (3, 3) or data["T_world_cam"].shape != (4, 4):
        raise EpisodeError(f"episode file {path}: K must be (3, 3) and T_world_cam (4, 4)")
    if seed is not None and meta.get("seed") != int(seed):
        raise EpisodeError(f"episode file {path} has seed {meta.get('seed')}, expected {seed}")
    return {**data, "body_names": list(meta["body_names"]), "image_size": (int(rgb[1]), int(rgb[2])),
            "task": meta["task"]}


def load_labels(path: str | Path) -> dict:
    """The metadata and the action labels of a labeled episode file, its images not decompressed (stage 2's
    index, ``datasets/stage2.py``): the metadata fields and ``q`` (T, 7), ``actions`` (T-1, 7), T the number of
    frames its ``rgb`` header declares. A file without labels has ``q`` and ``actions`` None."""
    from .npz import array_shapes

    data, meta = load_npz(path, EpisodeError, "episode", ARRAY_RULES, only=_OPTIONAL_ARRAYS)
    check_meta(meta, path)
    rgb = array_shapes(path, EpisodeError, "episode").get("rgb")
    if rgb is None or len(rgb) != 4:
        raise EpisodeError(f"episode file {path} lacks fields ['rgb']")
    q, actions = data.get("q"), data.get("actions")
    if q is not None and q.shape != (rgb[0], 7):
        _shape_err("q", q, (rgb[0], 7))
    if actions is not None and actions.shape != (rgb[0] - 1, 7):
        _shape_err("actions", actions, (rgb[0] - 1, 7))
    return {**meta, "q": q, "actions": actions}


# ----------------------------------------------------------------- manifests
MANIFEST = "manifest.json"


def write_manifest(folder: str | Path, rows: list[dict]) -> Path:
    """Write ``folder/manifest.json``: one row per episode (file, task, embodiment,
    seed, success, T, ...), sorted by file name, atomically."""
    folder = Path(folder)
    rows = sorted(rows, key=lambda r: r["file"])
    atomic_write_text(folder / MANIFEST, json.dumps({"episodes": rows}, indent=1))
    return folder / MANIFEST


# the fields of a manifest row that readers use (generation, lifting and the reports write more)
ROW_SCHEMA = {"task": sc.text(), "instruction": sc.text(), "embodiment": sc.text(), "dataset": sc.text(),
              "seed": sc.integer(-1, SEED_MAX), "success": sc.flag, "T": sc.integer(0, 10**7),
              "n": sc.integer(0, 10**7), "query_frame": sc.integer(0, 10**7),
              "valid_fraction": sc.number(0, 1, allow_nan=True)}


def read_manifest(folder: str | Path) -> list[dict]:
    """Rows of ``folder/manifest.json``, checked: every row a JSON object whose ``file`` is a
    plain name inside ``folder`` (no absolute path, ``..`` or symlink out), no file twice, and the
    fields of :data:`ROW_SCHEMA` it holds of the right type. Clear EpisodeErrors for a missing folder
    or file and for any bad row."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EpisodeError(f"dataset directory not found: {folder} (run `python -m minimotovla generate`)")
    if not (folder / MANIFEST).is_file():
        raise EpisodeError(f"no {MANIFEST} in {folder}: not a dataset, or generation did not finish")
    path = folder / MANIFEST
    data = read_json(path, EpisodeError, "manifest")
    rows = data.get("episodes") if isinstance(data, dict) else None
    if not isinstance(rows, list):
        raise EpisodeError(f"{path} is corrupt (no list of \"episodes\")")
    seen = set()
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or "file" not in row:
            raise EpisodeError(f"{path} is corrupt (row {i} is not an object with a \"file\")")
        sc.check_fields(row, ROW_SCHEMA, EpisodeError, f"manifest {path} row {i}")
        try:
            safe_child(folder, row["file"], f"{path} row {i}: file")
        except BadInput as exc:  # its middle cut: the name may be any JSON value of the file (300,000 zeros)
            raise EpisodeError(cut(str(exc), 1000)) from exc
        except ValueError as exc:  # a name no file system can hold: a lone surrogate ("\ud800") from the JSON
            raise EpisodeError(f"{path} row {i}: file {sc.show(row['file'])} is not a file name ({exc})") from exc
        if row["file"] in seen:
            raise EpisodeError(f"{path} lists {row['file']!r} twice")
        seen.add(row["file"])
    return rows


def load_frames(path: str | Path, seed: int | None = None) -> np.ndarray:
    """Only the RGB frames (T, H, W, 3) uint8 of an episode file (the other arrays are not
    decompressed), for batch functions. ``seed``: the episode must have this seed (a cloud
    and its episode are matched by file name; this catches a regenerated folder)."""
    data, meta = load_npz(path, EpisodeError, "episode", ARRAY_RULES, only=("rgb",))
    check_meta(meta, path)
    if "rgb" not in data:
        raise EpisodeError(f"episode file {path} lacks fields ['rgb']")
    rgb = data["rgb"]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise EpisodeError(f"episode file {path}: rgb must be (T, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if seed is not None and meta.get("seed") != int(seed):
        raise EpisodeError(f"episode file {path} has seed {meta.get('seed')}, "
                           f"expected {seed} (regenerated since it was lifted? lift again)")
    return rgb
