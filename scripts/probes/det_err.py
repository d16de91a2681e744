"""Probe (research script, run on 2026-12-17; kept as run, only this header and the PROBE_DIR paths added):
the detector's box centre of the task's object on every classroom labeled frame against the camera's projection
of its true centre, by phase of the episode. Needs $PROBE_DIR/boxes.npz from ``boxes_mlp.py build`` (run it once
per backbone). Results: results/readout/README.md, section 3; numbers in results/readout/probes/results.json
("detector_error_px96_by_phase").

    MINIMOTOVLA_HOME=... PROBE_DIR=... python scripts/probes/det_err.py
"""
import os
from pathlib import Path

PROBE_DIR = Path(os.environ.get("PROBE_DIR", "outputs/probes"))  # where the probes' intermediate files go
import numpy as np
from minimotovla.datasets.episode import load_episode
from minimotovla.train.stage2 import load_labeled
from minimotovla.sim import TASKS
from minimotovla.geometry import project_world
if __name__ == "__main__":
    d = np.load(str(PROBE_DIR / "boxes.npz")); S = d["S"]
    ds = load_labeled("classroom", 96, 0.1, None, False)
    k = 0; rows = []
    for e in range(len(ds.paths)):
        ep = load_episode(ds.paths[e]); task = TASKS[ep.task]
        io = ep.body_names.index(task.obj)
        H, W = ep.seg_body.shape[1:3]
        T = len(ep.q) - 4
        for f in range(T):
            g = S[k, 7:9] * 0.25 + 0.5; k += 1
            m = ep.seg_body[f] == io
            ys, xs = np.nonzero(m)
            uv, _ = project_world(ep.body_pos[f, io][None], ep.K, ep.T_world_cam)
            pc = np.array([uv[0, 1] / H, uv[0, 0] / W])
            bc = np.array([(ys.min() + ys.max() + 1) / 2 / H, (xs.min() + xs.max() + 1) / 2 / W]) if len(ys) else np.full(2, np.nan)
            lifted = ep.body_pos[f, io, 2] - ep.body_pos[0, io, 2] > 0.01
            rows.append((f / T, len(ys), np.linalg.norm(g - bc) * 96, np.linalg.norm(g - pc) * 96, lifted))
    assert k == len(S)
    r = np.array(rows, float)
    print("frames", len(r), "mask-box err px96 median/mean", np.nanmedian(r[:, 2]), np.nanmean(r[:, 2]), "proj err", np.median(r[:, 3]), r[:, 3].mean())
    for lo in np.arange(0, 1, 0.2):
        s = (r[:, 0] >= lo) & (r[:, 0] < lo + 0.2)
        print(f"phase {lo:.1f}: box err med {np.nanmedian(r[s,2]):.2f} mean {np.nanmean(r[s,2]):.2f}  proj err med {np.median(r[s,3]):.2f} mean {r[s,3].mean():.2f} >3px {np.mean(r[s,3]>3):.2f}  lifted {r[s,4].mean():.2f}  vis px {np.median(r[s,1]):.0f}")
    f0 = r[:, 0] == 0
    print("first frames: proj err med", np.median(r[f0, 3]), "mean", r[f0, 3].mean())
    for lf in (0, 1):
        s = r[:, 4] == lf
        print("lifted", lf, "proj err med", np.median(r[s, 3]), "mean", r[s, 3].mean())
