"""Property-based fuzzing (hypothesis) of every loader of the files the project reads.

Valid seed files are written by the project's own writers (``save_episode``, ``save_pointcloud``,
``save_predictions``, ``write_manifest``, ``save_checkpoint``), then damaged:

(a) bytes flipped anywhere (inside the deflate streams too), cut, inserted, deleted, copied over; zip
    members duplicated, dropped, renamed, added, recompressed, their ``.npy`` headers rewritten;
(b) the metadata JSON with each field (or the whole) replaced by values of other JSON types, huge numbers,
    NaN, 100,000 levels of nesting, very long strings, empty lists;
(c) array headers declaring huge shapes (a 50 KB file whose member declares 12 GB, or 3 GB within the
    memory budget): refused before the member is decompressed (``np.lib.format.read_array`` is watched);
(d) checkpoints holding wrong structures (``data=[1, 2]``, ``stats={"q": "nope"}``, ``settings=[1]``,
    widths of 10**7, NaN in ``best``, 100,000 levels of lists, a list that holds itself): one BadInput
    naming the field, nothing allocated.

The property everywhere: the loader returns, or raises its own error class (a ValueError subclass whose
message names the file) -- never zlib.error, struct.error, KeyError, TypeError, RecursionError,
MemoryError, ... -- never allocates much memory (every call runs with the address space capped
:data:`HEADROOM` above what the process already holds: a huge allocation fails the test, even one a loader
turned into its own error) and never runs past :data:`TIME_LIMIT`. ``viewer.files.npz_kind`` is called on
every damaged ``.npz`` too: None or a kind, never an exception. Table-free: a damaged ``.npz`` loads exactly
as the undamaged one or is refused, never as other data.

Examples per test: :data:`EXAMPLES` (``MINIMOTOVLA_FUZZ`` unset: small, the file runs in well under a
minute on two cores; ``MINIMOTOVLA_FUZZ=long``: 20 times more; ``MINIMOTOVLA_FUZZ=<n>``: n).
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import io
import json
import math
import os
import re
import struct
import tempfile
import warnings
import zipfile
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from minimotovla.datasets.episode import (
    Episode,
    EpisodeError,
    load_episode,
    load_frames,
    read_manifest,
    save_episode,
    write_manifest,
)
from minimotovla.datasets.pointcloud import DynamicPointCloud, PointCloudError, load_pointcloud, save_pointcloud
from minimotovla.datasets.results import ResultsError, load_predictions, save_predictions
from minimotovla.utils import MEMORY_BUDGET_ENV, BadInput, read_json
from minimotovla.viewer.files import npz_kind

_FUZZ = os.environ.get("MINIMOTOVLA_FUZZ", "").strip().lower()
BASE_EXAMPLES = 25
EXAMPLES = int(_FUZZ) if _FUZZ.isdigit() else BASE_EXAMPLES * (20 if _FUZZ == "long" else 1)
LONG = EXAMPLES > BASE_EXAMPLES  # a long run: the exhaustive tables over every member too
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,  # no .hypothesis/ folder in the checkout
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
HEADROOM = 1 << 30           # bytes a loader may allocate on top of what the process holds (the seeds are KBs)
TIME_LIMIT = 60              # seconds a loader may take on one file of a few KB (a hang fails, it does not stall)
MESSAGE_MAX = 25_000         # characters of an error message: a line naming the file, never a dump of it
DEEP = 100_000               # levels of nesting of the deepest structures
BUDGET_GB = 4.0              # the memory budget the loaders check against (utils.MEMORY_BUDGET_GB)
SEED = 7                     # the seed of the seed episode (load_frames checks it)


@pytest.fixture(autouse=True)
def _default_budget(monkeypatch):
    monkeypatch.setenv(MEMORY_BUDGET_ENV, str(BUDGET_GB))


# ------------------------------------------------------------------ the memory cap
def _vm_size() -> int:
    """Bytes of address space this process holds now (Linux)."""
    with open("/proc/self/status") as fh:
        return int(re.search(r"VmSize:\s+(\d+) kB", fh.read()).group(1)) * 1024


@contextlib.contextmanager
def capped_memory(headroom: int = HEADROOM):
    """Run the body with the address space capped ``headroom`` above what the process holds: an
    allocation of gigabytes raises MemoryError (numpy) or RuntimeError (torch) instead of succeeding.
    No cap where the platform has no RLIMIT_AS or /proc."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = _vm_size() + headroom
    except (ImportError, OSError, AttributeError, ValueError):
        yield
        return
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


class LoaderTimeout(BaseException):
    """A loader ran past :data:`TIME_LIMIT` (a BaseException: a loader's ``except Exception`` cannot hide it)."""


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT):
    """Raise LoaderTimeout in the body after ``seconds`` (main thread, where SIGALRM exists)."""
    import signal
    import threading

    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame):
        raise LoaderTimeout(f"the loader ran for more than {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def outcome(load, error: type[Exception], path: Path):
    """``load(path)`` under the memory cap and the time limit: ``(True, value)``, or ``(False, message)`` when
    it raised ``error``; any other exception propagates and fails the test (hypothesis then shrinks it)."""
    assert issubclass(error, ValueError)
    with capped_memory(), time_limit():
        try:
            return True, load(path)
        except error as exc:
            message = str(exc)
            assert not ran_out_of_memory(exc), f"the loader hit the memory cap (and called it: {message[:300]})"
    assert path.name in message, f"the error does not name the file: {message[:300]}"
    assert len(message) <= MESSAGE_MAX, f"an error message of {len(message):,} characters: {message[:300]}..."
    return False, message


def ran_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` or an exception behind it is an allocation the memory cap refused (a loader that turns
    every exception into its own error would otherwise hide that it tried to allocate gigabytes)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, MemoryError) or "can't allocate memory" in str(exc) or "Unable to allocate" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def check_kind(path: Path) -> str | None:
    """``npz_kind`` of any file: None or one of the kinds, never an exception."""
    with capped_memory(), time_limit():
        kind = npz_kind(path)
    assert kind in (None, "episode", "pointcloud", "predictions")
    return kind


@contextlib.contextmanager
def scratch():
    """A fresh folder for one example."""
    with tempfile.TemporaryDirectory(prefix="fuzz_") as folder:
        yield Path(folder)


# ------------------------------------------------------------------ seed files (the project's writers)
def tiny_episode(T: int = 2, H: int = 4, W: int = 5) -> Episode:
    rng = np.random.default_rng(0)
    names = ["world", "base_link", "cube"]
    return Episode(
        rgb=rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 1.5, (T, H, W)).astype(np.float32),
        mask=rng.random((T, H, W)) > 0.5, seg_body=rng.integers(-1, 3, (T, H, W)).astype(np.int16),
        K=np.array([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]]), T_world_cam=np.eye(4), T_world_base=np.eye(4),
        body_names=names, body_pos=rng.normal(size=(T, 3, 3)), body_quat=np.tile([1.0, 0, 0, 0], (T, 3, 1)),
        geom_body=np.array([1, 2], dtype=np.int32), geom_type=["box", "sphere"], geom_size=np.ones((2, 3)),
        geom_pos=np.zeros((2, 3)), geom_quat=np.tile([1.0, 0, 0, 0], (2, 1)), geom_rgba=np.ones((2, 4)),
        instruction="put the red cube on the plate", task="red_cube_on_plate", embodiment="robot",
        seed=SEED, success=True, embodiment_bodies=["base_link"], q=rng.normal(size=(T, 7)),
        actions=rng.normal(size=(T - 1, 7)), extra={"dataset": "labeled", "objects": ["cube"], "mask_bodies": ["cube"]})


def tiny_cloud(T: int = 3, n: int = 4) -> DynamicPointCloud:
    rng = np.random.default_rng(1)
    return DynamicPointCloud(
        points=rng.normal(size=(T, n, 3)).astype(np.float32), valid=rng.random((T, n)) > 0.3,
        tracks_2d=rng.uniform(0, 5, (T, n, 2)).astype(np.float32), query_frame=0,
        K=np.array([[10.0, 0, 2.5], [0, 10.0, 2.0], [0, 0, 1]]), T_world_cam=np.eye(4), episode="ep_00000.npz",
        task="red_cube_on_plate", instruction="put the red cube on the plate", embodiment="robot", seed=SEED,
        points_gt=rng.normal(size=(T, n, 3)).astype(np.float32),
        extra={"query_frames": [0, 1], "valid_fraction": 0.7, "dataset": "labeled", "config": {"n_points": n}})


def _written(write) -> bytes:
    """The bytes ``write(path)`` puts in a fresh file."""
    with scratch() as folder:
        path = folder / "seed.npz"
        write(path)
        return path.read_bytes()


@functools.cache
def seed_bytes(kind: str) -> bytes:
    """A valid file of ``kind``, written by the project's own writer."""
    rng = np.random.default_rng(2)
    writers = {
        "episode": lambda p: save_episode(tiny_episode(), p),
        "pointcloud": lambda p: save_pointcloud(tiny_cloud(), p),
        "predictions": lambda p: save_predictions(p, steps=[0, 2], pred_points=rng.normal(size=(2, 3, 4, 3)),
                                                  pred_q=rng.normal(size=(2, 3, 7)), model="MotoVLA (R+H)"),
    }
    return _written(writers[kind])


# a loader of .npz files: (function of the path, its error class, the kind of seed file it reads)
NPZ_LOADERS = {
    "load_episode": (load_episode, EpisodeError, "episode"),
    "load_frames": (lambda p: load_frames(p, seed=SEED), EpisodeError, "episode"),
    "load_pointcloud": (load_pointcloud, PointCloudError, "pointcloud"),
    "load_predictions": (load_predictions, ResultsError, "predictions"),
}
KINDS = ("episode", "pointcloud", "predictions")  # each damaged file goes to every loader of its kind


@functools.cache
def seed_loaded(loader: str):
    """What ``loader`` returns for its valid seed file (the reference for "loads equal")."""
    load, _, kind = NPZ_LOADERS[loader]
    with scratch() as folder:
        path = folder / "f.npz"
        path.write_bytes(seed_bytes(kind))
        return load(path)


def check_npz(kind: str, path: Path, equal: bool = False) -> dict:
    """Every loader of ``kind`` on ``path``: it returns or raises its own error, nothing else
    (:func:`outcome`); ``equal``: what it returns is exactly what it returns for the seed (table-free:
    damage in a byte nothing reads, or a refusal, never other data). And ``npz_kind``: None or a kind."""
    results = {}
    for name, (load, error, k) in NPZ_LOADERS.items():
        if k == kind:
            results[name] = ok, value = outcome(load, error, path)
            if ok and equal:
                assert same(value, seed_loaded(name)), f"{name}: a damaged file loaded as other data"
    results["npz_kind"] = check_kind(path)
    return results


def same(a, b) -> bool:
    """Deep equality of what loaders return: dataclasses, dicts, lists, arrays (values, dtype and shape)."""
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and \
            a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


# ------------------------------------------------------------------ zip anatomy
def zip_regions(blob: bytes) -> list[tuple[int, int]]:
    """(start, end) of every member's compressed data in the zip ``blob``, and of its central directory."""
    out = []
    with zipfile.ZipFile(io.BytesIO(blob)) as zf:
        for info in zf.infolist():
            name_len, extra_len = struct.unpack("<HH", blob[info.header_offset + 26:info.header_offset + 30])
            start = info.header_offset + 30 + name_len + extra_len
            out.append((start, start + info.compress_size))
        out.append((zf.start_dir, len(blob)))
    return out


def zip_members(blob: bytes) -> list[tuple[str, bytes]]:
    """(name, uncompressed bytes) of every member of the zip ``blob``, in order."""
    with zipfile.ZipFile(io.BytesIO(blob)) as zf:
        return [(info.filename, zf.read(info)) for info in zf.infolist()]


def write_zip(path: Path, members, compression=zipfile.ZIP_DEFLATED) -> Path:
    """A zip of ``members`` (name, bytes) as given: names twice included."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Duplicate name": that is the point
        with zipfile.ZipFile(path, "w", compression) as zf:
            for name, data in members:
                zf.writestr(name, data)
    return path


def npy_bytes(header: str, payload: bytes = b"", version: tuple = (1, 0)) -> bytes:
    """A ``.npy`` file with the header text ``header`` (any text: that is the point) and ``payload``."""
    text = header.encode("latin1", "replace")
    prefix = 8 + (2 if version[0] < 2 else 4)
    pad = -(prefix + len(text) + 1) % 64
    text += b" " * pad + b"\n"
    size = struct.pack("<H", len(text) % 65536) if version[0] < 2 else struct.pack("<I", len(text))
    return b"\x93NUMPY" + bytes(version) + size + text + payload


def npy_header_text(shape, dtype, fortran: bool = False) -> str:
    return repr({"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": fortran, "shape": tuple(shape)})


def npy_payload(data: bytes) -> bytes:
    """The array bytes after the header of the ``.npy`` file ``data`` (b"" if it has no valid header)."""
    fp = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(fp)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        read(fp)
    except Exception:  # noqa: BLE001 -- a header an earlier mutation rewrote: ValueError, TokenError, ...
        return b""
    return data[fp.tell():]


# ------------------------------------------------------------------ strategies
@st.composite
def damaged_bytes(draw, blob: bytes) -> bytes:
    """``blob`` with 1..3 byte-level mutations: a byte flipped anywhere or inside a member's compressed
    stream (or the central directory), the file cut, bytes inserted, deleted, or a chunk copied over."""
    regions = zip_regions(blob)
    data = bytearray(blob)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(("flip", "flip_stream", "flip_stream", "truncate", "insert", "delete", "copy")))
        n = len(data)
        if n == 0:
            data += draw(st.binary(min_size=1, max_size=64))
            continue
        if op == "flip":
            i = draw(st.integers(0, n - 1))
            data[i] ^= draw(st.integers(1, 255))
        elif op == "flip_stream":
            start, end = draw(st.sampled_from(regions))
            if start < min(end, n):
                i = draw(st.integers(start, min(end, n) - 1))
                data[i] ^= draw(st.integers(1, 255))
        elif op == "truncate":
            del data[draw(st.integers(0, n - 1)):]
        elif op == "insert":
            i = draw(st.integers(0, n))
            data[i:i] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete":
            i = draw(st.integers(0, n - 1))
            del data[i:i + draw(st.integers(1, 64))]
        else:  # copy a chunk over another place (a duplicated header, a repeated stream)
            i, j, k = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1)), draw(st.integers(1, 256))
            data[j:j + k] = data[i:i + k]
    return bytes(data)


MEMBER_NAMES = st.one_of(st.sampled_from(["rgb.npy", "meta_json.npy", "q.npy", "points.npy", "steps.npy", "x.npy",
                                          "rgb", "meta_json.npz", "../rgb.npy", "/abs.npy", "a/b.npy", ".npy",
                                          "data.pkl", "rgb.npy\x00.txt"]),
                         st.text(max_size=12).map(lambda s: s + ".npy"), st.text(max_size=12),
                         ).filter(lambda s: s.split("\x00")[0] != "")  # zipfile cuts a name at NUL; "" it cannot write
DESCRS = st.one_of(st.sampled_from(["<f8", ">f8", "<f4", "|u1", "|b1", "<i2", "<U5", "<U0", "|O", "|V8", "<M8[s]",
                                    "<c16", "|S3", "<f9", "", "x"]),
                   st.just([("a", "<f8")]), st.just(("<f8", (3,))), st.text(max_size=6))
SHAPES = st.one_of(st.lists(st.integers(-2, 10**12), max_size=5).map(tuple), st.just(()),
                   st.sampled_from([(-1,), (10**30,), (2**63,), "x", None, [3, 3], (3.5,), ((3,),)]))


@st.composite
def npy_headers(draw) -> str:
    """The text of a ``.npy`` header: the three keys with values of any kind, or anything at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.sampled_from(["", "{", "(" * 5000 + ")" * 5000, "[" * 300 + "]" * 300, "{'descr': '<f8'}",
                                     "{'descr': '<f8', 'fortran_order': False, 'shape': (3,), 'x': 1}",
                                     "__import__('os')", "{'descr': '<f8', 'fortran_order': False, 'shape': (3,)"]))
    d = {"descr": draw(DESCRS), "fortran_order": draw(st.sampled_from([False, True, 1, None, "no"])),
         "shape": draw(SHAPES)}
    return repr(d)


@st.composite
def rezipped(draw, blob: bytes) -> tuple[list, int]:
    """The members of the zip ``blob`` after 1..3 structural mutations (duplicated, dropped, renamed,
    added, an object array, a rewritten ``.npy`` header, more members than a file of ours holds,
    reordered), and the compression to write them with."""
    members = zip_members(blob)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(("duplicate", "drop", "rename", "add", "object", "header", "header", "many",
                                   "order", "version")))
        i = draw(st.integers(0, max(len(members) - 1, 0)))
        if not members and op not in ("add", "many"):
            op = "add"
        if op == "duplicate":
            other = members[draw(st.integers(0, len(members) - 1))][1]
            members.insert(draw(st.integers(0, len(members))), (members[i][0], draw(st.sampled_from([members[i][1], other]))))
        elif op == "drop":
            del members[i]
        elif op == "rename":
            members[i] = (draw(MEMBER_NAMES), members[i][1])
        elif op == "add":
            content = draw(st.one_of(st.binary(max_size=64), npy_headers().map(npy_bytes)))
            members.insert(draw(st.integers(0, len(members))), (draw(MEMBER_NAMES), content))
        elif op == "object":
            buf = io.BytesIO()
            np.save(buf, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
            members[i] = (members[i][0], buf.getvalue())
        elif op == "header":
            payload = npy_payload(members[i][1])
            cut = draw(st.integers(0, len(payload)))
            members[i] = (members[i][0], npy_bytes(draw(npy_headers()), payload[:cut] if draw(st.booleans()) else payload,
                                                   draw(st.sampled_from([(1, 0), (2, 0), (3, 0), (1, 1)]))))
        elif op == "many":
            members += [(f"extra_{k}.npy", members[k % len(members)][1] if members else b"") for k in range(70)]
        elif op == "order":
            members = draw(st.permutations(members))
        else:  # a .npy format version numpy never writes for these arrays
            data = members[i][1]
            if data[:6] == b"\x93NUMPY":
                members[i] = (members[i][0], data[:6] + bytes(draw(st.sampled_from([(3, 0), (0, 9), (255, 255)]))) + data[8:])
    compression = draw(st.sampled_from([zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA]))
    return members, compression


HUGE_INTS = (10**400, -(10**400), 2**63, 2**64, -(2**63) - 1, 10**18)
JSON_LEAVES = st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from(HUGE_INTS),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                        st.sampled_from(["", "robot", "human", "box", "metric", "\ud800", "x" * 20_000]))
JSON_VALUES = st.recursive(JSON_LEAVES, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                                st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                           max_leaves=12)

# JSON text json.dumps cannot write or that readers must refuse: 100,000 levels of nesting, numbers beyond
# a float or beyond Python's 4,300 digits, NaN/Infinity literals, strings over the limits, a lone surrogate
RAW_SPECIALS = (
    "[" * DEEP + "]" * DEEP,
    '{"a":' * DEEP + "0" + "}" * DEEP,
    "[" * 990 + "]" * 990,
    "1e999", "-1e999", "NaN", "Infinity", "-Infinity", "1" * 5_000, "9" * 4_000, "-0", "1.0", "0.0",
    '"' + "x" * 20_000 + '"', '"' + "x" * 1_100_000 + '"', '"\\ud800"', '"\\u0000"',
    "[]", "{}", '""', "null", "true", "[" + "0," * 100_000 + "0]", '[""]', '[null]', '[{}]',
)
RAW = "@@RAW@@"  # placeholder: json.dumps writes it, then the raw text replaces it


def field_paths(record, depth: int = 2) -> list[tuple]:
    """Paths (keys and list indices) to every value of ``record`` down to ``depth`` levels."""
    out = []
    items = record.items() if isinstance(record, dict) else enumerate(record) if isinstance(record, list) else ()
    for key, value in items:
        out.append((key,))
        if depth > 1:
            out += [(key, *rest) for rest in field_paths(value, depth - 1)]
    return out


def replaced(record, path: tuple, value):
    """A deep copy of ``record`` with the value at ``path`` set to ``value`` (``path=()``: ``value`` itself)."""
    if not path:
        return value
    out = copy.deepcopy(record)
    here = out
    for key in path[:-1]:
        here = here[key]
    here[path[-1]] = value
    return out


def json_with(record, path: tuple, raw: str) -> str:
    """``record`` as JSON text with the value at ``path`` replaced by the raw JSON text ``raw``."""
    return json.dumps(replaced(record, path, RAW)).replace(json.dumps(RAW), raw, 1)


@st.composite
def json_replacement(draw, record, extra_paths=()) -> tuple[tuple, str]:
    """(path, JSON text of ``record``) with one field, a nested one, a new one or the whole replaced by a
    value of another JSON type, a huge number, NaN, deep nesting, a long string, an empty list, ..."""
    path = draw(st.sampled_from([(), ("unknown_field",), *field_paths(record), *extra_paths]))
    if draw(st.booleans()):
        raw = draw(st.sampled_from(RAW_SPECIALS))
    else:
        raw = json.dumps(draw(JSON_VALUES))  # NaN and Infinity as json.dumps writes them
    return path, json_with(record, path, raw)


# ------------------------------------------------------------------ npz files rebuilt from a seed
@functools.cache
def _seed_parts(kind: str) -> tuple[tuple, str]:
    """((name, .npy bytes) of every array, metadata JSON text) of the seed file of ``kind``."""
    members = zip_members(seed_bytes(kind))
    meta = np.load(io.BytesIO(dict(members)["meta_json.npy"]), allow_pickle=False)
    return tuple((n, d) for n, d in members if n != "meta_json.npy"), str(meta)


def seed_arrays(kind: str) -> tuple[tuple, dict]:
    """(the arrays as .npy members, the metadata) of the seed file of ``kind``."""
    arrays, meta = _seed_parts(kind)
    return arrays, json.loads(meta)


def write_npz(path: Path, meta_text: str, arrays: tuple) -> Path:
    """An ``.npz`` as ``datasets/npz.py`` writes it (the seed's arrays), with the metadata JSON text as given."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(meta_text), allow_pickle=False)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        zf.writestr("meta_json.npy", buf.getvalue())
        for name, data in arrays:
            zf.writestr(name, data)
    return path


EXTRA_PATHS = {"episode": [("extra", k) for k in ("dataset", "objects", "mask_bodies")] + [("format_version",)],
               "pointcloud": [("extra", k) for k in ("config", "episode_path", "query_frames", "source_stamp",
                                                      "alive_fraction", "mask_iou_mean")],
               "predictions": [("model",)]}


# ================================================================== (a) bytes and zip structure
@pytest.mark.parametrize("loader", sorted(NPZ_LOADERS))
def test_npz_seed_files_load(loader, tmp_path):
    """The seeds are valid: every damage below starts from a file its loaders read."""
    path = tmp_path / "f.npz"
    path.write_bytes(seed_bytes(NPZ_LOADERS[loader][2]))
    ok, value = outcome(NPZ_LOADERS[loader][0], NPZ_LOADERS[loader][1], path)
    assert ok, value
    assert check_kind(path) == {"predictions": None}.get(NPZ_LOADERS[loader][2], NPZ_LOADERS[loader][2])


@pytest.mark.parametrize("kind", KINDS)
@FUZZ
@given(data=st.data())
def test_npz_byte_damage_loads_equal_or_raises_only_the_loaders_error(kind, data):
    """(a) bytes flipped (anywhere, inside the deflate streams, in the zip directory), the file cut, bytes
    inserted, deleted or copied over. Table-free: each loader returns exactly what it returns for the
    undamaged file (a byte nothing reads: a time stamp, bytes before the zip) or raises its own error."""
    blob = data.draw(damaged_bytes(seed_bytes(kind)))
    with scratch() as folder:
        path = folder / "f.npz"
        path.write_bytes(blob)
        check_npz(kind, path, equal=True)


@pytest.mark.parametrize("kind", KINDS)
@FUZZ
@given(data=st.data())
def test_npz_zip_structure_damage_raises_only_the_loaders_error(kind, data):
    """(a) members duplicated, dropped, renamed, added, pickled, 70 more; ``.npy`` headers rewritten with
    any descr / shape / order / version; recompressed (stored, deflate, bzip2, lzma)."""
    members, compression = data.draw(rezipped(seed_bytes(kind)))
    with scratch() as folder:
        check_npz(kind, write_zip(folder / "f.npz", members, compression))


@pytest.mark.parametrize("kind", KINDS)
def test_npz_duplicated_members_are_refused(kind):
    """Each member duplicated in turn (same content or another's): refused, never one of the two read."""
    members = zip_members(seed_bytes(kind))
    with scratch() as folder:
        for i, (name, _) in enumerate(members):
            for content in (members[i][1], members[i - 1][1]):
                path = write_zip(folder / "f.npz", [*members, (name, content)])
                for (ok, message) in [v for k, v in check_npz(kind, path).items() if k != "npz_kind"]:
                    assert not ok and "once" in message, message
                assert check_kind(path) is None


# headers numpy's parser trips on in different ways: unclosed brackets (tokenize.TokenError), nesting
# beyond the parser's limit, a header longer than numpy's 10,000 bytes, keys missing or extra, odd values
NPY_HEADER_SPECIALS = ("", "{", "(", "[", "'", '"""', "\\", "{'descr': '<f8', 'fortran_order': False, 'shape': (3,)",
                       "{" * 300, "(" * 300 + ")" * 300, "(" * 5_000 + ")" * 5_000, " " * 20_000,
                       "{'descr': '<f8'}", "{'descr': '<f8', 'fortran_order': False, 'shape': (3,), 'x': 1}",
                       "{'descr': '|O', 'fortran_order': False, 'shape': (1,)}", "__import__('os').getcwd()",
                       "{'descr': '<f8', 'fortran_order': False, 'shape': (-1,)}",
                       "{'descr': '<f8', 'fortran_order': False, 'shape': (2**70,)}",
                       "{'descr': [('a', '<f8', (10**9,))], 'fortran_order': False, 'shape': ()}",
                       "{'descr': '<f8', 'fortran_order': 'yes', 'shape': (1,)}", "\xff\xfe\x00", "1e999", "None")


@pytest.mark.parametrize("kind", KINDS)
def test_npz_npy_header_specials(kind):
    """Every special header text in the metadata's member and an array's (every member in a long run), in
    .npy versions 1.0 and 2.0 and one numpy never writes: only the loaders' own errors."""
    members = zip_members(seed_bytes(kind))
    with scratch() as folder:
        for i, (name, data) in enumerate(members):
            if not LONG and i > 1:
                continue
            for header in NPY_HEADER_SPECIALS:
                for version in ((1, 0), (2, 0), (3, 0)):
                    damaged = [*members[:i], (name, npy_bytes(header, npy_payload(data), version)), *members[i + 1:]]
                    check_npz(kind, write_zip(folder / "f.npz", damaged))


# ================================================================== (b) the metadata JSON
@pytest.mark.parametrize("kind", KINDS)
@FUZZ
@given(data=st.data())
def test_npz_metadata_damage_raises_only_the_loaders_error(kind, data):
    """(b) one field of the metadata (a nested one, a new one, the whole) replaced by a value of another
    JSON type, a huge number, NaN, deep nesting, a long string, an empty list, ..."""
    arrays, meta = seed_arrays(kind)
    _, text = data.draw(json_replacement(meta, EXTRA_PATHS[kind]))
    with scratch() as folder:
        check_npz(kind, write_npz(folder / "f.npz", text, arrays))


@pytest.mark.parametrize("kind", KINDS)
def test_npz_every_metadata_field_replaced_by_every_special(kind):
    """Not left to chance: every field of the seed's metadata (and the whole) replaced by every
    special of :data:`RAW_SPECIALS` -- 100,000 levels of nesting, 1e999, NaN, 5,000 digits, 1.1 M
    characters, a lone surrogate, ..."""
    arrays, meta = seed_arrays(kind)
    paths = [(), *[(k,) for k in meta], *EXTRA_PATHS[kind]]
    with scratch() as folder:
        for path in paths:
            for raw in RAW_SPECIALS:
                check_npz(kind, write_npz(folder / "f.npz", json_with(meta, path, raw), arrays))


# ================================================================== (c) huge declared shapes
def lying_npz(path: Path, kind: str, member: str, shape: tuple, dtype, zip_agrees: bool, pad: int = 50_000) -> int:
    """A copy of the seed of ``kind`` whose ``member`` declares ``shape`` ``dtype`` in its ``.npy`` header
    but holds ``pad`` random bytes. ``zip_agrees``: the zip directory declares the matching uncompressed
    size too (zip64 past 4 GB), so only the memory budget can refuse it. Returns the declared bytes."""
    header = npy_bytes(npy_header_text(shape, dtype))
    declared = len(header) + math.prod(shape) * np.dtype(dtype).itemsize
    members = [(n, d) for n, d in zip_members(seed_bytes(kind)) if n != member]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members:
            zf.writestr(name, data)
        zf.writestr(member, header + np.random.default_rng(0).bytes(pad))
        if zip_agrees:
            zf.getinfo(member).file_size = declared   # the central directory is written at close
    return declared


@contextlib.contextmanager
def no_array_read(member: str):
    """Fail if ``np.lib.format.read_array`` is asked to read the zip member ``member``."""
    read = np.lib.format.read_array

    def spy(fp, *args, **kwargs):
        assert getattr(fp, "name", None) != member, f"{member} was decompressed"
        return read(fp, *args, **kwargs)

    with mock.patch.object(np.lib.format, "read_array", spy):
        yield


# the members to lie about: (member, declared shape, dtype), 12 GB each (the 0-d metadata string: 2 GB, as
# long as a numpy string dtype gets, far above the metadata's 1,000,000 characters)
HUGE_12GB = {"episode": [("rgb.npy", (4 * 10**9, 1, 1, 3), "|u1"), ("depth.npy", (10**9, 1, 3), "<f4"),
                         ("geom_body.npy", (3 * 10**9,), "<i4"), ("q.npy", (5 * 10**8, 3), "<f8"),
                         ("meta_json.npy", (3 * 10**9,), "<U1"), ("meta_json.npy", (), "<U500000000")],
             "pointcloud": [("points.npy", (10**9, 1, 3), "<f4"), ("valid.npy", (4 * 10**9, 3), "|b1"),
                            ("meta_json.npy", (3 * 10**9,), "<U1"), ("meta_json.npy", (), "<U500000000")],
             "predictions": [("pred_points.npy", (5 * 10**8, 1, 1, 3), "<f8"), ("steps.npy", (15 * 10**8,), "<i8"),
                             ("meta_json.npy", (3 * 10**9,), "<U1")]}
REFUSALS = ("zip declares", "memory budget", "metadata of more than", "expected 0 axes", "more than these can hold")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("zip_agrees", [False, True], ids=["zip-disagrees", "zip-agrees"])
def test_a_50kb_file_declaring_12gb_is_refused_before_decompressing(kind, zip_agrees):
    """(c) a 50 KB file whose member's ``.npy`` header declares 12 GB: refused from the headers, the
    member never decompressed -- by the size check when the zip declares the true size, by the memory
    budget (or the metadata's limit) when the zip directory lies along (zip64)."""
    with scratch() as folder:
        for member, shape, dtype in HUGE_12GB[kind]:
            path = folder / "f.npz"
            declared = lying_npz(path, kind, member, shape, dtype, zip_agrees)
            assert declared >= (2 if shape == () else 12) * 10**9 and 50_000 < path.stat().st_size < 80_000
            with no_array_read(member):
                results = check_npz(kind, path)
            for name, (ok, message) in [(k, v) for k, v in results.items() if k != "npz_kind"]:
                if name == "load_frames" and member not in ("rgb.npy", "meta_json.npy"):
                    continue  # reads only these two: another member is never decompressed at all
                assert not ok, f"{name} read a file declaring {declared:,} bytes in {member}"
                assert any(r in message for r in REFUSALS), message
                if member != "meta_json.npy":
                    assert ("memory budget" if zip_agrees else "zip declares") in message, message


@pytest.mark.parametrize("kind", KINDS)
def test_a_50kb_file_declaring_3gb_within_the_budget_is_refused_before_decompressing(kind):
    """(c) under the 4 GB budget, with the zip directory lying along: 50 KB of deflate cannot expand to 3 GB
    (at most 1,032 times), so it is refused before numpy reserves the 3 GB it declares."""
    member, shape, dtype = HUGE_12GB[kind][0]
    shape = (shape[0] // 4, *shape[1:])
    with scratch() as folder:
        path = folder / "f.npz"
        assert 2 * 10**9 < lying_npz(path, kind, member, shape, dtype, zip_agrees=True) < BUDGET_GB * 10**9
        with no_array_read(member):
            results = check_npz(kind, path)
    for name, (ok, message) in [(k, v) for k, v in results.items() if k != "npz_kind"]:
        assert not ok and "more than these can hold" in message, message


def test_members_under_the_budget_that_add_up_above_it_are_refused():
    """Three arrays declaring 1.5 GB each (each under the 4 GB budget, 4.5 GB together): refused."""
    lies = {"rgb.npy": ((2, 5 * 10**7, 5, 3), "|u1"), "depth.npy": ((2, 1875 * 10**5, 1), "<f4"),
            "mask.npy": ((2, 75 * 10**7, 1), "|b1")}
    with scratch() as folder:
        path = folder / "f.npz"
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, data in zip_members(seed_bytes("episode")):
                if name in lies:
                    shape, dtype = lies[name]
                    header = npy_bytes(npy_header_text(shape, dtype))
                    zf.writestr(name, header + b"\0" * 1000)
                    zf.getinfo(name).file_size = len(header) + math.prod(shape) * np.dtype(dtype).itemsize
                else:
                    zf.writestr(name, data)
        with no_array_read("rgb.npy"), no_array_read("depth.npy"), no_array_read("mask.npy"):
            ok, message = outcome(load_episode, EpisodeError, path)
        assert not ok and "memory budget" in message, message


# (member, dtype, number of axes) a loader checks from the header
HUGE_TARGETS = {"episode": [("rgb.npy", "|u1", 4), ("depth.npy", "<f4", 3), ("geom_body.npy", "<i4", 1),
                            ("actions.npy", "<f8", 2), ("meta_json.npy", "<U1", 1), ("meta_json.npy", "<U1", 0)],
                "pointcloud": [("points.npy", "<f4", 3), ("valid.npy", "|b1", 2), ("meta_json.npy", "<U1", 0)],
                "predictions": [("pred_points.npy", "<f8", 4), ("steps.npy", "<i8", 1), ("meta_json.npy", "<U1", 0)]}


@pytest.mark.parametrize("kind", KINDS)
@FUZZ
@given(data=st.data())
def test_huge_declared_shapes_are_refused_before_decompressing(kind, data):
    """(c) any member declaring 100 MB..1 EB (any split over its axes; a 0-d metadata string of 0.1..2 GB)
    in a file of a few KB, with the zip directory lying along or not: every loader refuses it without
    decompressing it -- above the memory budget, and below it (the stream cannot hold it)."""
    member, dtype, ndim = data.draw(st.sampled_from(HUGE_TARGETS[kind]))
    if ndim == 0:
        shape, dtype = (), f"<U{data.draw(st.integers(25 * 10**6, 5 * 10**8))}"
    else:
        total = data.draw(st.integers(10**8, 10**18))              # within zip64's sizes
        dims = data.draw(st.lists(st.integers(1, 10**6), min_size=ndim - 1, max_size=ndim - 1))
        unit = np.dtype(dtype).itemsize * math.prod(dims)
        shape = (-(-total // unit), *dims)                          # at least ``total`` bytes
    with scratch() as folder:
        path = folder / "f.npz"
        lying_npz(path, kind, member, shape, dtype, data.draw(st.booleans()), pad=data.draw(st.integers(0, 4096)))
        with no_array_read(member):
            results = check_npz(kind, path)
    for name, (ok, message) in [(k, v) for k, v in results.items() if k != "npz_kind"]:
        if name != "load_frames" or member in ("rgb.npy", "meta_json.npy"):
            assert not ok and any(r in message for r in REFUSALS), message


# ================================================================== JSON files: manifests and read_json
MANIFEST_ROWS = [{"file": f"ep_{i:05d}.npz", "task": "red_cube_on_plate", "instruction": "put the red cube on the plate",
                  "embodiment": "robot", "dataset": "labeled", "seed": i, "success": True, "T": 12} for i in range(3)]


@functools.cache
def seed_manifest() -> bytes:
    with scratch() as folder:
        return write_manifest(folder, MANIFEST_ROWS).read_bytes()


def check_manifest(text: bytes | str) -> None:
    """read_manifest on a folder holding ``text`` as its manifest: rows, or EpisodeError only."""
    with scratch() as folder:
        path = folder / "manifest.json"
        path.write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
        ok, rows = outcome(lambda p: read_manifest(p.parent), EpisodeError, path)
        if ok:
            assert isinstance(rows, list) and all(isinstance(r, dict) and "file" in r for r in rows)


class FileError(ValueError):
    """A loader's own error class, as callers of read_json pass one."""


def check_read_json(path: Path, kind, allow_nan: bool) -> None:
    """read_json with a caller's error class: a value (of ``kind``), or FileError only."""
    ok, value = outcome(lambda p: read_json(p, FileError, "test", kind=kind, allow_nan=allow_nan), FileError, path)
    if ok and kind is not None:
        assert isinstance(value, kind)
    ok, _ = outcome(lambda p: read_json(p), BadInput, path)   # the default error class


def test_manifest_seed_loads():
    assert [r["file"] for r in json.loads(seed_manifest())["episodes"]] == [r["file"] for r in MANIFEST_ROWS]
    check_manifest(seed_manifest())


@st.composite
def damaged_text(draw, blob: bytes) -> bytes:
    """``blob`` with 1..3 mutations: a byte flipped or replaced by a JSON-significant one, cut, inserted."""
    data = bytearray(blob)
    for _ in range(draw(st.integers(1, 3))):
        n = len(data)
        op = draw(st.sampled_from(("flip", "punct", "truncate", "insert")))
        if op == "truncate" or n == 0:
            del data[draw(st.integers(0, max(n - 1, 0))):]
        elif op == "flip":
            data[draw(st.integers(0, n - 1))] ^= draw(st.integers(1, 255))
        elif op == "punct":
            data[draw(st.integers(0, n - 1))] = ord(draw(st.sampled_from('{}[]",:\\0-e.ntf\x00\xff')))
        else:
            i = draw(st.integers(0, n))
            data[i:i] = draw(st.one_of(st.binary(max_size=16), st.sampled_from([b"[" * 5000, b"\xef\xbb\xbf",
                                                                               b'"\\ud800"', b"NaN", b"1e999"])))
    return bytes(data)


@FUZZ
@given(data=st.data())
def test_manifest_byte_damage_raises_only_episode_error(data):
    check_manifest(data.draw(damaged_text(seed_manifest())))


MANIFEST_PATHS = [("episodes", 0, k) for k in ("file", "seed", "T", "n", "query_frame", "valid_fraction", "success")]


@FUZZ
@given(data=st.data())
def test_manifest_structure_damage_raises_only_episode_error(data):
    _, text = data.draw(json_replacement(json.loads(seed_manifest()), MANIFEST_PATHS))
    check_manifest(text)


def test_manifest_every_field_replaced_by_every_special():
    record = json.loads(seed_manifest())
    for path in [(), ("episodes",), ("episodes", 1), *[("episodes", 0, k) for k in record["episodes"][0]],
                 *MANIFEST_PATHS]:
        for raw in RAW_SPECIALS:
            check_manifest(json_with(record, path, raw))


@pytest.mark.parametrize("name,refused", [("/etc/passwd", True), ("../ep.npz", True), ("a/../../b.npz", True), ("", True),
                                          ("\x00", True), ("\ud800.npz", True), ("./ep.npz", True), ("ep.npz/", True),
                                          (7, True), ([0] * 100_000, True), ("x" * 5000, False), ("C:\\ep.npz", False)])
def test_manifest_file_names(name, refused):
    """A row's ``file`` that is no plain name inside the folder (absolute, ``..``, NUL, a lone surrogate, not
    a string) is refused with an EpisodeError of a line's length; odd but plain names are rows."""
    record = json.loads(seed_manifest())
    with scratch() as folder:
        path = folder / "manifest.json"
        path.write_text(json.dumps(replaced(record, ("episodes", 0, "file"), name)))
        ok, message = outcome(lambda p: read_manifest(p.parent), EpisodeError, path)
    assert ok is not refused, message
    assert ok or len(message) < 2_000, message


@pytest.mark.parametrize("kind", [None, dict, list])
@FUZZ
@given(data=st.data())
def test_read_json_raises_only_the_callers_error(kind, data):
    if data.draw(st.booleans()):
        text = data.draw(damaged_text(seed_manifest()))
    else:
        _, raw = data.draw(json_replacement(json.loads(seed_manifest()), MANIFEST_PATHS))
        text = raw.encode("utf-8", "surrogatepass")
    with scratch() as folder:
        path = folder / "f.json"
        path.write_bytes(text)
        check_read_json(path, kind, data.draw(st.booleans()))


def test_read_json_specials_and_odd_files():
    with scratch() as folder:
        path = folder / "f.json"
        for raw in [*RAW_SPECIALS, "", " ", "\ufeff{}", '{"a": 1, "a": 2}', "[1,]", "\x00", "{'a': 1}"]:
            for kind in (None, dict, list):
                path.write_bytes(raw.encode("utf-8", "surrogatepass"))
                check_read_json(path, kind, allow_nan=False)
                check_read_json(path, kind, allow_nan=True)
        path.write_bytes(b"\xff\xfe{\x00}\x00")  # UTF-16
        check_read_json(path, dict, False)
        ok, message = outcome(lambda p: read_json(p, FileError), FileError, folder / "missing.json")
        assert not ok and "not found" in message
        ok, message = outcome(lambda p: read_json(p, FileError), FileError, folder)  # a folder
        assert not ok


def test_read_json_refuses_a_file_too_big_for_the_budget(monkeypatch):
    monkeypatch.setenv(MEMORY_BUDGET_ENV, "0.000001")  # 1 kB
    with scratch() as folder:
        path = folder / "f.json"
        path.write_text(json.dumps(["x" * 1000]))
        ok, message = outcome(lambda p: read_json(p, FileError), FileError, path)
        assert not ok and "memory budget" in message


# ================================================================== checkpoints
@functools.cache
def _model_parts():
    """(model config, tokenizer) of the tiny preset."""
    from minimotovla.model import model_config
    from minimotovla.train.stage0_data import build_tokenizer

    tok = build_tokenizer()
    return model_config("tiny", vocab_size=len(tok)), tok


def run_fields(stage: int = 1) -> dict:
    """Everything a stage-1/2 run holds beside a checkpoint's fields (train/runs.py, save_run)."""
    import torch

    axis = (lambda k: {"mean": [0.0] * k, "std": [1.0] * k})
    stats = {"changes": axis(3), "p_prev": axis(3), "dp_prev": axis(3), "io": "points"} if stage == 1 else \
        {"q": axis(7), "actions": axis(7), "io": "actions"}
    return {"variant": "motovla-rh", "display": "MotoVLA (R+H)", "io": ["points"] if stage == 1 else ["actions"],
            "seed": 0, "stats": stats,
            "settings": {"preset": "tiny", "loop": {"steps": 4, "batch": 2, "precision": "fp32"}, "freeze_vlm": False,
                         "val_fraction": 0.2},
            "data": {"labeled": {"episodes": 3, "train_samples": 20, "val_samples": 4, "seeds": [0, 1, 2],
                                 "val_seeds": [2], "manifest_hash": "0123456789abcdef"}},
            "backbone": {"file": "stage0.pt", "sha256": "0123456789abcdef"}, "optimizer": None,
            "step": 4, "history": {"step": [0, 1, 2, 3], "loss": [1.0, 0.5, float("nan"), 0.25], "lr": [1e-3] * 4,
                                   "val_step": [3], "val_loss": [0.3]},
            "best": {"weight": torch.zeros(2, 2), "bias": torch.zeros(2)}, "best_step": 3, "best_val": 0.3,
            "seconds": 1.5, "metrics": {"val_loss": 0.3}}


DEEP_SENTINEL = "@@DEEP@@"    # a string in a checkpoint that becomes 100,000 nested lists in its pickle
CYCLE_SENTINEL = "@@CYCLE@@"  # ... that becomes a list holding itself (a pickle can; torch.save cannot write one)


def save_ckpt(path: Path, stage: int = 1, run: bool = True, changes: dict | None = None) -> Path:
    """The seed checkpoint of ``stage`` (:func:`seed_ckpt`) with its top-level fields ``changes`` put in (any
    value, ``stage`` and ``model`` too), written with ``torch.save``; ``DEEP_SENTINEL`` anywhere in them
    becomes :data:`DEEP` nested lists, ``CYCLE_SENTINEL`` a list that holds itself."""
    import torch

    if not changes:
        path.write_bytes(seed_ckpt(stage, run))
        return path
    torch.save({**seed_ckpt_dict(stage, run), **changes}, path)
    if DEEP_SENTINEL in repr(changes) or CYCLE_SENTINEL in repr(changes):
        deep_pickle(path)
    return path


def deep_pickle(path: Path) -> None:
    """Rewrite the checkpoint ``path`` so that each pickled ``DEEP_SENTINEL`` string is :data:`DEEP` nested
    lists and each ``CYCLE_SENTINEL`` a list holding itself (``torch.save`` cannot write either: its pickler
    recurses)."""
    def pickled(text: str) -> bytes:   # BINUNICODE, as protocol 2 writes a str
        return b"X" + struct.pack("<I", len(text)) + text.encode()

    memo = struct.pack("<I", 10**6)     # a memo slot the pickle itself does not use
    nested = b"]" * DEEP + b"a" * (DEEP - 1)             # EMPTY_LIST x N, APPEND x N-1
    cycle = b"]r" + memo + b"j" + memo + b"a"             # EMPTY_LIST, LONG_BINPUT, LONG_BINGET, APPEND
    members = [(n, d.replace(pickled(DEEP_SENTINEL), nested).replace(pickled(CYCLE_SENTINEL), cycle)
                if n.endswith("data.pkl") else d) for n, d in zip_members(path.read_bytes())]
    write_zip(path, members, zipfile.ZIP_STORED)


@functools.cache
def seed_ckpt(stage: int = 1, run: bool = True) -> bytes:
    """A valid checkpoint written by ``save_checkpoint`` (a small Linear model: the loaders never build it),
    with the fields of a stage-1/2 run (``run``)."""
    import torch

    from minimotovla.train.checkpoint import save_checkpoint

    cfg, tok = _model_parts()
    torch.manual_seed(0)
    with scratch() as folder:
        path = save_checkpoint(folder / "c.pt", stage, torch.nn.Linear(2, 2), cfg, tok,
                               **(run_fields(stage) if run else {}))
        return path.read_bytes()


@functools.cache
def seed_ckpt_dict(stage: int = 1, run: bool = True) -> dict:
    import torch

    return torch.load(io.BytesIO(seed_ckpt(stage, run)), weights_only=True)


def load_run_checked(path: Path):
    from minimotovla.train.runs import load_run

    return load_run(path)


def load_run_and_model(path: Path, ckpt: dict | None = None):
    """load_run (or its ``ckpt``), then the model its config describes (train/runs.model_from_run: config and
    memory checked on the meta device first); the seed's Linear weights never fit, so this always refuses."""
    from minimotovla.train.runs import load_run, model_from_run

    return model_from_run(load_run(path) if ckpt is None else ckpt, path)


def load_stage0_checked(path: Path):
    from minimotovla.train.checkpoint import load_stage0

    return load_stage0(path)


def load_checkpoint_checked(path: Path):
    from minimotovla.train.checkpoint import load_checkpoint

    return load_checkpoint(path)


CKPT_LOADERS = {"load_checkpoint": (load_checkpoint_checked, False), "load_run": (load_run_checked, True)}


def test_checkpoint_seeds_load():
    with scratch() as folder:
        for stage in (1, 2):
            path = folder / f"run{stage}.pt"
            path.write_bytes(seed_ckpt(stage))
            ok, ckpt = outcome(load_run_checked, BadInput, path)
            assert ok, ckpt
            ok, message = outcome(load_run_and_model, BadInput, path)
            assert not ok and "does not fit" in message, message
        path = folder / "stage0.pt"
        path.write_bytes(seed_ckpt(0, False))
        assert outcome(load_checkpoint_checked, BadInput, path)[0]


@pytest.mark.parametrize("loader", sorted(CKPT_LOADERS))
@FUZZ
@given(data=st.data())
def test_checkpoint_byte_damage_raises_only_bad_input(loader, data):
    load, run = CKPT_LOADERS[loader]
    blob = data.draw(damaged_bytes(seed_ckpt(1, run) if run else seed_ckpt(0, False)))
    with scratch() as folder:
        path = folder / "c.pt"
        path.write_bytes(blob)
        ok, ckpt = outcome(load, BadInput, path)
        if ok and run:
            outcome(lambda p: load_run_and_model(p, ckpt), BadInput, path)


# values a checkpoint field may be replaced by: JSON's, plus tensors (NaN, other dtypes), tuples, bytes
def _tensor(kind: str):
    import torch

    return {"nan": torch.tensor([float("nan"), 1.0]), "inf": torch.full((2, 2), float("inf")),
            "int": torch.arange(3), "bool": torch.ones(2, dtype=torch.bool), "empty": torch.zeros(0),
            "scalar": torch.tensor(1.5), "half-nan": torch.tensor([float("nan")], dtype=torch.float16),
            "complex": torch.tensor([1 + 1j])}[kind]


TENSORS = st.sampled_from(["nan", "inf", "int", "bool", "empty", "scalar", "half-nan", "complex"]).map(_tensor)
CKPT_VALUES = st.one_of(JSON_VALUES, TENSORS,
                        st.lists(TENSORS, max_size=2), st.dictionaries(st.text(max_size=4), TENSORS, max_size=2),
                        st.tuples(st.integers(), st.text(max_size=3)), st.binary(max_size=8),
                        st.sampled_from([10**7, 2**20, 2**20 + 1, 257, 0, -1, 10**400, DEEP_SENTINEL, CYCLE_SENTINEL,
                                         {"a": DEEP_SENTINEL}, {"a": CYCLE_SENTINEL}, [CYCLE_SENTINEL]]))


def ckpt_paths(stage: int) -> list[tuple]:
    """Paths to every field a checkpoint and a run hold, down to three levels (config widths included)."""
    cfg, tok = _model_parts()
    record = {**run_fields(stage), "stage": stage, "config": cfg.to_dict(), "tokenizer": {"vocab": ["a"], "n_loc": 0},
              "git_revision": "x", "model": {"weight": 0, "bias": 0}}
    for key in ("best", "model"):
        record[key] = {"weight": 0, "bias": 0}
    return [p for p in field_paths(record, 3) if not isinstance(p[-1], int) or len(p) < 3] + [("unknown",)]


def _changed(path: tuple, value, stage: int) -> dict:
    """The top-level field of a checkpoint to pass to save_ckpt so that ``path`` holds ``value``."""
    import torch

    cfg, tok = _model_parts()
    record = {**run_fields(stage), "config": cfg.to_dict(), "tokenizer": tok.to_dict(),
              "model": {"weight": torch.zeros(2, 2), "bias": torch.zeros(2)}}
    if len(path) == 1 or path[0] not in record:
        return {path[0]: value}
    return {path[0]: replaced(record[path[0]], path[1:], value)}


@pytest.mark.parametrize("stage", [1, 2])
@FUZZ
@given(data=st.data())
def test_checkpoint_structure_damage_raises_only_bad_input(stage, data):
    """(d) any field of a run (config widths, tokenizer, weights, stats, settings, data, history, best, the
    stage, ...) replaced by a value of another type, a huge number, NaN, a NaN tensor, 100,000 levels of
    nesting: load_run, then building its model, refuse it with a BadInput, without allocating."""
    changes = _changed(data.draw(st.sampled_from(ckpt_paths(stage))), data.draw(CKPT_VALUES), stage)
    with scratch() as folder:
        path = save_ckpt(folder / "c.pt", stage, changes=changes)
        ok, ckpt = outcome(load_run_checked, BadInput, path)
        if ok:
            outcome(lambda p: load_run_and_model(p, ckpt), BadInput, path)


def _nan_best():
    import torch

    return {"weight": torch.tensor([[float("nan"), 0.0], [0.0, 0.0]]), "bias": torch.zeros(2)}


def _config_with(part: str, key: str, value) -> dict:
    cfg = _model_parts()[0].to_dict()
    here = cfg
    for k in part.split("."):
        here = here[k]
    here[key] = value
    return cfg


# (id, stage, fields replaced, what the message must name, loader)
WRONG_STRUCTURES = [
    ("data-list", 1, lambda: {"data": [1, 2]}, "'data'", load_run_checked),
    ("data-row-list", 1, lambda: {"data": {"labeled": [1, 2]}}, "data.labeled", load_run_checked),
    ("stats-q-nope-stage1", 1, lambda: {"stats": {"q": "nope"}}, "stats", load_run_checked),
    ("stats-q-nope-stage2", 2, lambda: {"stats": {**run_fields(2)["stats"], "q": "nope"}}, "'q'", load_run_checked),
    ("stats-std-zero", 2, lambda: {"stats": {**run_fields(2)["stats"], "q": {"mean": [0.0] * 7, "std": [0.0] * 7}}},
     "'std'", load_run_checked),
    ("settings-list", 1, lambda: {"settings": [1]}, "'settings'", load_run_checked),
    ("settings-loop-steps", 1, lambda: {"settings": {"preset": "tiny", "loop": {"steps": "4"}}}, "'steps'",
     load_run_checked),
    ("history-loss-text", 1, lambda: {"history": {**run_fields()["history"], "loss": "low"}}, "'loss'", load_run_checked),
    ("history-huge-int", 1, lambda: {"history": {**run_fields()["history"], "loss": [10**400]}}, "'loss'",
     load_run_checked),
    ("best-nan", 1, lambda: {"best": _nan_best()}, "best", load_run_checked),
    ("best-a-list", 1, lambda: {"best": [1, 2]}, "'best'", load_run_checked),
    ("best-val-text", 1, lambda: {"best_val": "low"}, "'best_val'", load_run_checked),
    ("seconds-huge-int", 1, lambda: {"seconds": 10**400}, "'seconds'", load_run_checked),
    ("model-a-list", 1, lambda: {"model": [1]}, "'model'", load_run_checked),
    ("tokenizer-vocab-ints", 1, lambda: {"tokenizer": {"vocab": [1, 2], "n_loc": 0}}, "'vocab'", load_run_checked),
    ("io-unknown", 1, lambda: {"io": ["smell"]}, "'io'", load_run_checked),
    ("settings-deep", 1, lambda: {"settings": DEEP_SENTINEL}, "'settings'", load_run_checked),
    ("metrics-deep", 1, lambda: {"metrics": DEEP_SENTINEL}, "'metrics'", load_run_checked),
    ("best-cycle", 1, lambda: {"best": {"weight": CYCLE_SENTINEL}}, "'best'", load_run_checked),
    ("model-cycle", 1, lambda: {"model": [CYCLE_SENTINEL]}, "'model'", load_run_checked),
    ("config-deep", 1, lambda: {"config": {"vlm": DEEP_SENTINEL, "predictor": {}}}, "'vlm'", load_run_and_model),
    ("vlm-width-1e7", 1, lambda: {"config": _config_with("vlm", "width", 10**7)}, "'width'", load_run_and_model),
    ("vision-width-1e7", 1, lambda: {"config": _config_with("vlm.vision", "width", 10**7)}, "'width'",
     load_run_and_model),
    ("vision-depth-2e20", 1, lambda: {"config": _config_with("vlm.vision", "depth", 2**20)}, "'depth'",
     load_run_and_model),
    ("predictor-mlp-1e7", 1, lambda: {"config": _config_with("predictor", "mlp_dim", 10**7)}, "'mlp_dim'",
     load_run_and_model),
    ("vlm-width-2e20-over-budget", 1, lambda: {"config": _config_with("vlm", "width", 2**20)}, "memory budget",
     load_run_and_model),
    ("vocab-2e20-by-width-2e12-over-budget", 1,
     lambda: {"config": _config_with("vlm", "vocab_size", 2**20) | {"vlm": {**_config_with("vlm", "vocab_size", 2**20)["vlm"],
                                                                           "width": 2**12}}},
     "memory budget", load_run_and_model),
    ("stage0-width-1e7", 0, lambda: {"config": _config_with("vlm", "width", 10**7)}, "'width'", load_stage0_checked),
    ("stage0-width-2e20", 0, lambda: {"config": _config_with("vlm", "width", 2**20)}, "memory budget",
     load_stage0_checked),
]


@pytest.mark.parametrize("case", WRONG_STRUCTURES, ids=[c[0] for c in WRONG_STRUCTURES])
def test_checkpoint_wrong_structures_are_refused_naming_the_field(case):
    _, stage, changes, named, load = case
    with scratch() as folder:
        path = save_ckpt(folder / "c.pt", stage, run=stage > 0, changes=changes())
        ok, message = outcome(load, BadInput, path)
    assert not ok and named in message, message


CKPT_FIELDS = ("settings", "stats", "history", "data", "metrics", "config", "tokenizer", "best", "optimizer", "model",
               "backbone", "io", "variant", "seed", "step", "stage", "best_val", "seconds", "git_revision", "display")
NESTED = (DEEP_SENTINEL, {"a": DEEP_SENTINEL}, CYCLE_SENTINEL, {"a": CYCLE_SENTINEL}, {"a": [[CYCLE_SENTINEL]]})


@pytest.mark.parametrize("stage", [0, 1])
def test_checkpoint_fields_nested_100000_deep_or_holding_themselves(stage):
    """Each field (one or two outside a long run) holding 100,000 levels of lists, or a list that holds
    itself, directly or inside a dict: refused with a BadInput or loaded, within the time limit (a list
    holding itself once sent ``check_finite`` round it forever)."""
    load = load_checkpoint_checked if stage == 0 else load_run_checked
    with scratch() as folder:
        for name in CKPT_FIELDS if LONG else ("metrics",) if stage == 0 else ("settings", "best"):
            for value in NESTED:
                path = save_ckpt(folder / "c.pt", stage, run=stage > 0, changes={name: value})
                ok, ckpt = outcome(load, BadInput, path)
                if ok and stage:
                    outcome(lambda p: load_run_and_model(p, ckpt), BadInput, path)


def test_checkpoint_files_that_are_no_zip_are_refused(tmp_path):
    """A folder, an empty file, text, the legacy (pre-zip) torch format: BadInput, never the legacy unpickler
    (whose string reads take their size from the file: one flipped byte asked for 4 GB)."""
    import torch

    legacy = tmp_path / "legacy.pt"
    torch.save({"stage": 0}, legacy, _use_new_zipfile_serialization=False)
    (tmp_path / "folder.pt").mkdir()
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "text.pt").write_text("a good, trained checkpoint")
    (tmp_path / "pk.pt").write_bytes(b"PK\x03\x04" + b"\0" * 100)
    for name in ("legacy.pt", "folder.pt", "empty.pt", "text.pt", "pk.pt"):
        for load in (load_checkpoint_checked, load_run_checked):
            ok, message = outcome(load, BadInput, tmp_path / name)
            assert not ok and ("corrupt" in message or "cannot be read" in message), message
