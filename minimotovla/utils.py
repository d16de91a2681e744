"""Small helpers shared by every module: seeds, devices, the project's folders, atomic writes, strict JSON and
``.npz`` files, and the checks behind "bad input never destroys data" (:class:`BadInput`, bounded settings, the
memory budget; the trusted paths live in ``paths.py`` and are imported here too)."""
from __future__ import annotations

import contextlib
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

from .errors import BadInput, cut  # noqa: F401 (here too: every module imports them from utils)
from .paths import (  # noqa: F401 (here too: every module imports them from utils)
    PROJECT_DATA,
    check_no_links_out,
    check_output_kind,
    check_separate,
    check_writable_dir,
    check_writable_file,
    folder_data_kind,
    repo_root,
    resolve_path,
    safe_child,
)

HOME_ENV = "MINIMOTOVLA_HOME"  # where generated data, checkpoints and reports go
MEMORY_BUDGET_ENV = "MINIMOTOVLA_MEMORY_GB"  # the memory budget a command may plan to use (default below)
MEMORY_BUDGET_GB = 4.0  # a classroom laptop: refuse settings whose estimated working set is above this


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


JSON_PER_BYTE = 16  # parsed JSON takes up to this many bytes of memory per byte of text (the size check)


def read_json(path, error: type[Exception] = BadInput, what: str = "JSON", kind: type | None = None,
              allow_nan: bool = False):
    """Parse ``path`` strictly (no duplicated keys, no NaN/Infinity unless ``allow_nan``); ``error`` names the
    file. Nesting too deep to parse, a file too big for the memory budget and (with ``kind``, ``dict`` or
    ``list``) a top level of another type are refused the same way."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise error(f"{what} file {path} cannot be read ({exc})") from exc
    if size * JSON_PER_BYTE > memory_budget_bytes():
        raise error(f"{what} file {path} is {size:,} bytes: too big to parse within the memory budget")
    constant = {} if allow_nan else {"parse_constant": _no_constant}
    try:
        data = json.loads(path.read_text(), object_pairs_hook=_no_duplicates, **constant)
    except RecursionError:
        raise error(f"{what} file {path} is nested too deeply to be a {what} file") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError is a ValueError
        raise error(f"{what} file {path} is not valid JSON ({exc})") from exc
    if kind is not None and not isinstance(data, kind):
        raise error(f"{what} file {path} holds a JSON {_json_type(data)}, expected a JSON {_json_type(kind())}")
    return data


def _json_type(value) -> str:
    """The JSON name of a parsed value's type: object, array, string, number, true/false or null."""
    names = {dict: "object", list: "array", str: "string", bool: "true/false", type(None): "null"}
    return names.get(type(value), "number")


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
