"""``python -m minimotovla bench``: speed figures of the model, as JSON and as a table.

- parameter counts of the tiny, classroom and paper presets (the paper one is
  built on the meta device: no memory is allocated);
- latency of one full action-chunk sample (VLM + 10 Euler steps) with and
  without the KV cache, and their ratio; the VLM pass and one predictor step;
- training throughput (samples/s) of a stage-1 step (flow-matching loss on
  point-cloud chunks, the whole VLA, AdamW), of a stage-2 step (the same on action
  chunks, proprioception as the state) and of a stage-0 step (the VLM with
  its segmentation head: one question per row, four rows per image sharing one
  encoder pass, answer cross-entropy + per-patch segmentation loss; a sample is
  a row), and the fraction of the machine's measured float32 matmul FLOP rate they reach
  (FLOPs counted by ``torch.utils.flop_counter``);
- evaluation rollouts: episodes per second of the ``random`` policy through the
  closed-loop runner (``evaluate/``: render, act, step, 5 Hz), with 1 and with 2
  worker processes (the 2-worker figure includes starting the workers).

Timings are medians after a warm-up, with ``torch.set_num_threads(--threads)``.
The default is one thread: at classroom size (about a million parameters) a
second thread buys little, and when the other core is busy (the simulator in a
closed-loop rollout, another program) PyTorch's threads wait on each other and
a 24 ms chunk can take close to a second. Try ``--threads 2`` on a quiet machine.
On a shared machine they are noisy: run it at a quiet moment, and compare
figures only from the same machine.
"""
from __future__ import annotations

import json
import platform
import time

import torch

from . import flow
from .model import MotoVLA, io_shapes, model_config, parameter_table
from .utils import BadInput, atomic_write_text, check_int, check_writable_file
from .utils import median_ms as _median_ms

TIMED_PRESETS = ("tiny", "smoke", "classroom")  # the paper preset is counted, not timed (~13 GB)
MAX_THREADS, MAX_REPEATS, MAX_BATCH, MAX_PROCS = 256, 10_000, 512, 16

PROMPT = "put the red cube on the plate"
RENDER_HW = (192, 192)  # image size handed to the model (resized inside to the ViT's input)


def matmul_flops(n: int = 512, repeats: int = 20, dtype: torch.dtype = torch.float32) -> float:
    """Measured matmul rate (FLOP/s, float32 unless ``dtype``): best of ``repeats`` (n x n) @ (n x n)."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    t = _median_ms(lambda: a @ b, repeats)
    return 2 * n ** 3 / (t["min_ms"] / 1e3)


def _inputs(model, tok, B: int, kind: str = "points", seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    tokens, valid = tok.encode_prefix([PROMPT] * B)
    image = torch.rand(B, 3, *RENDER_HW, generator=g)
    s_shape, e_shape = io_shapes(kind, model.cfg.predictor)
    return image, tokens, valid, torch.randn(B, *s_shape, generator=g), e_shape


def sampling_latency(model, tok, repeats: int) -> dict:
    image, tokens, valid, state, _ = _inputs(model, tok, 1)
    with torch.inference_mode():
        cached = _median_ms(lambda: model.sample(image, tokens, valid, state, use_cache=True), repeats)
        uncached = _median_ms(lambda: model.sample(image, tokens, valid, state, use_cache=False), repeats)
        prefix = _median_ms(lambda: model.encode_prefix(image, tokens, valid), repeats)
        h = model.encode_prefix(image, tokens, valid)
        x = torch.randn(1, model.cfg.predictor.chunk, *io_shapes("points", model.cfg.predictor)[1])
        step = _median_ms(lambda: model.velocity(h, state, x, torch.zeros(1)), repeats)
    return {"cached_ms": cached["median_ms"], "uncached_ms": uncached["median_ms"],
            "ratio": cached["median_ms"] / uncached["median_ms"], "cached_p90_ms": cached["p90_ms"],
            "cached_min_ms": cached["min_ms"], "uncached_min_ms": uncached["min_ms"],
            "vlm_prefix_ms": prefix["median_ms"], "predictor_step_ms": step["median_ms"]}


def _stage1_step(model, opt, batch):
    image, tokens, valid, state, x = batch
    loss = flow.flow_matching_loss(lambda x_tau, tau: model.velocity_joint(image, tokens, valid, state, x_tau, tau), x)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def _stage0_step(vlm, opt, batch):
    from .train.stage0 import stage0_losses

    loss = stage0_losses(vlm, batch, aux_weight=1.0)["total"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


QUESTIONS_PER_IMAGE = 4  # stage 0 rows per image (the classroom preset's per_image)


def _stage0_batch(tok, B, vision_cfg):
    """B rows (questions) about B / 4 images, with random segmentation cell labels, as ``sample_rows`` gives."""
    from .train.stage0_data import aux_grid

    prompts = ["detect red cube", "is there a cup", "list objects", "detect button"] * (B // 4 + 1)
    answers = ["<loc0010><loc0020><loc0014><loc0024> red cube", "no", "red cube ; plate ; button",
               "<loc0030><loc0010><loc0036><loc0018> button"] * (B // 4 + 1)
    n_img, G, S = -(-B // QUESTIONS_PER_IMAGE), aux_grid(vision_cfg), vision_cfg.image_size
    tokens, ar, valid, targets = tok.encode_qa(prompts[:B], answers[:B])
    return dict(images=torch.rand(n_img, 3, S, S), tokens=tokens, ar=ar, valid=valid, targets=targets,
                image_index=torch.arange(B) // QUESTIONS_PER_IMAGE,
                aux=torch.randint(0, vision_cfg.aux_classes, (n_img, G, G)))


def training_throughput(model, vlm0, tok, B: int, repeats: int, peak: float) -> dict:
    """Stage 1 on ``model`` (the VLA, point chunks), stage 2 on a copy with the action io set,
    stage 0 on ``vlm0`` (a VLM with the stage-0 segmentation head). Model steps only: the
    real loops add batch assembly and augmentation (``train`` prints their samples/s)."""
    from torch.utils.flop_counter import FlopCounterMode

    image, tokens, valid, state, e_shape = _inputs(model, tok, B)
    s1 = (image, tokens, valid, state, torch.randn(B, model.cfg.predictor.chunk, *e_shape))
    actor = MotoVLA(model.cfg, ("actions",)).train()
    _, _, _, q, a_shape = _inputs(actor, tok, B, "actions")
    s2 = (image, tokens, valid, q, torch.randn(B, model.cfg.predictor.chunk, *a_shape))
    s0 = _stage0_batch(tok, B, vlm0.cfg.vision)
    out = {}
    for name, step, net, batch in (("stage1", _stage1_step, model, s1), ("stage2", _stage1_step, actor, s2),
                                   ("stage0", _stage0_step, vlm0, s0)):
        opt = torch.optim.AdamW(net.parameters(), lr=1e-5)
        with FlopCounterMode(display=False) as fc:
            step(net, opt, batch)
        t = _median_ms(lambda: step(net, opt, batch), repeats, warmup=2)
        flops = fc.get_total_flops()
        out[name] = {"batch": B, "samples_per_s": B / (t["median_ms"] / 1e3), "step_ms": t["median_ms"],
                     "gflop_per_step": flops / 1e9, "fraction_of_matmul_peak": flops / (t["median_ms"] / 1e3) / peak}
    return out


ROLLOUT_BENCH = {"tiny": (2, 10), "smoke": (2, 20), "classroom": (8, None)}  # preset -> (episodes, step limit)


def rollout_speed(episodes: int, max_steps: int | None = None, task: str = "red_cube_on_plate") -> dict:
    """Episodes (and control steps) per second of the random policy, with 1 and 2 workers."""
    from .evaluate import PolicySpec, evaluate

    out = {}
    for workers in (1, 2):
        t = time.perf_counter()
        r = evaluate(PolicySpec("random"), [task], episodes, workers=workers, record_videos=0, progress=False,
                     max_steps=max_steps)
        dt = time.perf_counter() - t
        out[f"workers_{workers}"] = {"episodes": episodes, "episodes_per_s": episodes / dt,
                                     "steps_per_s": sum(e["steps"] for e in r["episodes"]) / dt}
    return out


POLICY_ROLLOUTS = {"tiny": (1, 8), "smoke": (1, 8), "classroom": (8, 16)}  # preset -> (episodes per task, worlds)


def policy_rollout_speed(policy: str, preset: str) -> dict:
    """Episodes/s of a trained policy (with boxes: detector + sampler at every decision) on every task, with
    1 and 2 worker processes of several worlds each (``evaluate/speed.py``; evaluation seeds)."""
    from .evaluate.speed import rollout_speed as policy_speed

    episodes, worlds = POLICY_ROLLOUTS[preset]
    return {f"workers_{w}": policy_speed(policy, episodes, workers=w, worlds=worlds) for w in (1, 2)}


def run_bench(preset: str = "classroom", threads: int = 1, repeats: int = 20, batch: int = 16, procs: int = 2,
              policy: str | None = None) -> dict:
    from .model import VLM
    from .train.stage0_data import build_tokenizer, stage0_config

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    tok = build_tokenizer()
    params = {name: parameter_table(model_config(name, None if name == "paper" else len(tok)))
              for name in ("tiny", "classroom", "paper")}
    model = MotoVLA(model_config(preset, len(tok))).eval()
    torch.set_num_threads(1)
    peak_one = matmul_flops()                                  # one thread: the per-process rate of --procs
    torch.set_num_threads(threads)
    peak = matmul_flops() if threads > 1 else peak_one
    peak_bf16 = matmul_flops(dtype=torch.bfloat16)
    latency = sampling_latency(model, tok, repeats)
    model.train()
    vlm0 = VLM(stage0_config(preset, len(tok)).vlm).train()
    throughput = training_throughput(model, vlm0, tok, batch, max(5, repeats // 4), peak)
    rollouts = rollout_speed(*ROLLOUT_BENCH[preset])
    from .train.speed import experiment_speed

    experiment = experiment_speed(tok, peak, preset, repeats=max(5, repeats // 2), n=2048 if preset != "tiny" else 128,
                                  procs=procs, peak_one=peak_one)
    if policy is not None:
        experiment["policy_rollouts"] = policy_rollout_speed(policy, preset)
    return {"preset": preset, "threads": threads, "machine": f"{platform.machine()} {platform.processor()}".strip(),
            "torch": torch.__version__, "parameters": params, "matmul_gflops": peak / 1e9,
            "matmul_gflops_one_thread": peak_one / 1e9, "matmul_gflops_bf16": peak_bf16 / 1e9,
            "sampling": latency, "training": throughput, "rollouts": rollouts, "experiment": experiment,
            "targets": {"cached_ms_below": 30.0, "ratio_below": 0.35,
                        "cached_ok": latency["cached_ms"] < 30.0, "ratio_ok": latency["ratio"] < 0.35}}


def format_table(r: dict) -> str:
    lines = [f"minimotovla bench  (preset {r['preset']}, {r['threads']} threads, torch {r['torch']})", "",
             f"{'parameters':<24}{'tiny':>14}{'classroom':>14}{'paper':>16}"]
    for part in r["parameters"]["tiny"]:
        lines.append(f"  {part:<22}" + "".join(f"{r['parameters'][p][part]:>{w},}"
                                               for p, w in (("tiny", 14), ("classroom", 14), ("paper", 16))))
    s, t = r["sampling"], r["targets"]
    lines += ["", "sampling one chunk (batch 1, VLM + 10 Euler steps)",
              f"  with KV cache          {s['cached_ms']:8.2f} ms   (target < {t['cached_ms_below']:.0f} ms: "
              f"{'ok' if t['cached_ok'] else 'MISSED'}; p90 {s['cached_p90_ms']:.2f} ms)",
              f"  without KV cache       {s['uncached_ms']:8.2f} ms",
              f"  best of the runs       {s['cached_min_ms']:8.2f} ms cached, {s['uncached_min_ms']:.2f} ms uncached "
              "(closest to a quiet machine)",
              f"  ratio cached/uncached  {s['ratio']:8.3f}      (target < {t['ratio_below']}: "
              f"{'ok' if t['ratio_ok'] else 'MISSED'})",
              f"  VLM prefix pass        {s['vlm_prefix_ms']:8.2f} ms;  one predictor step {s['predictor_step_ms']:.2f} ms",
              "", f"training throughput (matmul peak measured: {r['matmul_gflops']:.1f} GFLOP/s)"]
    for name, d in r["training"].items():
        lines.append(f"  {name}: {d['samples_per_s']:7.1f} samples/s (batch {d['batch']}, {d['step_ms']:.0f} ms/step, "
                     f"{d['gflop_per_step']:.2f} GFLOP/step, {d['fraction_of_matmul_peak']:.1%} of matmul peak)")
    e = r["experiment"]
    lines += ["", f"the experiment's path (frozen VLM, the Predictor on a cached prefix of {e['prefix_tokens']} tokens; "
                  f"matmul peak {r['matmul_gflops_one_thread']:.1f} GFLOP/s float32, "
                  f"{r['matmul_gflops_bf16']:.1f} bfloat16, one thread)"]
    rows = (("stage2_cached_earlier", "stage 2, earlier recipe"), ("stage2_cached", "stage 2, frozen preset"),
            ("stage2_cached_procs", "stage 2, frozen preset"), ("stage1_cached", "stage 1, classroom"))
    for name, label in rows:
        if name not in e:
            continue
        d = e[name]
        where = f"{d['procs']} processes" if d.get("procs", 1) > 1 else f"{r['threads']} thread{'s' * (r['threads'] > 1)}"
        lines.append(f"  {label:<24} {d['samples_per_s']:7.0f} samples/s (batch {d['batch']} {d['precision']}, {where}, "
                     f"{d['step_ms']:.1f} ms/step, {d['mflop_per_sample']:.1f} MFLOP/sample, "
                     f"{d['fraction_of_matmul_peak']:.1%} of float32 matmul peak)")
    d = e["cache_build"]
    lines.append(f"  building the cache       {d['samples_per_s']:7.0f} samples/s (batch {d['batch']} {d['precision']}, "
                 f"1 thread, {d['batch_ms']:.0f} ms)")
    for name, d in e.get("policy_rollouts", {}).items():
        lines.append(f"  rollouts of {d['policy']}, {name.replace('_', ' ')}: {d['episodes_per_s']:.2f} episodes/s, "
                     f"{d['steps_per_s']:.1f} steps/s ({d['episodes']} episodes, {d['worlds']} worlds per worker, "
                     f"success {d['success']:.0%})")
    lines += ["", "evaluation rollouts (random policy, render + act + step at 5 Hz control)"]
    for name, d in r["rollouts"].items():
        lines.append(f"  {name.replace('_', ' ')}: {d['episodes_per_s']:6.2f} episodes/s, {d['steps_per_s']:6.1f} steps/s "
                     f"({d['episodes']} episodes{', including worker start-up' if name != 'workers_1' else ''})")
    return "\n".join(lines)


def add_arguments(parser) -> None:
    parser.add_argument("--preset", default="classroom", help="model preset to time (tiny, classroom)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1; see the module docstring)")
    parser.add_argument("--repeats", type=int, default=20, help="timed repetitions per figure")
    parser.add_argument("--batch", type=int, default=16, help="training batch size")
    parser.add_argument("--procs", type=int, default=2,
                        help="processes of the data-parallel stage-2 figure (train --procs; 1: leave it out)")
    parser.add_argument("--policy", default=None, metavar="CKPT",
                        help="also time closed-loop rollouts of this trained policy (a stage-2 checkpoint)")
    parser.add_argument("--json", default=None, help="also write the JSON here")
    parser.add_argument("--force", action="store_true",
                        help="--json may replace a file of the project's own data "
                             "(a checkpoint, episode or manifest); never an input")


def check_args(args) -> None:
    """Every bench setting, before any timing starts."""
    if args.preset == "paper":
        raise BadInput("the paper preset is counted, not timed (it needs ~13 GB); use classroom")
    if args.preset not in TIMED_PRESETS:
        raise BadInput(f"--preset must be one of {', '.join(TIMED_PRESETS)}, got {args.preset!r}")
    check_int("--threads", args.threads, 1, MAX_THREADS)
    check_int("--repeats", args.repeats, 1, MAX_REPEATS)
    check_int("--batch", args.batch, 1, MAX_BATCH)
    check_int("--procs", args.procs, 1, MAX_PROCS)
    if args.policy is not None:
        from .evaluate.policy import PolicySpec

        PolicySpec.parse(args.policy).build()                     # refused before any timing if it is not a policy
    if args.json:
        check_writable_file(args.json, "--json", inputs=[args.policy] if args.policy else (), force=args.force)


def main(args) -> int:
    check_args(args)
    r = run_bench(args.preset, args.threads, args.repeats, args.batch, args.procs, args.policy)
    print(format_table(r))
    print()
    print(json.dumps(r, indent=1))
    if args.json:
        atomic_write_text(args.json, json.dumps(r, indent=1))
    return 0
