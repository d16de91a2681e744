"""Probe (research script, run on 2026-12-17; kept as run, only this header and the import path changed; not
part of the package): the MLP of boxes_mlp.py, trained on true box centres, with another budget
(steps x batch) or with Gaussian noise of NOISE_PX pixels added to the training centres; run with the shipped
detector at every decision (validation seeds, 12 episodes per in-domain task).

    export MINIMOTOVLA_HOME=...   PROBE_DIR=...   # truth2d.npz from boxes_mlp.py (see its docstring)
    python scripts/probes/mlp_budget.py STEPS BATCH NOISE_PX OUT.pt
    (run: 3000 32 0; 12000 64 2.0; 24000 64 0)

Results: results/readout/probes/results.json ("mlp_budget_probes"), results/readout/README.md, section 5.
"""
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import boxes_mlp as b
from minimotovla import flow
from minimotovla.datasets.split import Moments
from minimotovla.datasets.stage2 import GRIPPER, Stage2Stats
from minimotovla.train.loop import lr_at

def train(cache, out, steps, batch, noise_px, seed=0):
    d = np.load(cache); S, A, V = d["S"], d["A"], d["V"]
    torch.manual_seed(seed)
    ms, ma = Moments(b.F), Moments(7); ms.add(S[~V]); ma.add(A[~V].reshape(-1, 7))
    s, a = ms.stats("f"), ma.stats("action"); s.mean[11:], s.std[11:] = 0, 1; a.mean[GRIPPER], a.std[GRIPPER] = .5, .5
    st = Stage2Stats(a, a)
    x_t = st.actions.normalize(torch.from_numpy(A))
    tr, va = np.flatnonzero(~V), np.flatnonzero(V)[:512]
    m = b.MLP(); opt = torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=0); rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed + 1); eps_v, tau_v = torch.randn(len(va), 4, 7, generator=g), flow.sample_tau(len(va), g)
    sig = noise_px / 96 / 0.25           # S's box columns are (g - 0.5) / 0.25, g in image fractions
    s_va = torch.from_numpy(s.normalize(S[va]).astype(np.float32))
    best, bv = None, 9e9
    for step in range(steps):
        for grp in opt.param_groups: grp["lr"] = lr_at(step, 1e-3, 200)
        i = tr[rng.integers(len(tr), size=batch)]
        Si = S[i].copy(); Si[:, 7:11] += rng.normal(0, sig, size=(batch, 4)) * (Si[:, 7:11] != 0)
        si = torch.from_numpy(s.normalize(Si).astype(np.float32))
        loss = flow.flow_matching_loss(lambda x, tau: m(si, x, tau), x_t[i], generator=g)
        opt.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0); opt.step()
        if (step + 1) % 250 == 0:
            with torch.no_grad():
                v = float(flow.flow_matching_loss(lambda x, tau: m(s_va, x, tau), x_t[va], eps_v, tau_v))
            if v < bv: bv, best = v, {k: t.clone() for k, t in m.state_dict().items()}
    print(out, "best val", bv, flush=True)
    torch.save({"model": best, "s": s.to_dict(), "a": st.to_dict()}, out)

if __name__ == "__main__":
    steps, batch, noise, out = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    train(str(Path(os.environ.get("PROBE_DIR", "outputs/probes")) / "truth2d.npz"), out, steps, batch, noise)
    b.evaluate(out)
