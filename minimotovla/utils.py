"""Small helpers shared by every module: seeds, devices, paths, atomic writes, and the
checks behind "bad input never destroys data" (:class:`BadInput`, trusted names, bounded
settings, the memory budget)."""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

HOME_ENV = "MINIMOTOVLA_HOME"  # where generated data, checkpoints and reports go
MEMORY_BUDGET_ENV = "MINIMOTOVLA_MEMORY_GB"  # the memory budget a command may plan to use (default below)
MEMORY_BUDGET_GB = 4.0  # a classroom laptop: refuse settings whose estimated working set is above this


class BadInput(ValueError):
    """A setting or file the user gave that a command refuses: ``python -m minimotovla`` prints
    its message as one ``error:`` line and exits 2, before any output is written."""


# ------------------------------------------------------------ validated settings
def check_int(name: str, value, lo: int, hi: int) -> int:
    """``value`` as an int in ``lo..hi`` (inclusive), else BadInput naming ``name`` and the limits."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise BadInput(f"{name} must be an integer in {lo}..{hi:_}, got {value!r}".replace("_", ","))
    return int(value)


def check_float(name: str, value, lo: float, hi: float, allow_inf: bool = False) -> float:
    """``value`` as a finite float with ``lo < value <= hi`` (``inf`` too if ``allow_inf``)."""
    ok = isinstance(value, (int, float, np.floating)) and not math.isnan(value) and \
        (allow_inf and value == math.inf or math.isfinite(value) and lo < value <= hi)
    if not ok:
        extra = " or inf" if allow_inf else ""
        raise BadInput(f"{name} must be a finite number in ({lo:g}, {hi:g}]{extra}, got {value!r}")
    return float(value)


def memory_budget_bytes() -> float:
    """The budget (``$MINIMOTOVLA_MEMORY_GB``, default ``MEMORY_BUDGET_GB``) in bytes."""
    raw = os.environ.get(MEMORY_BUDGET_ENV, "").strip()
    try:
        gb = float(raw) if raw else MEMORY_BUDGET_GB
    except ValueError:
        raise BadInput(f"${MEMORY_BUDGET_ENV} must be a number of GB, got {raw!r}") from None
    if not math.isfinite(gb) or gb <= 0:
        raise BadInput(f"${MEMORY_BUDGET_ENV} must be a positive number of GB, got {raw!r}")
    return gb * 1e9


def check_memory(what: str, estimate_bytes: float) -> None:
    """Refuse ``what`` if its estimated working set is above the memory budget."""
    budget = memory_budget_bytes()
    if estimate_bytes > budget:
        raise BadInput(f"{what} needs an estimated {estimate_bytes / 1e9:.3g} GB, above the memory budget of "
                       f"{budget / 1e9:.3g} GB (set ${MEMORY_BUDGET_ENV} to raise it)")


# ------------------------------------------------------------ trusted paths
def safe_child(folder, name, what: str = "file name") -> Path:
    """``folder / name`` for a ``name`` read from a file's content (a manifest row, metadata):
    a plain relative name that stays inside ``folder`` even after symlinks; else BadInput."""
    folder = Path(folder)
    if not isinstance(name, str) or not name or "\x00" in name:
        raise BadInput(f"{what} {name!r} in {folder} is not a file name")
    rel = Path(name)
    if rel.is_absolute() or ".." in rel.parts or name != rel.as_posix():
        raise BadInput(f"{what} {name!r} in {folder} is not a plain relative name (absolute or '..' refused)")
    path = folder / rel
    if not path.resolve().is_relative_to(folder.resolve()):
        raise BadInput(f"{what} {name!r} in {folder} leads outside the folder (symlink) and is refused")
    return path


def check_separate(src, out, src_name: str = "--src", out_name: str = "--out") -> None:
    """Refuse a source and a destination folder that are the same or nested in each other."""
    a, b = Path(src).resolve(), Path(out).resolve()
    if a == b or a.is_relative_to(b) or b.is_relative_to(a):
        raise BadInput(f"{src_name} {src} and {out_name} {out} are the same folder or nested in each other")


def check_writable_dir(folder, name: str = "output folder") -> Path:
    """Create ``folder`` if needed and check that files can be written there; else BadInput."""
    folder = Path(folder)
    probe = folder
    while not probe.exists():  # the nearest existing ancestor decides
        probe = probe.parent
    if not probe.is_dir():
        raise BadInput(f"{name} {folder}: {probe} exists and is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise BadInput(f"{name} {folder} is not writable (read-only or no permission on {probe})")
    return folder


PROJECT_DATA = {".pt": "a checkpoint", ".safetensors": "a checkpoint", ".npz": "an episode or a lifted cloud"}


def check_writable_file(path, name: str = "output file", inputs=()) -> Path:
    """A report's file path that can be (re)written atomically: not a folder, in a writable folder, none of the
    command's ``inputs``, and not a file of the project's own data (a checkpoint, an episode, a manifest): a
    report never replaces what it reports on."""
    path = Path(path)
    if path.is_dir():
        raise BadInput(f"{name} {path} is a folder, not a file")
    check_writable_dir(path.parent, f"folder of {name}")
    if path.exists():
        if any(Path(p).exists() and os.path.samefile(path, p) for p in inputs):
            raise BadInput(f"{name} {path} is an input of this command: it would be replaced; choose another file")
        kind = "a dataset manifest" if path.name == "manifest.json" else PROJECT_DATA.get(path.suffix.lower())
        if kind:
            raise BadInput(f"{name} {path} is {kind} of the project: a report never replaces it; choose another file")
        if not os.access(path, os.W_OK):
            raise BadInput(f"{name} {path} is read-only")
    return path


# ------------------------------------------------------------ strict JSON
def _no_duplicates(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicated key {key!r}")
        out[key] = value
    return out


def _no_constant(name):
    raise ValueError(f"{name} is not a finite number")


def read_json(path, error: type[Exception] = BadInput, what: str = "JSON"):
    """Parse ``path`` strictly (no duplicated keys, no NaN/Infinity); ``error`` names the file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    try:
        return json.loads(path.read_text(), object_pairs_hook=_no_duplicates, parse_constant=_no_constant)
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise error(f"{what} file {path} is not valid JSON ({exc})") from exc


def set_seed(seed: int) -> None:
    """Seed Python, NumPy and PyTorch (CPU and CUDA) in one call."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    try:
        import torch
    except ImportError:  # torch-free callers (e.g. the simulator) still work
        return
    torch.manual_seed(seed)


def get_device(device: str | None = None):
    """``torch.device`` to use: CPU by default, ``"cuda"`` or ``"auto"`` if asked."""
    import torch

    if device in (None, "", "cpu"):
        return torch.device("cpu")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(device, str) or not (device == "cuda" or device.startswith("cuda:") or device == "mps"):
        raise BadInput(f"--device must be cpu, cuda, cuda:N, mps or auto, got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise BadInput(f"--device {device}: CUDA is not available on this machine (use cpu or auto)")
    if device.startswith("cuda:") and not (device[5:].isdigit() and int(device[5:]) < torch.cuda.device_count()):
        raise BadInput(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if device == "mps" and not torch.backends.mps.is_available():
        raise BadInput("--device mps: MPS is not available on this machine (use cpu or auto)")
    return torch.device(device)


def repo_root() -> Path | None:
    """The source checkout this package lives in (editable install), if any."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").exists() else None


def outputs_root() -> Path:
    """Root folder for everything the project writes (``$MINIMOTOVLA_HOME``,
    else ``<checkout>/outputs``, else ``~/.minimotovla``)."""
    if os.environ.get(HOME_ENV):
        path = Path(os.environ[HOME_ENV]).expanduser()
    elif repo_root() is not None:
        path = repo_root() / "outputs"
    else:
        path = Path.home() / ".minimotovla"
    check_writable_dir(path, f"outputs folder (${HOME_ENV})")
    path.mkdir(parents=True, exist_ok=True)
    return path


def median_ms(fn, repeats: int, warmup: int = 3) -> dict:
    """``fn()`` timed ``repeats`` times after ``warmup`` calls: median, min and p90 in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return {"median_ms": statistics.median(times), "min_ms": times[0], "p90_ms": times[int(0.9 * (len(times) - 1))]}


def recorded_path(path) -> str:
    """``path`` as a result file records it: relative to the project's home (``$MINIMOTOVLA_HOME``) when it
    lies there, else relative to the repository, else as given. So a summary means the same on every machine."""
    path = Path(path)
    if not path.is_absolute():
        return str(path)
    for base in (outputs_root(), repo_root()):
        if base is not None:
            try:
                return str(path.resolve().relative_to(base.resolve()))
            except ValueError:
                pass
    return str(path)


def resolve_recorded(path) -> Path:
    """The file a recorded path names (:func:`recorded_path`'s inverse): absolute as is, else under the home,
    else under the repository."""
    path = Path(path)
    if path.is_absolute():
        return path
    home = outputs_root() / path
    if home.exists() or repo_root() is None:
        return home
    return repo_root() / path


def git_revision() -> str:
    """Short git revision of the checkout, or ``"unknown"``."""
    root = repo_root()
    if root is None:
        return "unknown"
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    An interrupted write leaves no half-written file under the final name::

        with atomic_path("ep.npz") as tmp:
            np.savez_compressed(tmp, ...)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a written file honours the user's umask
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def save_npz(path: str | os.PathLike, meta: dict, arrays: dict) -> Path:
    """Write ``arrays`` plus the JSON-able ``meta`` (stored as ``meta_json``) to a
    compressed ``.npz``, atomically. The format of episodes and point clouds."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, meta_json=np.array(json.dumps(meta)), **arrays)
    return Path(path)


def load_npz(path: str | os.PathLike, error: type[Exception], what: str) -> tuple[dict, dict]:
    """Read a file written by :func:`save_npz`: ``(arrays, meta)``. A missing,
    truncated or corrupt file raises ``error`` with a message naming ``what`` it should be."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise error(f"{what} file {path} is corrupt or truncated ({exc})") from exc
    if "meta_json" not in data:
        raise error(f"{what} file {path} has no metadata (not a {what} file?)")
    try:
        meta = json.loads(str(data.pop("meta_json")), object_pairs_hook=_no_duplicates)
    except ValueError as exc:
        raise error(f"{what} file {path} has corrupt metadata ({exc})") from exc
    if not isinstance(meta, dict):
        raise error(f"{what} file {path} has corrupt metadata (not a JSON object)")
    return data, meta


def build_checked(cls, data: dict, meta: dict, error: type[Exception], what: str, path):
    """``cls(**data, **meta).validate()`` for a file read by :func:`load_npz`: unexpected or
    duplicated fields, wrong types and failed validation all raise ``error`` naming the file."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted((set(data) | set(meta)) - known) + sorted(set(data) & set(meta))
    if unknown:
        raise error(f"{what} file {path} has unexpected or duplicated fields {unknown}")
    try:
        return cls(**data, **meta).validate()
    except error as exc:
        raise error(f"{what} file {path}: {exc}") from exc
    except (TypeError, ValueError, AttributeError, IndexError) as exc:  # missing fields, wrong types inside the file
        raise error(f"{what} file {path} holds a missing field or one of the wrong type ({exc})") from exc
