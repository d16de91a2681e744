"""``python -m minimotovla noise-sweep PRIVILEGED.pt``: how precise must perception be?

The privileged policy (``train/privileged.py``) reads the true object positions. Give it a
perception error instead (``PrivilegedPolicy(noise_mm=s)``: every position it reads is off by
a horizontal offset (dx, dy) ~ N(0, s^2 I), drawn once per episode) and roll it out at several
s. Success against the error is the budget an image policy's perception has to meet with these
demos; the mean horizontal offset of a 2D Gaussian is s * sqrt(pi / 2)::

    python -m minimotovla noise-sweep outputs/checkpoints/classroom/privileged/seed0/privileged.pt \\
        --mm 0,5,10,15,20,30 --episodes 24 --mark-px 1.67

writes ``sweep.json`` (every level's summary, the image scale in mm per pixel) and ``sweep.png``
(in-domain success and grasp rate against the mean offset, in mm and in pixels of the VLM's
image). ``--mark-px P`` draws a line at P pixels: for example stage 0's held-out box-centre error
(``results/stage0/``). The pixel scale is measured, not assumed: the mean length in pixels of a
1 cm horizontal step at each task object's position, projected by the scene's camera
(:func:`pixel_scale_mm`), over the sweep's first scenes.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..sim import TASKS
from ..utils import BadInput, atomic_path, check_int, check_writable_dir, outputs_root, recorded_path
from .policy import PolicySpec
from .report import IN_DOMAIN
from .runner import MAX_WORKERS, evaluate
from .seeds import MAX_EPISODES, SPLITS

DEFAULT_MM = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0)  # per-axis standard deviations of the position error
SCALE_SCENES = 4  # scenes per task the pixel scale is measured on
VLM_IMAGE = 96    # the classroom VLM's image side (model/config.py), for the pixel axis


def mean_offset_mm(sigma_mm: float) -> float:
    """E||(dx, dy)|| for dx, dy ~ N(0, sigma^2): sigma * sqrt(pi / 2)."""
    return float(sigma_mm) * math.sqrt(math.pi / 2)


def pixel_scale_mm(tasks, seeds: dict, image_side: int = VLM_IMAGE, scenes: int = SCALE_SCENES) -> float:
    """Millimetres per pixel of an ``image_side`` image at the task objects (and targets): the mean
    over scenes, objects and the x / y directions of 10 mm / (pixels a 10 mm step moves)."""
    from ..sim.world import build_world

    ratios = []
    for task in tasks:
        for seed in seeds[task][:scenes]:
            world = build_world(int(seed), task)
            side = world.image_size[1]
            for body in filter(None, (TASKS[task].obj, TASKS[task].target)):
                p = world.body_pose(body)[0]
                for d in (np.array([0.01, 0, 0]), np.array([0, 0.01, 0])):
                    uv, _ = world.project(np.stack([p, p + d]))                      # (2, 2) pixels of the render
                    ratios.append(10.0 / (np.linalg.norm(uv[1] - uv[0]) * image_side / side))
            world.close()
    return float(np.mean(ratios))


def sweep(path, levels=DEFAULT_MM, tasks=IN_DOMAIN, episodes: int = 24, split: str = "eval", workers: int = 2,
          progress: bool = True) -> dict:
    """One evaluation per error level; ``{"levels": [...], "mm_per_px": ...}``."""
    rows = []
    for s in levels:
        spec = PolicySpec("checkpoint", str(path), {"noise_mm": float(s)})
        summary = evaluate(spec, tasks, episodes, workers, split, record_videos=0, progress=progress)
        m = summary["means"]["in_domain"] if set(tasks) <= set(IN_DOMAIN) else summary["means"]["all"]
        rows.append({"sigma_mm": float(s), "mean_offset_mm": mean_offset_mm(s), "success": m["success"],
                     "success_se": m["se"], "grasped": m["grasped"], "reached": m["reached"],
                     "tasks": {t: summary["tasks"][t]["success"] for t in tasks}, "seeds": summary["seeds"],
                     "git_revision": summary["git_revision"], "seconds": summary["seconds"]})
    return {"checkpoint": recorded_path(path), "split": split, "episodes": episodes, "tasks": list(tasks), "levels": rows,
            "mm_per_px": pixel_scale_mm(tasks, rows[0]["seeds"]), "image_side": VLM_IMAGE}


def plot(result: dict, out_png, mark_px: float | None = None) -> None:
    """Success and grasp rate against the mean offset (mm below, pixels of the VLM image above)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lv, k = result["levels"], result["mm_per_px"]
    x = [r["mean_offset_mm"] for r in lv]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.errorbar(x, [100 * r["success"] for r in lv], [100 * r["success_se"] for r in lv], marker="o", capsize=3,
                label="success")
    ax.plot(x, [100 * r["grasped"] for r in lv], marker="s", ls="--", label="grasped")
    if mark_px is not None:
        ax.axvline(mark_px * k, color="0.4", ls=":", label=f"{mark_px:g} px ({mark_px * k:.0f} mm)")
    ax.set_xlabel("mean horizontal error of the positions the policy reads (mm)")
    ax.set_ylabel(f"{'in-domain ' if set(result['tasks']) <= set(IN_DOMAIN) else ''}rate (%)")
    ax.set_ylim(0, 100)
    top = ax.secondary_xaxis("top", functions=(lambda mm: mm / k, lambda px: px * k))
    top.set_xlabel(f"the same in pixels of the VLM's {result['image_side']} px image ({k:.1f} mm per px)")
    fig.suptitle(f"privileged policy with a perception error ({result['episodes']} episodes per task and level)",
                 fontsize=10)
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def _levels(text: str) -> tuple:
    from ..train.privileged import check_noise_mm

    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise BadInput(f"--mm must be comma-separated millimetres, got {text!r}") from None
    if not vals or len(set(vals)) != len(vals):
        raise BadInput(f"--mm must list distinct values, got {text!r}")
    return tuple(sorted(check_noise_mm(v) for v in vals))


def add_arguments(parser) -> None:
    parser.add_argument("policy", metavar="PRIVILEGED", help="a privileged checkpoint (train/privileged.py)")
    parser.add_argument("--mm", default=",".join(f"{v:g}" for v in DEFAULT_MM),
                        help="per-axis standard deviations of the position error, millimetres")
    parser.add_argument("--tasks", default=",".join(IN_DOMAIN), help="comma-separated tasks (default: in-domain)")
    parser.add_argument("--episodes", type=int, default=24, help="episodes per task and level")
    parser.add_argument("--split", choices=list(SPLITS), default="eval")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--mark-px", type=float, default=None, help="draw a line at this error in pixels")
    parser.add_argument("--out", default=None, help="output folder (default: outputs/noise_sweep)")
    parser.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    levels = _levels(args.mm)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not tasks or any(t not in TASKS for t in tasks):
        raise BadInput(f"--tasks: unknown task in {args.tasks!r}; known: {', '.join(TASKS)}")
    check_int("--episodes", args.episodes, 1, MAX_EPISODES)
    check_int("--workers", args.workers, 1, MAX_WORKERS)
    if args.mark_px is not None and not 0 < args.mark_px < 1000:
        raise BadInput(f"--mark-px must be a positive number of pixels, got {args.mark_px}")
    if not Path(args.policy).is_file():
        raise BadInput(f"{args.policy}: no such checkpoint")
    PolicySpec("checkpoint", args.policy, {"noise_mm": levels[0]}).build()   # refuses a non-privileged file first
    out = check_writable_dir(Path(args.out) if args.out else outputs_root() / "noise_sweep", "--out")
    result = sweep(args.policy, levels, tasks, args.episodes, args.split, args.workers, not args.no_progress)
    result["mark_px"] = args.mark_px
    with atomic_path(out / "sweep.json") as tmp:
        Path(tmp).write_text(json.dumps(result, indent=1))
    plot(result, out / "sweep.png", args.mark_px)
    print(f"{'sigma (mm)':>10} {'mean offset':>12} {'success':>14} {'grasped':>8}")
    for r in result["levels"]:
        print(f"{r['sigma_mm']:>10g} {r['mean_offset_mm']:>9.1f} mm {100 * r['success']:>6.1f} ± "
              f"{100 * r['success_se']:>4.1f} % {100 * r['grasped']:>6.1f} %")
    print(f"pixel scale: {result['mm_per_px']:.1f} mm per pixel of a {VLM_IMAGE} px image at the task objects")
    print(f"results: {out}  (sweep.json, sweep.png)")
    return 0
