"""Trusted paths: names read from files stay inside their folder, outputs never replace inputs or the project's
own data, and a path that cannot be used (a symlink loop, a name too long, no write permission) is one clear
:class:`BadInput` before any work."""
from __future__ import annotations

import os
from pathlib import Path

from .errors import BadInput, cut


def repo_root() -> Path | None:
    """The source checkout this package lives in (editable install), if any."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").exists() else None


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


def check_no_links_out(folder, name: str = "output folder") -> None:
    """Refuse an output tree holding a symlink that leads outside it (its writes would land elsewhere)."""
    root = Path(folder)
    if not root.is_dir():
        return
    inside = root.resolve()
    for here, dirs, files in os.walk(root):  # does not follow links to folders: each is checked as a link
        for entry in (*dirs, *files):
            path = Path(here) / entry
            if path.is_symlink() and not path.resolve().is_relative_to(inside):
                raise BadInput(f"{name} {folder}: {path} is a symlink that leads outside it ({os.readlink(path)}); "
                               "remove it or choose another folder")


def resolve_path(path, name: str = "path") -> Path:
    """``path`` resolved; a symlink loop or a name longer than the filesystem allows is BadInput."""
    try:
        return Path(path).resolve()
    except RuntimeError:                 # Python 3.11's pathlib reports a loop so
        raise BadInput(f"{name} {cut(path)}: a symlink on the way leads nowhere (broken, or a loop)") from None
    except OSError as exc:
        raise BadInput(f"{name} {cut(path)}: {exc.strerror or exc}") from None


def check_separate(src, out, src_name: str = "--src", out_name: str = "--out") -> None:
    """Refuse a source and a destination folder that are the same or nested in each other."""
    a, b = resolve_path(src, src_name), resolve_path(out, out_name)
    if a == b or a.is_relative_to(b) or b.is_relative_to(a):
        raise BadInput(f"{src_name} {src} and {out_name} {out} are the same folder or nested in each other")


def check_writable_dir(folder, name: str = "output folder") -> Path:
    """Create ``folder`` if needed and check that files can be written there; else BadInput."""
    folder = Path(folder)
    probe = folder
    try:
        while not probe.exists():  # the nearest existing ancestor decides
            if probe.is_symlink():
                raise BadInput(f"{name} {folder}: {probe} is a symlink that leads nowhere (broken, or a loop)")
            probe = probe.parent
    except OSError as exc:     # a name longer than the filesystem allows, ...
        raise BadInput(f"{name} {cut(folder)}: {exc.strerror or exc}") from None
    resolve_path(folder, name)  # ... or a symlink loop further up
    if not probe.is_dir():
        raise BadInput(f"{name} {folder}: {probe} exists and is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise BadInput(f"{name} {folder} is not writable (read-only or no permission on {probe})")
    return folder


def folder_data_kind(folder) -> str | None:
    """What of the project's own data ``folder`` holds at its top level, or None: "an episode dataset" (a
    ``manifest.json`` without a lift ``report.json`` beside it), "lifted clouds" (both), "checkpoints" (``*.pt``),
    "notebooks" (``*.ipynb``)."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    if (folder / "manifest.json").exists():
        return "lifted clouds" if (folder / "report.json").exists() else "an episode dataset"
    for pattern, kind in (("*.pt", "checkpoints"), ("*.ipynb", "notebooks")):
        if next(folder.glob(pattern), None) is not None:
            return kind
    return None


def check_output_kind(folder, name: str, allowed=()) -> None:
    """Refuse an output ``folder`` that holds another kind of the project's data than ``allowed``
    (:func:`folder_data_kind`), or is the checkout's solution notebooks (or inside them)."""
    kind = folder_data_kind(folder)
    if kind is not None and kind not in allowed:
        raise BadInput(f"{name} {folder} holds {kind} of the project: it would be written over; choose another folder")
    notebooks = repo_root() / "notebooks" if repo_root() is not None else None
    if notebooks is not None and notebooks.is_dir() and Path(folder).resolve().is_relative_to(notebooks.resolve()):
        raise BadInput(f"{name} {folder} is inside the solution notebooks folder {notebooks}; choose another folder")


PROJECT_DATA = {".pt": "a checkpoint", ".safetensors": "a checkpoint", ".npz": "an episode or a lifted cloud"}


def check_writable_file(path, name: str = "output file", inputs=(), force: bool = False) -> Path:
    """A report's file path that can be (re)written atomically: not a folder, in a writable folder, none of the
    command's ``inputs`` (never, even with ``force``), and not a file of the project's own data (a checkpoint, an
    episode, a manifest) unless ``force``: a report never replaces what it reports on."""
    path = Path(path)
    check_writable_dir(path.parent, f"folder of {name}")
    try:
        path.is_dir()
    except OSError as exc:
        raise BadInput(f"{name} {cut(path)}: {exc.strerror or exc}") from None
    if path.is_dir():
        raise BadInput(f"{name} {path} is a folder, not a file")
    if path.exists():
        if any(Path(p).exists() and (os.path.samefile(path, p) or Path(p).is_dir()
               and path.resolve().is_relative_to(Path(p).resolve())) for p in inputs):  # or a file of an input folder
            raise BadInput(f"{name} {path} is an input of this command: it would be replaced; choose another file")
        kind = "a dataset manifest" if path.name == "manifest.json" else PROJECT_DATA.get(path.suffix.lower())
        if kind and not force:
            raise BadInput(f"{name} {path} is {kind} of the project: a report never replaces it; choose another file "
                           "(or --force)")
        if not os.access(path, os.W_OK):
            raise BadInput(f"{name} {path} is read-only")
    return path
