"""``python -m minimotovla offline CHECKPOINT``: the checks before any rollout, on validation episodes.

- **Stage 1** (a ``stage1.pt``): for each video dataset of the run, on its validation
  episodes (scenes the model never trained on), the error of the sampled future clouds
  against the lifted targets -- mean distance over valid point-steps, in millimetres (pixels
  for ``tracks-2d``) -- beside two baselines: *constant position* (no change) and *constant
  velocity* (p_{t-1+k} - p_{t-1} = (k + 1)(p_{t-1} - p_{t-2}), zero where p_{t-2} is missing).
- **Stage 2** (a ``stage2.pt``): on the validation demos, the open-loop error of the sampled
  action chunk per dimension (mm, degrees, closedness) and the gripper open/close accuracy
  (closedness above 0.5 or not), beside the mean-action baseline (the training mean); the
  model's expected chunk (below) too, though a policy executes samples.
  A sample is one draw of a generative model: where the future is uncertain (when the next
  stroke starts, tracking noise), one draw is further from the truth than the mean. So stage 1
  also reports the model's **expected** future, E[x | o] as the network itself estimates it
  (the clean estimate at tau = 0, ``flow.clean_estimate``, averaged over 4 noises): the point
  prediction set beside the two point baselines, and the one ``beats_both_baselines`` and
  ``language_used`` judge. The mean of 4 sampled chunks, one sample, and the error of the
  chunk's centroid (the mean change of the valid points: where the hand goes) are reported too,
  and ``sampler_path``: the clean estimate at every Euler step on the sampler's own path and on the
  true noisy chunk (:func:`sampler_path`), which shows where sampling drifts.
- **Language is used**: the same samples with a *swapped* instruction (another task's, fixed
  order): a model that reads the instruction is closer to the truth with the right one.

Sampling uses 10 Euler steps and fixed noise (seed 0), so the numbers are reproducible.
The JSON is printed and written beside the checkpoint (``offline_stage<N>.json``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .. import flow
from ..datasets.stage1 import Stage1Stats, point_state, sample_arrays
from ..sim.tasks import TASKS
from ..utils import atomic_write_text, check_int, check_writable_file, recorded_path
from .runs import load_run, model_from_run, tokens_for

INSTRUCTIONS = [t.instruction for t in TASKS.values()]
MAX_SAMPLES = 100_000
MEAN_OF = 4  # stage 1 also scores the mean of this many sampled chunks (an estimate of the conditional mean)


def swapped(instruction: str) -> str:
    """Another task's instruction: the next one in the task table (cyclic)."""
    i = INSTRUCTIONS.index(instruction) if instruction in INSTRUCTIONS else -1
    return INSTRUCTIONS[(i + 1) % len(INSTRUCTIONS)]


@torch.no_grad()
def sample_chunks(model, tok, images, instructions, state, io: str, seed: int = 0, batch: int = 32,
                  expected: bool = False) -> torch.Tensor:
    """Chunks (N, c, *elem) sampled with fixed noise, in batches; ``expected``: the model's expected
    chunk from that noise instead (``MotoVLA.expected``, one Predictor pass)."""
    g = torch.Generator().manual_seed(seed)
    elem = model.predictor.io[io].elem_shape
    noise = torch.randn(len(images), model.cfg.predictor.chunk, *elem, generator=g)
    out = []
    for i in range(0, len(images), batch):
        tokens, valid = tokens_for(tok, instructions[i:i + batch])
        args = (images[i:i + batch], tokens, valid, state[i:i + batch])
        out.append(model.expected(*args, noise[i:i + batch], io) if expected else
                   model.sample(*args, io=io, noise=noise[i:i + batch]))
    return torch.cat(out)


def _val_rows(n_val: int, n: int) -> np.ndarray:
    return np.sort(np.random.default_rng(0).permutation(n_val)[:n])


@torch.no_grad()
def sampler_path(model, tok, b: dict, state, x_true, io: str, denorm, dist, steps: int = 10, batch: int = 32) -> dict:
    """Where sampling goes wrong, if it does: at each Euler step tau_k the model's clean estimate
    (``flow.clean_estimate``) on its own path, and on the *true* noisy chunk noisy_sample(x, eps, tau_k)
    with the same eps, each as ``dist`` to the truth. A good denoiser improves on true inputs as tau grows;
    a sampler that keeps too much noise drifts on its own path."""
    on_path, on_truth = [], []
    for i in range(0, len(state), batch):
        sl = slice(i, i + batch)
        tokens, valid = tokens_for(tok, b["instruction"][sl])
        h = model.encode_prefix(b["image"][sl], tokens, valid)
        eps = torch.randn(x_true[sl].shape, generator=torch.Generator().manual_seed(i))
        x, est_path, est_true = eps, [], []
        for k in range(steps):
            tau = torch.full((len(eps),), k / steps)
            v = model.velocity(h, state[sl], x, tau, io)
            est_path.append(flow.clean_estimate(v, x, tau))
            xt = flow.noisy_sample(x_true[sl], eps, tau)
            est_true.append(flow.clean_estimate(model.velocity(h, state[sl], xt, tau, io), xt, tau))
            x = x + v / steps
        on_path.append(torch.stack(est_path, 1))                                     # (B, steps, c, ...)
        on_truth.append(torch.stack(est_true, 1))
    P, T = torch.cat(on_path), torch.cat(on_truth)                                   # (N, steps, c, ...)
    return {"tau": [k / steps for k in range(steps)],
            "on_path": [dist(denorm(P[:, k])) for k in range(steps)],
            "on_true_x_tau": [dist(denorm(T[:, k])) for k in range(steps)]}


def velocity_baseline(ds, e: int, f: int, b: int) -> np.ndarray:
    """(c, n, D) constant-velocity changes (k + 1)(p_f - p_{f-1}), zero where frame f-1 is missing/invalid
    (the last change ``dp_prev`` the model's state holds too: the baseline knows what the model knows)."""
    dp = sample_arrays(ds, e, f, b)["dp_prev"]                                         # (n, D)
    return (np.arange(1, ds.cfg.c + 1)[:, None, None] * dp[None]).astype(np.float32)


def _centroid_dist(pred, target, mask, scale: float) -> float:
    """Mean distance between the predicted and true centroid changes (mean over each chunk step's valid points)."""
    m = mask[..., None].astype(np.float32)                                            # (N, c, n, 1)
    w = m.sum(2).clip(min=1)                                                          # (N, c, 1)
    pc, tc = (pred * m).sum(2) / w, (target * m).sum(2) / w                           # (N, c, D)
    keep = mask.any(-1)                                                               # (N, c)
    return float(np.linalg.norm(pc - tc, axis=-1)[keep].mean() * scale)


def _dist(pred, target, mask, scale: float) -> float:
    """Mean distance over mask-True point-steps (pred, target (N, c, n, D); mask (N, c, n))."""
    d = np.linalg.norm(pred - target, axis=-1)                                        # (N, c, n)
    return float(d[mask].mean() * scale)


def stage1_checks(ckpt: dict, path, n: int = 256, root=None) -> dict:
    from .runs import recorded_variant
    from .stage1 import load_video_data

    model, tok = model_from_run(ckpt, path)
    model.eval()
    var, stats = recorded_variant(ckpt), Stage1Stats.from_dict(ckpt["stats"])
    preset = ckpt["settings"]["preset"]
    data = load_video_data(preset, var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, root,
                           videos_per_task=ckpt["settings"].get("videos_per_task"), preload_frames=False)
    unit, scale = ("mm", 1000.0) if var.io == "points" else ("px", 1.0)
    out = {"stage": 1, "variant": var.name, "unit": unit, "datasets": {}}
    for ds in data:
        rows = ds.split_index("val")
        rows = rows[_val_rows(len(rows), n)]
        if len(rows):
            out["datasets"][ds.name] = score_stage1(model, tok, var, stats, ds, rows)
    return out


def swapped_batch(ds, rows, b: dict, stats) -> tuple[list[str], torch.Tensor]:
    """(instructions, state) of the samples ``rows`` with a swapped instruction. Without the scenes' object
    centres: :func:`swapped`, the next task's instruction, the state unchanged. With them (``ds.centres``,
    datasets/stage1.py "Boxes"; the transfer probe): the next task in the table that the sample's scene allows
    with another object (``sim/boxes.py: swap_task``), and where the samples carry boxes, that task's boxes; a
    scene that allows none keeps its own (sensitivity 1 there)."""
    if ds.centres is None:
        return [swapped(s) for s in b["instruction"]], point_state(stats, b)
    from ..datasets.boxes import box_batch
    from ..sim.boxes import on_table, swap_task

    tasks = [swap_task(ds.clouds[e].task, on_table(ds.centres[e][f])) for e, f, _ in rows]
    g = {"g": box_batch(ds, rows, tasks)} if ds.box_state else {}
    return [TASKS[t].instruction for t in tasks], point_state(stats, {**b, **g})


def score_stage1(model, tok, var, stats, ds, rows, full: bool = True) -> dict:
    """Stage 1's errors on the samples ``rows`` ((N, 3) episode, frame, block) of ``ds``, beside the two
    baselines and with a swapped instruction (module docstring). ``full=False``: the expected future and the
    baselines only (no sampled chunks, no sampler path), about a fifth of the work."""
    from ..datasets.stage1 import make_batch
    from .stage1 import fill_untracked

    unit, scale = ("mm", 1000.0) if var.io == "points" else ("px", 1.0)
    b = make_batch(ds, rows)
    target, mask = b["target"].numpy(), b["mask"].numpy()
    state = point_state(stats, b)                                                     # (N, n, 2 D [+ 4])
    res = {"samples": len(rows), "episodes": int(len(set(rows[:, 0])))}
    swap, swap_state = swapped_batch(ds, rows, b, stats)
    for key, instr, st in (("model", b["instruction"], state), ("swapped_instruction", swap, swap_state)):
        if full:
            xs = [stats.changes.denormalize(sample_chunks(model, tok, b["image"], instr, st, var.io, seed=k)).numpy()
                  for k in range(MEAN_OF)]
            res[f"{key}_{unit}"] = _dist(xs[0], target, mask, scale)
            res[f"{key}_mean_of_{MEAN_OF}_{unit}"] = _dist(np.mean(xs, 0), target, mask, scale)
            res[f"{key}_centroid_{unit}"] = _centroid_dist(np.mean(xs, 0), target, mask, scale)
        ex = np.mean([stats.changes.denormalize(sample_chunks(model, tok, b["image"], instr, st, var.io,
                                                              seed=k, expected=True)).numpy()
                      for k in range(MEAN_OF)], 0)                                   # (N, c, n, D)
        res[f"{key}_expected_{unit}"] = _dist(ex, target, mask, scale)
        res[f"{key}_expected_centroid_{unit}"] = _centroid_dist(ex, target, mask, scale)
    if full:
        x_true = fill_untracked(stats.changes.normalize(b["target"]), b["mask"])      # (N, c, n, D), as in training
        res["sampler_path"] = sampler_path(model, tok, b, state, x_true, var.io,
                                           lambda x: stats.changes.denormalize(x).numpy(),
                                           lambda p: round(_dist(p, target, mask, scale), 2))
    vel = np.stack([velocity_baseline(ds, e, f, bl) for e, f, bl in rows])
    for key, pred in (("constant_position", np.zeros_like(target)), ("constant_velocity", vel)):
        res[f"{key}_{unit}"] = _dist(pred, target, mask, scale)
        res[f"{key}_centroid_{unit}"] = _centroid_dist(pred, target, mask, scale)
    best = min(res[f"constant_position_{unit}"], res[f"constant_velocity_{unit}"])
    res["beats_both_baselines"] = bool(res[f"model_expected_{unit}"] < best)
    res["language_used"] = bool(res[f"model_expected_{unit}"] < res[f"swapped_instruction_expected_{unit}"])
    if full:
        res["sample_beats_both_baselines"] = bool(res[f"model_{unit}"] < best)
        res[f"mean_of_{MEAN_OF}_beats_both_baselines"] = bool(res[f"model_mean_of_{MEAN_OF}_{unit}"] < best)
        res["language_used_by_samples"] = bool(res[f"model_{unit}"] < res[f"swapped_instruction_{unit}"])
    return res


DIMS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
DIM_SCALE = np.array([1000, 1000, 1000, *(3 * [180 / np.pi]), 1.0])   # mm, degrees, closedness


def stage2_checks(ckpt: dict, path, n: int = 256, root=None) -> dict:
    from ..datasets.stage2 import Stage2Stats, make_batch
    from .stage2 import load_labeled

    model, tok = model_from_run(ckpt, path)
    model.eval()
    stats = Stage2Stats.from_dict(ckpt["stats"])
    preset = ckpt["settings"]["preset"]
    ds = load_labeled(preset, model.cfg.vlm.vision.image_size, ckpt["settings"].get("val_fraction", 0.1), root,
                      preload_frames=False)                          # only the checked frames are read
    rows = ds.split_index("val")
    rows = rows[_val_rows(len(rows), n)]
    b = make_batch(ds, rows)
    true = b["actions"].numpy()                                                 # (N, c, 7)
    state = stats.q.normalize(b["q_prev"])                                      # (N, 7)
    if ckpt["settings"].get("boxes"):                                           # (N, 7 + 4): as in training
        state = torch.cat([state, _val_boxes(ckpt, ds, rows, preset, root)], 1)
    out = {"stage": 2, "variant": ckpt["variant"], "samples": len(rows), "episodes": int(len(set(rows[:, 0]))),
           "units": "dx..dz mm, droll..dyaw degrees, gripper closedness"}
    mean = np.broadcast_to(stats.actions.mean.astype(np.float32), true.shape).copy()
    out["mean_action"] = _action_errors(mean, true)
    for key, instr in (("model", b["instruction"]), ("swapped_instruction", [swapped(s) for s in b["instruction"]])):
        x = sample_chunks(model, tok, b["image"], instr, state, "actions")
        out[key] = _action_errors(stats.decode_actions(x.double()).numpy(), true)
    ex = torch.stack([sample_chunks(model, tok, b["image"], b["instruction"], state, "actions", seed=k, expected=True)
                      for k in range(MEAN_OF)]).mean(0)                                 # (N, c, 7) normalised
    out["model_expected"] = _action_errors(stats.decode_actions(ex.double()).numpy(), true)
    out["language_used"] = bool(out["model"]["mean_position_mm"] < out["swapped_instruction"]["mean_position_mm"])
    return out


def _val_boxes(ckpt: dict, ds, rows, preset: str, root=None) -> torch.Tensor:
    """The normalised box centres g of the samples ``rows`` ((N, 2) episode, frame) that a run with boxes in its
    state reads, labelled as its training frames were (``box_labels``: the simulator's centres or the detector's
    answers, ``stage2.add_boxes``). A swapped instruction keeps them: it changes the words only."""
    from . import grounding
    from .stage2 import add_boxes, stage2_settings

    st = stage2_settings(preset, boxes=True, box_labels=ckpt["settings"].get("box_labels") or "simulator")
    add_boxes(ds, st, preset, root)
    g = np.stack([ds.boxes[e][f] for e, f in np.asarray(rows)[:, :2]])           # (N, 4)
    return grounding.normalise(g)


def _action_errors(pred: np.ndarray, true: np.ndarray) -> dict:
    mae = (np.abs(pred - true) * DIM_SCALE).reshape(-1, 7).mean(0)               # (7,)
    r = {f"mae_{d}": float(v) for d, v in zip(DIMS, mae)}
    r["mean_position_mm"] = float(mae[:3].mean())
    r["gripper_accuracy"] = float(((pred[..., 6] > 0.5) == (true[..., 6] > 0.5)).mean())
    return r


def offline_checks(path, n: int = 256, root=None) -> dict:
    ckpt = load_run(path)
    r = stage1_checks(ckpt, path, n, root) if ckpt["stage"] == 1 else stage2_checks(ckpt, path, n, root)
    return {**r, "checkpoint": recorded_path(path), "git_revision": ckpt["git_revision"], "seed": ckpt["seed"],
            "display": ckpt.get("display", ckpt["variant"])}


def add_arguments(parser) -> None:
    parser.add_argument("checkpoint", help="a stage1.pt or stage2.pt (outputs/checkpoints/<preset>/<variant>/seed<k>/)")
    parser.add_argument("--samples", type=int, default=256, help="validation samples per dataset")
    parser.add_argument("--json", default=None, help="write the JSON here (default: offline_stage<N>.json beside it)")
    parser.add_argument("--force", action="store_true",
                        help="--json may replace a file of the project's own data "
                             "(a checkpoint, episode or manifest); never an input")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def main(args) -> int:
    check_int("--samples", args.samples, 1, MAX_SAMPLES)
    path = Path(args.checkpoint)
    if args.json:                                                    # before reading: never onto its own input
        check_writable_file(args.json, "--json", inputs=[path], force=args.force)
    ckpt = load_run(path)                                            # refuses a missing / corrupt / stage-0 file
    out = Path(args.json) if args.json else path.with_name(f"offline_stage{ckpt['stage']}.json")
    check_writable_file(out, "--json", inputs=[path], force=args.force)
    if args.threads:
        check_int("--threads", args.threads, 1, 256)
        torch.set_num_threads(args.threads)
    r = offline_checks(path, args.samples)
    text = json.dumps(r, indent=1)
    print(text)
    atomic_write_text(out, text)
    return 0
