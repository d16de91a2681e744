"""``python -m minimotovla fingerprint``: did two machines generate the same data?

    python -m minimotovla fingerprint [--preset P] [--datasets labeled,unlabeled,human] [--json OUT]

Content hashes of a home's datasets (``generate``) and lifted clouds (``lift``), one per array kind, so
that two machines that generated and lifted the same seeds can compare them bit for bit and see where
a difference starts: physics (``q``, ``actions``, ``body_pos``), rendering (``rgb``, ``depth``,
``mask``) or lifting (``points``, ``tracks_2d``, ``valid``, ...). On one machine generation is
deterministic: an episode rendered again in a fresh process equals the stored one bit for bit.

Each hash is the first 16 hex digits of one SHA-256 over that array's raw bytes in every ``ep_*.npz``
of the folder, in file-name order (the failed episodes kept beside the manifest's ones included). An
array that a file lacks adds nothing, so the video-only datasets' ``q`` and ``actions`` are the hash of
nothing, ``e3b0c44298fc1c14``. A lifted cloud's ``meta_json`` holds timings and is left out.

Folders read, under ``$MINIMOTOVLA_HOME`` (default ``outputs/``), for each dataset ``d`` of ``--datasets``:

- ``datasets/<data preset>/<d>/``; ``labeled`` adds the preset's own labeled set where it has one
  (``sim/generate.py: LABELED``: ``labeled_150`` for ``frozen``). A missing or empty folder is an error.
- ``lifted/<data preset>/<d>/<variant>/``, the preset's lifting variant (``lifting/config.py:
  preset_config``); a dataset not lifted is listed as such and left out of the JSON.

The JSON (``--json``) has the form of ``results/experiment/frozen150_boxes/fingerprint_2026-12-21.json``
(``--preset frozen`` on the classroom data): the machine and the versions of Python, MuJoCo and torch,
then ``{"files": N, "<array>": "<hash>", ...}`` per folder. Compare two machines' files key by key.
"""
from __future__ import annotations

import hashlib
import json
import platform
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..presets import check_preset, current_preset
from ..utils import BadInput, atomic_write_text, check_writable_file

DATASETS = ("labeled", "unlabeled", "human")  # sim/tasks.py: DATASETS, in the order the JSON lists them
EPISODE_ARRAYS = ("q", "actions", "body_pos", "rgb", "depth", "mask")  # physics, then rendering
NOT_HASHED = ("meta_json",)  # per-file metadata (a lifted cloud's timings): not content
REFUSED_SUFFIXES = (".pt", ".pth", ".npz")  # checkpoints and the project's data files are never written over
UNREADABLE = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)  # a truncated or corrupt npz


@dataclass(frozen=True)
class Sources:
    """The folders one fingerprint reads, each under the name its JSON key gets."""

    preset: str     # the preset asked for (its data preset's folders are read: ``frozen`` -> ``classroom``)
    variant: str    # the lifting variant folder, e.g. ``mask-render-metric-n200-n_queries_4``
    datasets: dict  # "datasets/<name>" -> folder of episodes (each must hold ep_*.npz)
    lifted: dict    # "lifted/<name>" -> folder of lifted clouds (absent or empty: not lifted)


def episode_files(folder: Path) -> list[Path]:
    """Every ``ep_*.npz`` of ``folder``, in file-name order."""
    return sorted(Path(folder).glob("ep_*.npz"))


def sources(preset: str | None = None, datasets=DATASETS, root=None) -> Sources:
    """The folders of ``preset``'s ``datasets`` (default: all three) in ``root`` (default: the home)."""
    from ..lifting.cli import lifted_dir
    from ..lifting.config import preset_config
    from ..sim.generate import LABELED, dataset_dir, labeled_dir

    preset = check_preset(preset or current_preset())
    unknown = sorted(set(datasets) - set(DATASETS))
    if not datasets or unknown:
        raise BadInput(f"--datasets must be a comma-separated subset of {','.join(DATASETS)}, got {','.join(datasets)!r}")
    names = [d for d in DATASETS if d in datasets]
    cfg, base = preset_config(preset), dataset_dir(preset, root)
    folders = {}
    for name in names:
        folders[f"datasets/{name}"] = base / name
        if name == "labeled" and preset in LABELED:           # the preset's own, bigger labeled set
            own = labeled_dir(preset, root)
            folders[f"datasets/{own.name}"] = own
    lifted = {f"lifted/{name}": lifted_dir(preset, name, cfg, root) for name in names}
    return Sources(preset, cfg.variant(), folders, lifted)


def check_sources(src: Sources) -> None:
    """Every dataset folder holds episodes; else BadInput naming the folders and the command that fills them."""
    empty = [str(folder) for folder in src.datasets.values() if not episode_files(folder)]
    if empty:
        raise BadInput(f"no episodes (ep_*.npz) in {', '.join(empty)}: "
                       f"run `python -m minimotovla generate --preset {src.preset}` first")


def digest(files, keys) -> dict:
    """One SHA-256 per array name in ``keys`` over ``files`` in order, as 16 hex digits."""
    h = {k: hashlib.sha256() for k in keys}
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                for k in keys:
                    if k in z.files:
                        h[k].update(np.ascontiguousarray(z[k]).tobytes())
        except UNREADABLE as exc:
            raise BadInput(f"{f} is not a readable npz ({exc})") from exc
    return {k: v.hexdigest()[:16] for k, v in h.items()}


def lifted_arrays(first: Path) -> list[str]:
    """The array names a lifted cloud holds (from the folder's first file), content only, sorted."""
    try:
        with np.load(first, allow_pickle=False) as z:
            return sorted(k for k in z.files if k not in NOT_HASHED)
    except UNREADABLE as exc:
        raise BadInput(f"{first} is not a readable npz ({exc})") from exc


def fingerprint(src: Sources) -> dict:
    """The fingerprint (module docstring) of the folders of ``src``; lifted sets not there are left out."""
    import mujoco
    import torch

    check_sources(src)
    out = {"machine": platform.machine(), "python": platform.python_version(), "mujoco": mujoco.__version__,
           "torch": torch.__version__}
    for key, folder in src.datasets.items():
        files = episode_files(folder)
        out[key] = {"files": len(files), **digest(files, EPISODE_ARRAYS)}
    for key, folder in src.lifted.items():
        files = episode_files(folder)
        if files:
            out[key] = {"files": len(files), **digest(files, lifted_arrays(files[0]))}
    return out


def read_files(src: Sources) -> list[Path]:
    """Every file a fingerprint of ``src`` reads."""
    return [f for folder in (*src.datasets.values(), *src.lifted.values()) for f in episode_files(folder)]


def check_json_out(path, src: Sources) -> Path:
    """``--json``: a ``.json`` file that is no manifest, checkpoint, data file or file the fingerprint
    reads, in a writable folder; else BadInput (nothing is written)."""
    path = Path(path)
    if path.suffix in REFUSED_SUFFIXES or path.suffix != ".json" or path.name == "manifest.json":
        raise BadInput(f"--json {path}: give a new .json file (a checkpoint, .npz or manifest.json is never written over)")
    inside = [folder for folder in (*src.datasets.values(), *src.lifted.values())
              if path.resolve().is_relative_to(Path(folder).resolve())]
    if inside or path.resolve() in {f.resolve() for f in read_files(src)}:
        raise BadInput(f"--json {path} lies in a folder this fingerprint reads ({inside[0] if inside else path})")
    return check_writable_file(path, "--json")


def format_table(fp: dict, src: Sources) -> str:
    """The fingerprint as a Markdown table, one row per folder and array, and the sets not lifted."""
    lines = [f"fingerprint of preset {src.preset} (lifting variant {src.variant})",
             f"machine {fp['machine']}, python {fp['python']}, mujoco {fp['mujoco']}, torch {fp['torch']}", "",
             "| set | files | array | sha256 (16 hex) |", "|---|---|---|---|"]
    for key in (*src.datasets, *src.lifted):
        if key in fp:
            lines += [f"| {key} | {fp[key]['files']} | {k} | {v} |" for k, v in fp[key].items() if k != "files"]
    missing = [key for key in src.lifted if key not in fp]
    if missing:
        lines += ["", f"not lifted: {', '.join(missing)} (`python -m minimotovla lift --preset {src.preset}`)"]
    return "\n".join(lines)


# ------------------------------------------------------------------ CLI
def add_arguments(parser) -> None:
    parser.add_argument("--preset", default=None,
                        help="whose data: tiny | smoke | classroom | long | frozen | transfer (default: the current preset)")
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma-separated subset of labeled,unlabeled,human")
    parser.add_argument("--json", default=None, metavar="OUT", help="also write the fingerprint to this new .json file")


def check_args(args) -> tuple[Sources, Path | None]:
    """Every setting before any work: the folders to read and the JSON to write."""
    names = [d.strip() for d in args.datasets.split(",") if d.strip()]
    if len(set(names)) != len(names):
        raise BadInput(f"--datasets names a dataset twice: {args.datasets!r}")
    src = sources(args.preset, names)
    check_sources(src)
    return src, (None if args.json is None else check_json_out(args.json, src))


def main(args) -> int:
    src, out = check_args(args)
    fp = fingerprint(src)
    print(format_table(fp, src))
    if out is not None:
        atomic_write_text(out, json.dumps(fp, indent=1) + "\n")
        print(f"wrote {out}")
    return 0
