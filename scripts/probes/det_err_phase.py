"""Probe (research script, run on 2026-12-17; kept as run, only this header changed): box-centre error of
the detector on every classroom labeled frame, for the task's object and its target, by fifth of the episode,
against the camera's projection of the true centre (what the policy is trained on) and against the box of the
visible pixels (what stage 0 is trained to answer). Needs the detector's centres from ``boxes_mlp.py build``
($BOXES) and the true ones from ``boxes_mlp.py truth2d`` ($TRUTH). Results: results/readout/README.md, section 6.

    MINIMOTOVLA_HOME=... BOXES=.../boxes.npz TRUTH=.../truth2d.npz python scripts/probes/det_err_phase.py
"""
import os

import numpy as np
from minimotovla.train.stage2 import load_labeled
from minimotovla.datasets.episode import load_episode
from minimotovla.sim import TASKS
from minimotovla.geometry import project_world
d, t = np.load(os.environ["BOXES"]), np.load(os.environ["TRUTH"])
S, G = d['S'][:, 7:11] * 0.25 + 0.5, t['S'][:, 7:11] * 0.25 + 0.5
ds = load_labeled("classroom", 96, 0.1, None, False)
k = 0; rows = []
for e in range(len(ds.paths)):
    ep = load_episode(ds.paths[e]); task = TASKS[ep.task]; T = len(ep.q) - 4
    H, W = ep.seg_body.shape[1:3]
    for f in range(T):
        r = [f / T]
        for j, name in enumerate((task.obj, task.target)):
            if name is None:
                r += [np.nan] * 3; continue
            m = ep.seg_body[f] == ep.body_names.index(name); ys, xs = np.nonzero(m)
            bc = np.array([(ys.min() + ys.max() + 1) / 2 / H, (xs.min() + xs.max() + 1) / 2 / W]) if len(ys) else np.full(2, np.nan)
            det, tru = S[k, 2*j:2*j+2], G[k, 2*j:2*j+2]
            r += [np.linalg.norm(det - tru) * 96, np.linalg.norm(det - bc) * 96, np.linalg.norm(bc - tru) * 96]
        rows.append(r); k += 1
r = np.array(rows)
for j, name in enumerate(("object", "target")):
    c = 1 + 3 * j
    print(name, "det-vs-proj {:.2f}/{:.2f} det-vs-maskbox {:.2f}/{:.2f} maskbox-vs-proj {:.2f}/{:.2f}".format(*tuple(x for i in range(3) for x in (np.nanmean(r[:, c+i]), np.nanmedian(r[:, c+i])))))
    for lo in np.arange(0, 1, 0.2):
        s = (r[:, 0] >= lo) & (r[:, 0] < lo + 0.2)
        print(f"  {lo:.1f}", " ".join(f"{np.nanmean(r[s, c+i]):.2f}/{np.nanmedian(r[s, c+i]):.2f}" for i in range(3)))
