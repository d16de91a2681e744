"""Probe (research script, run on 2026-12-17; kept as run, only this header and the PROBE_DIR paths added; not
part of the package): the privileged policy's recipe (train/privileged.py: a flow-matching MLP, 12000 steps of 64)
fed box centres in image coordinates instead of true positions in metres. Which inputs let an MLP succeed?

    export MINIMOTOVLA_HOME=...           # with the classroom datasets;  PROBE_DIR: outputs/probes by default
    export S0PATH=data/stage0_classroom.pt   # the detector (the backbone 30e2b711 of 2026-12-15: git show e4c9843:data/stage0_classroom.pt)
    python scripts/probes/boxes_mlp.py build  $PROBE_DIR/boxes.npz     # detector centres of every labeled frame
    python scripts/probes/boxes_mlp.py truth2d $PROBE_DIR/boxes.npz $PROBE_DIR/truth2d.npz   # true centres
      (truth2d also writes $PROBE_DIR/starts.npy, the first sample of each episode, which latch reads)
    python scripts/probes/boxes_mlp.py train  FEATURES.npz OUT.pt [latch]   # latch: first frame's centres
    python scripts/probes/boxes_mlp.py eval   OUT.pt [latch | truth | truthlatch]
      (no flag: the detector at every decision; latch: the detector once, at the first decision;
       truth: the camera's projection of the true centres at every decision; truthlatch: that, once)

Evaluation: validation seeds (from 2,000,000), 12 episodes per in-domain task. Results: results/readout/README.md,
section 3; numbers in results/readout/probes/results.json ("mlp_probes").
"""
import os
from pathlib import Path

PROBE_DIR = Path(os.environ.get("PROBE_DIR", "outputs/probes"))  # where the probes' intermediate files go
"""Research: the privileged MLP recipe fed stage 0's detected box centres instead of true positions."""
import sys, time, json
import numpy as np, torch
from minimotovla import flow
from minimotovla.datasets.episode import load_episode
from minimotovla.datasets.split import Moments
from minimotovla.datasets.stage2 import GRIPPER, Stage2Stats
from minimotovla.train import grounding
from minimotovla.train.checkpoint import load_stage0, stage0_path
from minimotovla.train.stage2 import load_labeled
from minimotovla.train.loop import lr_at
from minimotovla.train.privileged import TASK_NAMES
from minimotovla.model.vlm import images_from_uint8
import torch.nn as nn

F = 7 + 4 + len(TASK_NAMES)

class MLP(nn.Module):
    def __init__(s, w=256):
        super().__init__()
        s.net = nn.Sequential(nn.Linear(F + 28 + 64, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU(), nn.Linear(w, 28))
    def forward(s, st, x, tau):
        return s.net(torch.cat([st, x.flatten(1), flow.sinusoidal_embedding(tau, 64)], 1)).view(-1, 4, 7)

def feats(q, task, g):
    return np.concatenate([q, (np.asarray(g) - 0.5) / 0.25, np.eye(len(TASK_NAMES))[TASK_NAMES.index(task)]]).astype(np.float32)

def build(cache):
    vlm, tok, cfg, _ = load_stage0(__import__("os").environ.get("S0PATH") or stage0_path("classroom", None, None), "classroom")
    ds = load_labeled("classroom", 96, 0.1, None, True)
    t0 = time.time()
    boxes = grounding.dataset_centres(vlm, tok, ds, True)
    print("detect", time.time() - t0)
    S, A, V = [], [], []
    for e in range(len(ds.paths)):
        ep = load_episode(ds.paths[e])
        for f in range(len(ep.q) - 4):
            S.append(feats(ep.q[f], ep.task, boxes[e][f])); A.append(ep.actions[f:f + 4]); V.append(bool(ds.val_episode[e]))
    np.savez(cache, S=np.stack(S), A=np.stack(A).astype(np.float32), V=np.array(V))

LATCH = False
TRUTH = False

def latch(S):
    """every frame gets its episode's first-frame boxes (episodes: runs where q[0] row index restarts)"""
    import numpy as np
    S = S.copy(); d = np.load(str(PROBE_DIR / "starts.npy"))
    for a, b in zip(d[:-1], d[1:]):
        S[a:b, 7:11] = S[a, 7:11]
    return S

def train(cache, out, steps=12000, batch=64, seed=0):
    d = np.load(cache); S, A, V = d["S"], d["A"], d["V"]
    if LATCH: S = latch(S)
    torch.manual_seed(seed)
    ms, ma = Moments(F), Moments(7); ms.add(S[~V]); ma.add(A[~V].reshape(-1, 7))
    s, a = ms.stats("f"), ma.stats("action"); s.mean[11:], s.std[11:] = 0, 1; a.mean[GRIPPER], a.std[GRIPPER] = .5, .5
    st = Stage2Stats(a, a)
    s_t = torch.from_numpy(s.normalize(S).astype(np.float32)); x_t = st.actions.normalize(torch.from_numpy(A))
    tr, va = np.flatnonzero(~V), np.flatnonzero(V)[:512]
    m = MLP(); opt = torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=0); rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed + 1); eps_v, tau_v = torch.randn(len(va), 4, 7, generator=g), flow.sample_tau(len(va), g)
    best, bv = None, 9e9
    for step in range(steps):
        for grp in opt.param_groups: grp["lr"] = lr_at(step, 1e-3, 200)
        i = tr[rng.integers(len(tr), size=batch)]
        loss = flow.flow_matching_loss(lambda x, tau: m(s_t[i], x, tau), x_t[i], generator=g)
        opt.zero_grad(); loss.backward(); torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0); opt.step()
        if (step + 1) % 250 == 0:
            with torch.no_grad():
                v = float(flow.flow_matching_loss(lambda x, tau: m(s_t[va], x, tau), x_t[va], eps_v, tau_v))
            if v < bv: bv, best = v, {k: t.clone() for k, t in m.state_dict().items()}
    print("best val", bv)
    torch.save({"model": best, "s": s.to_dict(), "a": st.to_dict()}, out)

class Policy:
    name = "boxes MLP"
    def __init__(self, path):
        from minimotovla.datasets.split import AxisStats
        ck = torch.load(path, weights_only=True)
        self.m = MLP(); self.m.load_state_dict(ck["model"]); self.m.eval()
        self.s, self.st = AxisStats.from_dict(ck["s"]), Stage2Stats.from_dict(ck["a"])
        self.vlm, self.tok, _, _ = load_stage0(__import__("os").environ.get("S0PATH") or stage0_path("classroom", None, None), "classroom"); self.vlm.eval()
        self.used_seeds = set()
    def reset(self, world, seed):
        self.gen = torch.Generator().manual_seed(int(seed)); self.last = None; self.task = world.task.name
    @torch.no_grad()
    def act(self, obs):
        if TRUTH and LATCH and self.last is not None:
            g = self.last; t = obs["world"].task
            s = torch.from_numpy(self.s.normalize(feats(obs["q"], t.name, g)))[None]
            x = flow.euler_sample(lambda x, tau: self.m(s.float(), x, tau), torch.randn(1, 4, 7, generator=self.gen), num_steps=10)
            return self.st.decode_actions(x[0].double()).numpy()
        if TRUTH:
            w = obs["world"]; t = w.task; g = np.full(4, 0.5); H, W = np.asarray(obs["image"]).shape[:2]
            for j, name in enumerate((t.obj, t.target)):
                if name is None: continue
                uv, _ = w.project(w.body_pose(name)[0][None])
                g[2 * j:2 * j + 2] = uv[0, 1] / H, uv[0, 0] / W
            self.last = g
            s = torch.from_numpy(self.s.normalize(feats(obs["q"], t.name, g)))[None]
            x = flow.euler_sample(lambda x, tau: self.m(s.float(), x, tau), torch.randn(1, 4, 7, generator=self.gen), num_steps=10)
            return self.st.decode_actions(x[0].double()).numpy()
        img = images_from_uint8(np.asarray(obs["image"])[None])
        if LATCH and self.last is not None:
            g = self.last[None]
        else:
            g = grounding.fill_missing(grounding.detect_centres(self.vlm, self.tok, img, [obs["instruction"]]), self.last)
        self.last = g[-1]
        task = grounding.task_of(obs["instruction"]).name
        s = torch.from_numpy(self.s.normalize(feats(obs["q"], task, g[-1])))[None]
        x = flow.euler_sample(lambda x, tau: self.m(s.float(), x, tau), torch.randn(1, 4, 7, generator=self.gen), num_steps=10)
        return self.st.decode_actions(x[0].double()).numpy()

def evaluate(path, per_task=12):
    from minimotovla.evaluate.rollout import rollout_episode
    from minimotovla.evaluate.seeds import task_seeds
    pol = Policy(path); res = {}
    for task in ["red_cube_on_plate", "green_cube_in_basket", "blue_cube_on_towel", "stack_red_on_yellow"]:
        r = [rollout_episode(pol, task, s) for s in task_seeds(task, per_task, "val")]
        res[task] = {k: float(np.mean([getattr(x, k) for x in r])) for k in ("success", "reached", "grasped")}
        print(task, res[task], flush=True)
    print("mean success", np.mean([v["success"] for v in res.values()]), "grasped", np.mean([v["grasped"] for v in res.values()]))

if __name__ == "__main__":
    cmd = sys.argv[1]
    LATCH = len(sys.argv) > 3 and sys.argv[-1] == "latch"
    TRUTH = sys.argv[-1] in ("truth", "truthlatch")
    LATCH = LATCH or sys.argv[-1] == "truthlatch"
    if cmd == "build": build(sys.argv[2])
    if cmd == "train": train(sys.argv[2], sys.argv[3])
    if cmd == "truth2d":   # S with the true projected centres instead of detected ones
        from minimotovla.datasets.episode import load_episode
        from minimotovla.geometry import project_world
        from minimotovla.sim import TASKS
        d = np.load(sys.argv[2]); S = d["S"].copy(); ds = load_labeled("classroom", 96, 0.1, None, False); k = 0
        for p in ds.paths:
            ep = load_episode(p); t = TASKS[ep.task]; H, W = ep.seg_body.shape[1:3]
            for f in range(len(ep.q) - 4):
                for j, name in enumerate((t.obj, t.target)):
                    if name is None: continue
                    uv, _ = project_world(ep.body_pos[f, ep.body_names.index(name)][None], ep.K, ep.T_world_cam)
                    S[k, 7 + 2 * j:9 + 2 * j] = (np.array([uv[0, 1] / H, uv[0, 0] / W]) - 0.5) / 0.25
                k += 1
        np.savez(sys.argv[3], S=S, A=d["A"], V=d["V"])
        from minimotovla.datasets.episode import load_episode
        ds = load_labeled("classroom", 96, 0.1, None, False); st = [0]
        for p in ds.paths: st.append(st[-1] + len(load_episode(p).q) - 4)
        np.save(str(PROBE_DIR / "starts.npy"), np.array(st)); print(st[-1])
    if cmd == "eval": evaluate(sys.argv[2])
