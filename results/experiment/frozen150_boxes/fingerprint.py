"""Content hashes of a home's classroom datasets and lifted clouds, one per array kind.

Written for the question `README.md` leaves open ("The same seed trained twice differs"): are the
datasets that two machines generate and lift from the same seeds bit for bit the same? Physics
(`q`, `body_pos`), rendering (`rgb`, `depth`, `mask`) and lifting (`points`, `tracks_2d`, ...) are
hashed apart, so a difference says where it starts. On one machine a re-rendered episode equals the
stored one bit for bit (checked 2026-12-21, tenth session).

    python results/experiment/frozen150_boxes/fingerprint.py HOME > fingerprint_<date>.json

HOME is the MINIMOTOVLA_HOME that `generate --preset classroom`, `generate --preset frozen
--datasets labeled` and `lift --preset classroom` filled. Compare with the committed
`fingerprint_*.json` (a 16-hex prefix of each SHA-256).
"""
import hashlib
import json
import platform
import sys
import zipfile
from pathlib import Path

import numpy as np

LIFTED = "mask-render-metric-n200-n_queries_4"        # the classroom lifting variant (4 query frames)
EPISODE_KEYS = ["q", "actions", "body_pos", "rgb", "depth", "mask"]


def digest(files, keys) -> dict:
    # one SHA-256 per array name over the files in name order (absent arrays hash nothing)
    h = {k: hashlib.sha256() for k in keys}
    for f in files:
        try:
            with np.load(f) as z:
                for k in keys:
                    if k in z.files:
                        h[k].update(np.ascontiguousarray(z[k]).tobytes())
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:   # name the bad file
            raise ValueError(f"{f} is not a readable npz ({e})") from e
    return {k: v.hexdigest()[:16] for k, v in h.items()}


def fingerprint(home: Path) -> dict:
    import mujoco
    import torch

    out = {"machine": platform.machine(), "python": platform.python_version(), "mujoco": mujoco.__version__,
           "torch": torch.__version__}
    for d in ("labeled", "labeled_150", "unlabeled", "human"):
        files = sorted((home / "datasets" / "classroom" / d).glob("ep_*.npz"))
        out[f"datasets/{d}"] = {"files": len(files), **digest(files, EPISODE_KEYS)}
    for d in ("labeled", "unlabeled", "human"):
        files = sorted((home / "lifted" / "classroom" / d / LIFTED).glob("ep_*.npz"))
        try:
            with np.load(files[0]) as z:
                keys = sorted(k for k in z.files if k != "meta_json")   # meta_json holds timings
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{files[0]} is not a readable npz ({e})") from e
        out[f"lifted/{d}"] = {"files": len(files), **digest(files, keys)}
    return out


def missing(home: Path) -> list[str]:
    # the folders fingerprint() reads that hold no episode
    folders = [home / "datasets" / "classroom" / d for d in ("labeled", "labeled_150", "unlabeled", "human")]
    folders += [home / "lifted" / "classroom" / d / LIFTED for d in ("labeled", "unlabeled", "human")]
    return [str(f) for f in folders if not any(f.glob("ep_*.npz"))]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("error: usage: fingerprint.py HOME (the MINIMOTOVLA_HOME holding the classroom data)", file=sys.stderr)
        sys.exit(2)
    gaps = missing(Path(sys.argv[1]))
    if gaps:
        print(f"error: no episodes in {', '.join(gaps)}", file=sys.stderr)
        sys.exit(2)
    try:
        result = fingerprint(Path(sys.argv[1]))
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:   # a truncated or corrupt npz
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(result, indent=1))
