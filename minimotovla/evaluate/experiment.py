"""``python -m minimotovla experiment``: the paper's experiments in miniature, resumable.

For every training seed and variant (``train/variants.py``): stage 1 (if the variant has
one), stage 2, then closed-loop evaluation on every task (``evaluate/runner.py``, the
evaluation seed range). Beside them, reference rows: the scripted expert (the ceiling),
the privileged policy (the same recipe on the true object positions, ``train/privileged.py``)
and random actions (the floor). The data-efficiency runs train stage 2 of pi0 (B) and
MotoVLA (R + H) on fewer labeled demos (``--fractions``) and evaluate the in-domain tasks.

**Resumable**: every run writes ``<out>/runs/<row>/seed<k>[_labeled<f>]/summary.json``
when its evaluation ends; a second call skips what is there, resumes a training stage
whose checkpoint stopped early (``--resume`` of the loop) and rebuilds the report
(``evaluate/experiment_report.py``) from the summaries. Settings of the preset are not
chosen here: they were fixed on the validation seed range (docs/experiments.md).

**Ctrl-C** (``interrupts.py``) abandons the run in progress (a training stage keeps its last
checkpoint, an evaluation writes nothing) and keeps every finished one: the command ends with
``interrupted: K of N runs kept; run the same command again to continue``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ..interrupts import Interrupted, remove_temporaries
from ..presets import check_preset, current_preset, pick
from ..utils import (
    BadInput,
    atomic_write_text,
    check_int,
    check_no_links_out,
    check_writable_dir,
    cut,
    outputs_root,
    recorded_path,
)
from .policy import PolicySpec


@dataclass(frozen=True)
class ExperimentConfig:
    variants: tuple           # the trained rows (train/variants.py names), in table order
    seeds: tuple              # training seeds
    episodes: int             # evaluation episodes per task and run
    fractions: tuple          # labeled fractions of the data-efficiency runs (1.0 is the main run)
    workers: int = 2          # rollout worker processes
    videos: int = 1           # rollout videos per task and run
    split: str = "eval"       # evaluation seed range ("val" while choosing settings)
    references: tuple = ("expert", "privileged", "random")  # reference rows to add (ceiling, perception solved, floor)
    steps1: int | None = None  # stage-1 steps (None: the preset's STAGE1); more than a run has: it is resumed
    steps2: int | None = None  # stage-2 steps (None: the preset's STAGE2)
    boxes: bool | None = None  # stage 2 with stage 0's boxes in the state (train/grounding.py; an extension, not the
                               # paper); None: the preset's (train/stage2.py: STAGE2, on at frozen)
    procs: int = 1            # processes each training stage runs in (train --procs: data-parallel, one thread each)
    procs1: int | None = None  # stage 1's processes (None: procs); each process holds all of stage 1's videos
    seed_start: int | None = None  # first scene seed of the evaluation (None: the split's first); a block no earlier
                                   # summary used keeps the final table's scenes unseen while settings were chosen
    scale_steps: bool = False  # the data-efficiency runs train stage 2 for the full run's steps x the fraction (the
                               # same passes over their demos; chosen on validation seeds), else the full run's steps


ALL = ("pi0", "motovla-r", "motovla-rh", "tracks-2d", "points-32", "grid", "cotrain", "separate")
FRACTION_ROWS = ("pi0", "motovla-rh")  # the variants of the data-efficiency runs (those of the preset's variants)
EXPERIMENT = {
    "tiny": ExperimentConfig(("pi0", "motovla-rh"), (0,), 1, (), workers=1, videos=0),
    "smoke": ExperimentConfig(("pi0", "motovla-rh"), (0,), 1, (0.5,), workers=1, videos=1),
    "classroom": ExperimentConfig(ALL, (0, 1, 2), 24, (0.25, 0.5)),
    # the main rows, 5 training seeds x 50 episodes per task, each stage on both cores (docs/experiments.md)
    "frozen": ExperimentConfig(("pi0", "motovla-r", "motovla-rh"), (0, 1, 2, 3, 4), 50, (), procs=2),
    # the transfer experiment (docs/experiments.md): the primary rows and the leave-task-out control, 5 training
    # seeds x 50 episodes per task, three labeled sizes; scenes from 5,000 into each task's evaluation seeds, a
    # block no committed summary used (they stop at 49)
    "transfer": ExperimentConfig(("pi0", "motovla-r", "motovla-rh", "motovla-rh-lto"), (0, 1, 2, 3, 4), 50,
                                 (0.25, 0.5), procs=2, seed_start=1_005_000, procs1=1),   # 2800 videos: 14 GB
}


def experiment_config(preset: str, **overrides) -> ExperimentConfig:
    """The preset's row of :data:`EXPERIMENT` with the overrides that are not None, ``boxes`` resolved."""
    return resolved(replace(pick(EXPERIMENT, preset), **{k: v for k, v in overrides.items() if v is not None}), preset)


def resolved(cfg: ExperimentConfig, preset: str) -> ExperimentConfig:
    """``cfg`` with ``boxes`` None replaced by the preset's stage-2 setting (the frozen preset: on)."""
    from ..train.stage2 import stage2_settings

    return cfg if cfg.boxes is not None else replace(cfg, boxes=stage2_settings(preset).boxes)


# ----------------------------------------------------------------------------- training (resumable)
def _complete(path: Path, steps: int | None, preset: str, root=None) -> bool | None:
    """True: a checkpoint with ``steps`` steps done (None: its own target); False: one with fewer;
    None: none, or one trained from another stage-0 backbone than the one in use (said in a ``note:``)."""
    if not path.exists():
        return None
    from ..train.runs import load_run

    ck = load_run(path)
    stale = _stale(ck, preset, root)
    if stale:
        print(f"note: {path}: {stale}; training it again")
        return None
    return ck["step"] >= (steps or ck["settings"]["loop"]["steps"])


def _stale(record: dict, preset: str, root=None) -> str | None:
    """Why a run (its checkpoint or its evaluation summary) must be done again: it started from
    another stage-0 backbone than the one in use; None if not (or if either is unknown)."""
    from ..train.checkpoint import backbone_id, stage0_path
    from ..train.runs import other_backbone

    current = stage0_path(preset, None, root)
    return other_backbone(record, backbone_id(current)) if current.exists() else None


def ensure_stage(stage: int, preset: str, variant: str, seed: int, root=None, progress=True, fraction=1.0,
                 steps: int | None = None, boxes: bool | None = None, procs: int = 1) -> Path:
    """Train (or resume, or skip) one stage of one run to ``steps`` (None: the preset's); the checkpoint path.
    ``boxes``: stage 2 with stage 0's boxes in the state (its own checkpoint file); None: the preset's. Without
    boxes, a stage 1 that would read the box centres (the transfer preset's) reads none, in both stages.
    ``procs``: the processes it trains in (``train/parallel.py``)."""
    from ..train.parallel import call
    from ..train.stage1 import stage1_file, stage1_settings, train_stage1
    from ..train.stage2 import stage2_path, stage2_settings, train_stage2

    boxes = stage2_settings(preset).boxes if boxes is None else bool(boxes)
    if stage == 1:
        train, settings = train_stage1, stage1_settings(preset, variant, stage1_boxes=None if boxes else False)
        path = stage1_file(preset, variant, seed, settings, root)
    else:
        train, settings = train_stage2, stage2_settings(preset, labeled_fraction=fraction, boxes=boxes)
        path = stage2_path(preset, variant, seed, settings, root)
    done = _complete(path, steps, preset, root)
    if done:
        return path
    call(train, procs, preset=preset, variant=variant, seed=seed, steps=steps, root=root, progress=progress,
         resume=done is False, settings=settings, force=done is None)   # a stale run is replaced, worse or not
    return path


def stage2_steps(cfg: ExperimentConfig, preset: str, fraction: float = 1.0) -> int | None:
    """Stage 2's steps for a run on ``fraction`` of the demos: ``cfg.steps2`` (None: the preset's), times the
    fraction when ``cfg.scale_steps`` (at least the warm-up's)."""
    if not cfg.scale_steps or fraction >= 1:
        return cfg.steps2
    from ..train.stage2 import stage2_settings

    loop = stage2_settings(preset).loop
    return max(loop.warmup, round((cfg.steps2 or loop.steps) * fraction))


def ensure_privileged(preset: str, seed: int, root=None) -> Path:
    from ..sim.generate import ensure_datasets, labeled_dir
    from ..train.privileged import PRIVILEGED, train_privileged
    from ..train.runs import run_dir

    path = run_dir(preset, "privileged", seed, root) / "privileged.pt"
    if not path.exists():
        ensure_datasets(preset=preset, root=root, datasets=("labeled",))
        path.parent.mkdir(parents=True, exist_ok=True)
        train_privileged(labeled_dir(preset, root), path, pick(PRIVILEGED, preset), seed)
    return path


# ----------------------------------------------------------------------------- one run
def evaluate_once(out: Path, spec: PolicySpec, cfg: ExperimentConfig, tasks, meta: dict, progress=True,
                  again: bool = False) -> dict:
    """Evaluate ``spec`` into ``out`` unless ``out/summary.json`` exists already (``again``: replace it);
    the summary."""
    from .runner import evaluate

    done = out / "summary.json"
    if done.exists() and not again:
        from .experiment_report import read_summary

        try:
            return read_summary(done)
        except BadInput as exc:
            print(f"note: {cut(exc)}; evaluating again")
    t0 = time.perf_counter()
    start = cfg.seed_start if cfg.split == "eval" else None            # a validation run: the val range's own
    s = evaluate(spec, list(tasks), cfg.episodes, cfg.workers, cfg.split, start, record_videos=cfg.videos,
                 out_dir=out, progress=progress)
    s.update(meta, eval_seconds=time.perf_counter() - t0)
    atomic_write_text(done, json.dumps(s, indent=1))
    return s


def _train_seconds(*paths) -> float:
    from ..train.runs import load_run

    return float(sum(load_run(p)["seconds"] for p in paths if p is not None))


def run_folder(out: Path, variant: str, seed: int, cfg: ExperimentConfig, fraction: float = 1.0) -> Path:
    """``<out>/runs/<variant>/seed<k>[_labeled<f>][<tag>]``: the folder of one trained run's evaluation."""
    from .experiment_report import run_tag

    tag = ("" if fraction >= 1 else f"_labeled{fraction:g}") + run_tag(cfg)
    return out / "runs" / variant / f"seed{seed}{tag}"


def run_variant(variant: str, seed: int, cfg: ExperimentConfig, preset: str, out: Path, root=None, progress=True,
                fraction: float = 1.0, tasks=None) -> dict:
    from ..sim import TASKS
    from ..train.variants import get_variant

    var = get_variant(variant)
    from .experiment_report import labeled_per_task

    target = run_folder(out, variant, seed, cfg, fraction)
    again = False
    if (target / "summary.json").exists():
        from .experiment_report import read_summary

        try:
            done = read_summary(target / "summary.json")
            stale = _stale(done, preset, root)
        except BadInput as exc:                           # damaged: this run is evaluated again
            done, stale = None, cut(exc)
        if not stale:
            return done
        print(f"note: {target}: {stale}; training and evaluating it again")
        again = True
    from ..train.variants import stage1_variant

    p1 = ensure_stage(1, preset, stage1_variant(var).name, seed, root, progress, steps=cfg.steps1, boxes=cfg.boxes,
                      procs=cfg.procs1 or cfg.procs) if var.has_stage1 else None      # co-training: (R + H)'s stage-1 run
    p2 = ensure_stage(2, preset, variant, seed, root, progress, fraction, stage2_steps(cfg, preset, fraction), cfg.boxes,
                      cfg.procs)
    from ..train.runs import load_run

    run = load_run(p2)
    meta = {"row": var.display, "variant": variant, "seed": seed, "labeled_fraction": fraction,
            "checkpoint": recorded_path(p2), "train_seconds": _train_seconds(p1, p2), "backbone": run.get("backbone"),
            "labeled_per_task": labeled_per_task(run)}
    return evaluate_once(target, PolicySpec("checkpoint", str(p2)), cfg, tasks or list(TASKS), meta, progress,
                         again=again)


def run_references(cfg: ExperimentConfig, preset: str, out: Path, root=None, progress=True) -> None:
    from ..sim import TASKS

    for name, spec in (("expert", PolicySpec("expert")), ("random", PolicySpec("random"))):
        if name in cfg.references:
            evaluate_once(out / "runs" / name / "seed0", spec, cfg, list(TASKS), {"row": name, "seed": 0}, progress)
    for seed in cfg.seeds if "privileged" in cfg.references else ():
        target = out / "runs" / "privileged" / f"seed{seed}"
        if _readable(target / "summary.json"):
            continue                            # evaluated already: its checkpoint is not needed (nor trained)
        path = ensure_privileged(preset, seed, root)
        evaluate_once(target, PolicySpec("checkpoint", str(path)), cfg, list(TASKS),
                      {"row": "privileged", "seed": seed}, progress)


def _readable(path: Path) -> bool:
    """``path`` holds a summary that parses (a damaged one is evaluated again by ``evaluate_once``)."""
    from .experiment_report import read_summary

    try:
        return isinstance(read_summary(path), dict)
    except (OSError, BadInput):
        return False


def run_experiment(preset: str | None = None, out=None, root=None, progress: bool = True,
                   cfg: ExperimentConfig | None = None, **overrides) -> Path:
    """Everything of the module docstring; returns the report folder. ``cfg``: instead of the preset's."""
    from ..evaluate.report import IN_DOMAIN
    from .experiment_report import write_report

    preset = check_preset(preset or current_preset())
    cfg = resolved(replace(cfg or experiment_config(preset), **{k: v for k, v in overrides.items() if v is not None}),
                   preset)
    out = Path(out or outputs_root() / "experiment" / preset)
    check_writable_dir(out, "experiment folder")
    check_no_links_out(out, "experiment folder")  # every run writes inside it: a link out would write elsewhere
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        for seed in cfg.seeds:
            for v in cfg.variants:
                run_variant(v, seed, cfg, preset, out, root, progress)
            for frac in cfg.fractions:
                for v in [v for v in FRACTION_ROWS if v in cfg.variants]:
                    run_variant(v, seed, cfg, preset, out, root, progress, frac, tasks=IN_DOMAIN)
        run_references(cfg, preset, out, root, progress)
    except KeyboardInterrupt:                  # Ctrl-C, wherever it came: in training, in an evaluation
        with contextlib.suppress(BadInput):    # its time counts in the experiment's total too
            _log_runtime(out, time.perf_counter() - t0, cfg, preset, interrupted=True)
        raise _interrupted(cfg, out) from None
    _log_runtime(out, time.perf_counter() - t0, cfg, preset)   # first: a report that fails keeps this call's time
    return write_report(out, cfg, preset)


def run_folders(cfg: ExperimentConfig, out: Path) -> list[Path]:
    """The folder of every run :func:`run_experiment` makes, in its order (each gets a summary.json)."""
    folders = []
    for seed in cfg.seeds:
        folders += [run_folder(out, v, seed, cfg) for v in cfg.variants]
        folders += [run_folder(out, v, seed, cfg, frac) for frac in cfg.fractions
                    for v in FRACTION_ROWS if v in cfg.variants]
    folders += [out / "runs" / name / "seed0" for name in ("expert", "random") if name in cfg.references]
    return folders + [out / "runs" / "privileged" / f"seed{seed}" for seed in cfg.seeds
                      if "privileged" in cfg.references]


def _interrupted(cfg: ExperimentConfig, out: Path) -> Interrupted:
    """Ctrl-C: every finished run is kept (its summary.json; the next call skips it), no temporary file is left
    in a run's folder; ``interrupted: K of N runs kept``."""
    folders = run_folders(cfg, out)
    for folder in folders:
        remove_temporaries(folder)
    return Interrupted.counted(sum(_readable(folder / "summary.json") for folder in folders), len(folders), "runs")


def _log_runtime(out: Path, seconds: float, cfg, preset, interrupted: bool = False) -> None:
    """Append this call's wall time to ``out/runtime.json`` (``interrupted``: the call was stopped by Ctrl-C); a log
    that is not a JSON list is left as it is."""
    log = out / "runtime.json"
    try:
        rows = json.loads(log.read_text()) if log.exists() else []
    except (OSError, ValueError):
        rows = None
    if not isinstance(rows, list):
        raise BadInput(f"{log} is not a readable JSON list; the runs' summaries are written: move the file away "
                       "and run the command again to write the report")
    rows.append({"seconds_this_call": seconds, "preset": preset, "config": asdict(cfg),
                 "date": time.strftime("%Y-%m-%d %H:%M:%S"), **({"interrupted": True} if interrupted else {})})
    atomic_write_text(log, json.dumps(rows, indent=1))


# ----------------------------------------------------------------------------- command line
def add_arguments(parser) -> None:
    parser.add_argument("--preset", default=None, help="tiny / smoke / classroom / long / frozen (default: the current preset)")
    parser.add_argument("--variants", default=None, help="comma-separated variants (default: the preset's; all eight)")
    parser.add_argument("--seeds", default=None, help="comma-separated training seeds (default: 0,1,2)")
    parser.add_argument("--episodes", type=int, default=None, help="evaluation episodes per task (default: 24)")
    parser.add_argument("--fractions", default=None,
                        help="labeled fractions of the data-efficiency runs, e.g. 0.25,0.5 (none: skip them)")
    parser.add_argument("--workers", type=int, default=None, help="rollout worker processes (default: 2)")
    parser.add_argument("--steps1", type=int, default=None, help="stage-1 steps (default: the preset's; more resumes)")
    parser.add_argument("--steps2", type=int, default=None, help="stage-2 steps (default: the preset's; more resumes)")
    parser.add_argument("--boxes", action=argparse.BooleanOptionalAction, default=None,
                        help="stage 2 with stage 0's boxes in the state (train/grounding.py; an extension, not the "
                             "paper; its runs get their own folders and checkpoints; default: the preset's, on at "
                             "frozen; --no-boxes turns them off)")
    parser.add_argument("--out", default=None, help="report folder (default: outputs/experiment/<preset>)")
    parser.add_argument("--no-progress", action="store_true")


def _csv(text, kind, what):
    """The comma-separated values of ``--what`` (at least one), each read by ``kind``."""
    try:
        values = tuple(kind(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise BadInput(f"--{what} must be comma-separated {kind.__name__}s, got {cut(repr(text))}") from None
    if not values:
        raise BadInput(f"--{what} names no value (got {text!r}); leave it out for the preset's")
    return values


def main(args) -> int:
    from ..train.variants import get_variant

    preset = check_preset(args.preset or current_preset())
    over = {"episodes": args.episodes, "workers": args.workers, "steps1": args.steps1, "steps2": args.steps2,
            "boxes": args.boxes}
    for name in ("steps1", "steps2"):
        if over[name] is not None:
            check_int(f"--{name}", over[name], 1, 1_000_000)
    if args.variants:
        over["variants"] = tuple(get_variant(v).name for v in _csv(args.variants, str, "variants"))
    if args.seeds:
        over["seeds"] = tuple(check_int("--seeds", s, 0, 2**31) for s in _csv(args.seeds, int, "seeds"))
    if args.fractions and args.fractions.strip().lower() == "none":
        over["fractions"] = ()
    elif args.fractions:
        over["fractions"] = _csv(args.fractions, float, "fractions")
        if not all(0 < f < 1 for f in over["fractions"]):
            raise BadInput(f"--fractions must lie in (0, 1), got {args.fractions!r}")
    if args.episodes is not None:
        check_int("--episodes", args.episodes, 1, 10_000)
    if args.workers is not None:
        check_int("--workers", args.workers, 1, 64)
    if args.out:
        check_writable_dir(args.out, "--out")
    report = run_experiment(preset, args.out, progress=not args.no_progress, **over)
    print((report / "table.md").read_text())
    print(f"report: {report}")
    return 0
