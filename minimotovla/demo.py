"""The project's main job: ``python -m minimotovla demo`` (``make demo``).

The demo is an ordered list of steps, :data:`STEPS`. Each step is a function
``step(ctx) -> list[Path]`` that writes its outputs under ``ctx.out`` and
returns what it wrote; the demo runs them in order and prints where everything
went. Later parts of the pipeline append their steps (generate data, lift,
train, evaluate) to the list.

Every loop is sized by the preset (``MINIMOTOVLA_SMOKE=1`` selects ``smoke``).
The demo's seeds (3000 and up) are disjoint from notebook 01's training and
evaluation seeds (1000s, 2000s) and from the seeds the toys were tuned on (0-9).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from .demo_views import stage1_views, step_shipped
from .presets import current_preset, pick
from .utils import (
    BadInput,
    atomic_path,
    atomic_write_text,
    check_int,
    check_output_kind,
    check_writable_dir,
    git_revision,
    outputs_root,
    set_seed,
)

DEMO_SEED = 3000  # training seed of the demo; evaluation draws use DEMO_SEED + 100 and up


@dataclass
class DemoContext:
    out: Path                 # folder the steps write into
    preset: str               # "tiny", "smoke" or "classroom"
    seed: int = DEMO_SEED     # base seed of every step


# ----------------------------------------------------------------------------- step: flow-matching toys

FLOW_SIZES = {  # training steps / data sizes of the flow-matching step, per preset
    "tiny": dict(ring_steps=100, obstacle_steps=100, hidden=32, n=500),
    "smoke": dict(ring_steps=300, obstacle_steps=300, hidden=64, n=1000),
    "classroom": dict(ring_steps=1500, obstacle_steps=1000, hidden=128, n=4000),
}


def step_flow_matching(ctx: DemoContext) -> list[Path]:
    """Train the 2D ring and the obstacle toy (flow matching vs MSE regression); write a figure and metrics."""
    from . import toys

    size, g = pick(FLOW_SIZES, ctx.preset), lambda k: torch.Generator().manual_seed(ctx.seed + k)
    ring, obstacle = toys.RingToy(), toys.ObstacleToy()
    set_seed(ctx.seed)
    ring_model = toys.VelocityMLP((2,), hidden=size["hidden"])
    toys.train_flow(ring_model, toys.sample_ring(size["n"], ring, g(1)),
                    toys.TrainConfig(steps=size["ring_steps"], batch=512, seed=ctx.seed))
    o, A, _ = toys.obstacle_demos(size["n"], obstacle, g(2))
    policy = toys.VelocityMLP((obstacle.c, 2), cond_dim=1, hidden=size["hidden"])
    regressor = toys.RegressorMLP((obstacle.c, 2), cond_dim=1, hidden=size["hidden"])
    cfg = toys.TrainConfig(steps=size["obstacle_steps"], seed=ctx.seed)
    toys.train_flow(policy, A, cfg, cond=o)
    toys.train_regressor(regressor, o, A, cfg)

    samples, path = toys.sample_flow(ring_model, size["n"], generator=g(101), return_path=True)
    o_eval, _, _ = toys.obstacle_demos(size["n"], obstacle, g(102))
    A_flow = toys.sample_flow(policy, size["n"], cond=o_eval, generator=g(103))
    with torch.no_grad():
        A_reg = regressor(o_eval)
    metrics = {
        "preset": ctx.preset, "seed": ctx.seed, "git": git_revision(), "euler_steps": 10,
        "ring_sliced_wasserstein": toys.sliced_wasserstein(samples, toys.sample_ring(size["n"], ring, g(104)),
                                                           generator=g(105)),
        "ring_near_mode_fraction": toys.mode_stats(samples, ring)["near"],
        "obstacle_collision_rate_flow": toys.collision_rate(o_eval, A_flow, obstacle),
        "obstacle_collision_rate_mse": toys.collision_rate(o_eval, A_reg, obstacle),
        "obstacle_right_fraction_flow": (toys.passing_side(o_eval, A_flow) > 0).double().mean().item(),
    }
    png, js = ctx.out / "flow_matching.png", ctx.out / "flow_matching.json"
    _flow_figure(png, ring_model, samples, path, policy, regressor, metrics, g(106))
    atomic_write_text(js, json.dumps(metrics, indent=2) + "\n")
    print(f"  ring: SW {metrics['ring_sliced_wasserstein']:.3f}, near a mode {metrics['ring_near_mode_fraction']:.2f}"
          f" | obstacle collisions: flow {metrics['obstacle_collision_rate_flow']:.3f},"
          f" MSE {metrics['obstacle_collision_rate_mse']:.3f}")
    return [png, js]


def _flow_figure(png: Path, ring_model, samples, path, policy, regressor, metrics: dict, g) -> None:
    from matplotlib.figure import Figure  # no pyplot: no GUI backend needed

    from . import toys

    fig = Figure(figsize=(16, 4.2))
    ax = fig.subplots(1, 4)
    toys.plot_velocity_field(ax[0], ring_model, 0.8, title="learned v")
    toys.plot_paths(ax[1], path)
    ax[2].scatter(samples[:, 0], samples[:, 1], s=2, alpha=0.4, c="tab:red")
    ax[2].set(title=f"ring samples, SW={metrics['ring_sliced_wasserstein']:.2f}", xlim=(-3, 3), ylim=(-3, 3),
              aspect="equal")
    o = torch.full((30, 1), 0.2)
    toys.plot_obstacle(ax[3], 0.2, toys.sample_flow(policy, 30, cond=o, generator=g), title=(
        f"collisions: flow {metrics['obstacle_collision_rate_flow']:.0%} (blue), "
        f"MSE {metrics['obstacle_collision_rate_mse']:.0%} (black)"))
    with torch.no_grad():
        reg = torch.cat([torch.tensor([toys.START]), regressor(o[:1])[0]])  # (c + 1, 2)
    ax[3].plot(reg[:, 0], reg[:, 1], "k-", lw=3)
    fig.suptitle(f"flow matching toys ({metrics['preset']} preset, seed {metrics['seed']}, 10 Euler steps)")
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=90)


# ----------------------------------------------------------------------------- step: the world

def step_world(ctx: DemoContext) -> list[Path]:
    """Generate the three datasets (cached) and draw a robot and a human episode as film strips."""
    from .datasets.episode import load_episode
    from .sim import show
    from .sim.generate import DATASETS, ensure_datasets, episode_paths, summary

    root = ensure_datasets(ctx.preset, show_progress=True)
    print(summary(root, DATASETS))
    stats = show.dataset_stats(root)
    episodes = [load_episode(episode_paths(root / name)[0]) for name in ("labeled", "human")]
    png, js = ctx.out / "world_episodes.png", ctx.out / "world_datasets.json"
    _film_strips(png, episodes)
    atomic_write_text(js, json.dumps({"datasets": str(root), "preset": ctx.preset, "rows": stats}, indent=1))
    return [png, js]


def _film_strips(png: Path, episodes, n_frames: int = 6) -> None:
    """One row of evenly spaced frames per episode."""
    import numpy as np
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2.2 * n_frames, 2.5 * len(episodes)))
    axes = fig.subplots(len(episodes), n_frames, squeeze=False)
    for row, ep in zip(axes, episodes):
        for ax, t in zip(row, np.linspace(0, ep.T - 1, n_frames).astype(int)):
            ax.imshow(ep.rgb[t])
            ax.set_title(f"frame {t}", fontsize=8)
            ax.axis("off")
        row[0].set_title("")
        row[0].set_title(f"{ep.embodiment}: \"{ep.instruction}\"\nframe 0", fontsize=8, loc="left")
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=90)


# ----------------------------------------------------------------------------- step: lifting

LIFTED = ("unlabeled", "human")  # the videos stage 1 learns from (the labeled demos train stage 2 from q and actions)


def step_lift(ctx: DemoContext) -> list[Path]:
    """Lift the videos of stage 1 to dynamic point clouds (cached); report the errors against ground truth."""
    from .lifting.cli import REPORT, ensure_lifted, format_report
    from .lifting.config import preset_config

    cfg, rows = preset_config(ctx.preset), {}
    print(f"  {'dataset':<10} {'kept':>9} {'IoU':>6} {'valid':>6} {'2D med':>6} {'2D p90':>6}"
          f" {'3D med':>7} {'3D p90':>7} {'frames/s':>8}   (px, mm)")
    for name in LIFTED:
        folder = ensure_lifted(ctx.preset, name, cfg)
        rows[name] = json.loads((folder / REPORT).read_text())
        print("  " + format_report(name, rows[name]))
    js = ctx.out / "lifting_report.json"
    atomic_write_text(js, json.dumps(rows, indent=1))
    return [js]


# ----------------------------------------------------------------------------- step: the viewer

def step_viewer(ctx: DemoContext) -> list[Path]:
    """A static, self-contained 3D scene of one lifted robot video (open it in a browser)."""
    from .lifting.cli import ensure_lifted
    from .lifting.config import preset_config
    from .viewer.export import save_html
    from .viewer.server import open_path

    folder = ensure_lifted(ctx.preset, "unlabeled", preset_config(ctx.preset))
    html = save_html(open_path(folder).recording(), ctx.out / "viewer_episode.html")
    print(f"  3D scene: {html} ({html.stat().st_size / 1e6:.1f} MB)")
    return [html]


# ----------------------------------------------------------------------------- steps: the method

def demo_experiment(preset: str):
    """The demo's experiment: pi0 (B) and MotoVLA (R + H), one training seed, a few episodes per task (``boxes``
    resolved to the preset's, so that ``run_tag`` names the run folders ``run_experiment`` writes)."""
    from .evaluate.experiment import ExperimentConfig, resolved

    episodes = {"tiny": 1, "smoke": 1}.get(preset, 12)
    steps = DEMO_STEPS.get(preset, (None, None))
    procs = 1 if preset == "tiny" else 2
    return resolved(ExperimentConfig(("pi0", "motovla-rh"), (0,), episodes, (), workers=procs, videos=0,
                                     references=("expert", "random"), steps1=steps[0], steps2=steps[1],
                                     procs=procs), preset)


DEMO_STEPS = {"classroom": (400, None)}  # stage-1, stage-2 steps of the demo (None: the preset's): stage 1 shorter
#                                          than the classroom's 1000, so that the whole demo fits in 20 minutes


def step_train(ctx: DemoContext) -> list[Path]:
    """Stage 1 of MotoVLA (R + H), then stage 2 of it and of pi0 (B) (cached: a finished checkpoint is kept)."""
    from .evaluate.experiment import ensure_stage

    cfg = demo_experiment(ctx.preset)
    paths = [ensure_stage(1, ctx.preset, "motovla-rh", 0, steps=cfg.steps1, procs=cfg.procs),
             ensure_stage(2, ctx.preset, "motovla-rh", 0, steps=cfg.steps2, procs=cfg.procs),
             ensure_stage(2, ctx.preset, "pi0", 0, steps=cfg.steps2, procs=cfg.procs)]
    from .train.runs import load_run

    for p in paths:
        ck = load_run(p)
        print(f"  {ck.get('display')} stage {ck['stage']}: {ck['step']} steps in {ck['seconds']:.0f} s, "
              f"best validation loss {ck['best_val']:.3f} (step {ck['best_step']})")
    return paths + [p.with_name(p.stem + "_loss.png") for p in paths]


def step_stage1_view(ctx: DemoContext) -> list[Path]:
    """What the trained stage 1 predicts on a held-out human and robot video: two viewer pages."""
    from .evaluate.experiment import ensure_stage

    return stage1_views(ctx, ensure_stage(1, ctx.preset, "motovla-rh", 0, steps=demo_experiment(ctx.preset).steps1))


def step_evaluate(ctx: DemoContext) -> list[Path]:
    """Closed-loop rollouts of both policies on every task; the report folder; videos of a success and a failure
    of each task and policy (``<run>/examples/videos/``); a 3D replay of a successful rollout."""
    from .demo_views import record_examples
    from .evaluate.experiment import ensure_stage, run_experiment
    from .evaluate.experiment_report import run_tag
    from .evaluate.policy import PolicySpec
    from .viewer.export import save_html
    from .viewer.server import open_path

    cfg = demo_experiment(ctx.preset)
    report = run_experiment(ctx.preset, ctx.out / "experiment", cfg=cfg)
    print((report / "table.md").read_text())
    written, shown = [report / n for n in ("table.md", "table.csv", "partial.md", "bars.png", "results.json")], {}
    for variant in cfg.variants:
        run = report / "runs" / variant / f"seed0{run_tag(cfg)}"
        s = json.loads((run / "summary.json").read_text())
        spec = PolicySpec("checkpoint", str(ensure_stage(2, ctx.preset, variant, 0, steps=cfg.steps2)))
        videos, shown[variant] = record_examples(spec, s["episodes"], list(s["tasks"]), run / "examples", cfg.workers)
        written += videos
    html = save_html(open_path(_replay(report, cfg, shown)).recording(), ctx.out / "viewer_rollout.html")
    return written + [html]


def _replay(report: Path, cfg, shown: dict) -> Path:
    """The episode file of the viewer page: MotoVLA (R + H)'s first recorded in-domain success (else pi0 (B)'s,
    else its first recorded episode)."""
    from .evaluate.experiment_report import run_tag
    from .evaluate.report import IN_DOMAIN

    files, ok = [], []
    for v in reversed(cfg.variants):                                     # MotoVLA (R + H) first
        won = {f"ep_{e['seed']}.npz" for e in shown[v]["episodes"] if e["success"]}
        for t in IN_DOMAIN:
            for f in shown[v]["recorded"].get(t, []):
                path = report / "runs" / v / f"seed0{run_tag(cfg)}" / "examples" / f["episode"]
                files.append(path)
                ok += [path] if path.name in won else []
    return (ok or files)[0]


# ----------------------------------------------------------------------------- the list of steps

STEPS = [  # (name, function) in the order they run
    ("flow_matching", step_flow_matching),
    ("world", step_world),
    ("lift", step_lift),
    ("viewer", step_viewer),
    ("train", step_train),
    ("stage1_view", step_stage1_view),
    ("evaluate", step_evaluate),
    ("shipped", step_shipped),
]


def run(out: Path, preset: str | None = None, only: list[str] | None = None, seed: int = DEMO_SEED) -> list[Path]:
    """Run the steps (all, or those named in ``only``) in order; return every path written."""
    names = [name for name, _ in STEPS]
    unknown = sorted(set(only or []) - set(names))
    if unknown:
        raise ValueError(f"unknown demo step(s) {unknown}; available: {', '.join(names)}")
    ctx, written = DemoContext(Path(out), preset or current_preset(), seed), []
    ctx.out.mkdir(parents=True, exist_ok=True)
    for i, (name, step) in enumerate(STEPS, 1):
        if only and name not in only:
            continue
        print(f"[{i}/{len(STEPS)}] {name} ({ctx.preset} preset) ...", flush=True)
        t0 = time.time()
        paths = step(ctx)
        print(f"  done in {time.time() - t0:.1f} s: " + ", ".join(str(p) for p in paths), flush=True)
        written += paths
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default=None, help="output folder (default: <outputs>/demo)")
    parser.add_argument("--only", nargs="+", default=None, metavar="STEP",
                        help=f"run only these steps ({', '.join(n for n, _ in STEPS)})")
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help=f"base seed (default {DEMO_SEED})")


def check_args(args: argparse.Namespace, out: Path) -> None:
    """Every demo setting before any step runs (``run`` checks --only the same way)."""
    names = [name for name, _ in STEPS]
    unknown = sorted(set(args.only or []) - set(names))
    if unknown:
        raise BadInput(f"unknown demo step(s) {unknown}; available: {', '.join(names)}")
    check_int("--seed", args.seed, 0, 2**31 - 1000)
    check_writable_dir(out, "--out")
    check_output_kind(out, "--out")  # a dataset, checkpoints, the solution notebooks: never written into


def main(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else outputs_root() / "demo"
    check_args(args, out)
    written = run(out, only=args.only, seed=args.seed)
    print(f"\ndemo outputs are in {out.resolve()}:")
    for p in written:
        print(f"  {p}")
    return 0
