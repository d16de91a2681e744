"""Small helpers shared by every module: seeds, devices, paths, atomic writes."""
from __future__ import annotations

import contextlib
import os
import random
import subprocess
import tempfile
from pathlib import Path

import numpy as np

HOME_ENV = "MINIMOTOVLA_HOME"  # where generated data, checkpoints and reports go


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
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available")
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
    path.mkdir(parents=True, exist_ok=True)
    return path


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
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def save_npz(path: str | os.PathLike, meta: dict, arrays: dict) -> Path:
    """Write ``arrays`` plus the JSON-able ``meta`` (stored as ``meta_json``) to a
    compressed ``.npz``, atomically. The format of episodes and point clouds."""
    import json

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, meta_json=np.array(json.dumps(meta)), **arrays)
    return Path(path)


def load_npz(path: str | os.PathLike, error: type[Exception], what: str) -> tuple[dict, dict]:
    """Read a file written by :func:`save_npz`: ``(arrays, meta)``. A missing,
    truncated or corrupt file raises ``error`` with a message naming ``what`` it should be."""
    import json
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
    return data, json.loads(str(data.pop("meta_json")))
