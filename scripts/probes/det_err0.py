"""Probe (research script, run on 2026-12-17; kept as run, only this header and the PROBE_DIR paths added):
first-frame detector error per task, object and target, with its bias and spread (px of 96). Needs boxes.npz,
truth2d.npz and starts.npy of ``boxes_mlp.py`` in $PROBE_DIR.

    MINIMOTOVLA_HOME=... PROBE_DIR=... python scripts/probes/det_err0.py
"""
import os
from pathlib import Path

PROBE_DIR = Path(os.environ.get("PROBE_DIR", "outputs/probes"))  # where the probes' intermediate files go
import numpy as np
from minimotovla.datasets.episode import load_episode
from minimotovla.train.stage2 import load_labeled
from minimotovla.sim import TASKS
if __name__ == "__main__":
    a = np.load(str(PROBE_DIR / "boxes.npz"))["S"]; b = np.load(str(PROBE_DIR / "truth2d.npz"))["S"]; st = np.load(str(PROBE_DIR / "starts.npy"))
    ds = load_labeled("classroom", 96, 0.1, None, False)
    per = {}
    for e, p in enumerate(ds.paths):
        t = TASKS[load_episode(p).task]; i = st[e]
        d = (a[i, 7:11] - b[i, 7:11]) * 0.25 * 96          # px of 96, [dy_o, dx_o, dy_t, dx_t]
        per.setdefault(t.name, []).append(d)
    for k, v in per.items():
        v = np.array(v); eo = np.linalg.norm(v[:, :2], axis=1); et = np.linalg.norm(v[:, 2:], axis=1)
        print(f"{k:22s} obj err mean {eo.mean():.2f} med {np.median(eo):.2f} bias {v[:, :2].mean(0).round(2)} sd {v[:, :2].std(0).round(2)} | tgt mean {et.mean():.2f} med {np.median(et):.2f} bias {v[:, 2:].mean(0).round(2)} sd {v[:, 2:].std(0).round(2)}")
