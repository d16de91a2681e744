"""``python -m minimotovla transfer STAGE1 [STAGE1 ...]``: does stage 1 predict a motion it saw done
only by *another* embodiment? The cross-embodiment probe, before any action is learned.

MotoVLA's claim on ``push_button`` is a chain of two links: stage 1 watches a *hand* press the
button, and after stage 2 the *gripper* presses it. Closed-loop success measures the whole chain.
The first link can be measured alone. Record the scripted robot expert doing every task on
validation scenes (``evaluate/seeds.py``'s ``val`` range: no stage ever trained on them), lift the
videos exactly as stage 1's robot videos are lifted, and ask each stage-1 checkpoint for the
gripper's future cloud. Per task and embodiment (the scorer of ``train/offline.py``):

- the error of the model's expected future, mean distance over valid point-steps (mm),
- beside the two baselines, *constant position* and *constant velocity*, and their ratio
  ``model / best baseline`` (below 1: the model knows where the points go; lower is better),
- the same with a swapped instruction: the next task in the table that the scene allows with another object
  (``sim/boxes.py: swap_task``; a stage 1 that reads box centres gets that task's boxes too): ``swap - model``
  > 0 means the instruction moves the prediction towards the truth;
- the **instruction sensitivity at motion onset**: the same two errors on the samples around the frame
  where the hand or gripper starts moving (``onset_rows``), swapped over right (``sensitivity``). Once a
  motion is under way its course says where it goes; at its start only the words can.

Reading: MotoVLA (R) never saw ``push_button``; MotoVLA (R + H) saw it as a hand only. If (R + H)'s
ratio on the *robot's* presses is clearly below (R)'s, the hand's motion reached the gripper inside
stage 1; if not, the embodiment gap already stops it here, whatever stage 2 does. ``knock_over_can``
(seen in robot video by both) and ``red_cube_in_cup`` (seen by neither) are the two references; the
``human`` rows show the hand's own presses, the motion (R + H) was trained on.

The probe's episodes and clouds are cached under ``<outputs>/transfer/<data preset>/`` (a second run
reuses them); the report goes to ``--out`` (``transfer.json`` and ``transfer.md``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..datasets.stage1 import ONSET_MM, onset_frame
from ..presets import data_preset
from ..sim import TASKS
from ..utils import BadInput, atomic_write_text, check_int, outputs_root, recorded_path

EMBODIMENTS = ("robot", "human")
ONSET_WINDOW = (-1, 2)   # samples at motion onset: query frames onset - 1 .. onset + 1 (the rest before it, the start)
DATASET_OF = {"robot": "unlabeled", "human": "human"}   # the generator's dataset that records each embodiment
MAX_EPISODES = 100                                        # probe episodes per task and embodiment, at most


def probe_tasks(embodiment: str, tasks=None) -> list[str]:
    """The tasks (default: all) the embodiment's demonstrator can do (the hand cannot knock a can over)."""
    from ..sim.human import supported_tasks

    can = list(TASKS) if embodiment == "robot" else supported_tasks()
    return [t for t in can if tasks is None or t in tasks]


def probe_root(preset: str, root=None) -> Path:
    return Path(root or outputs_root()) / "transfer" / data_preset(preset)


def record_probe(folder: Path, embodiment: str, tasks, episodes: int, preset: str) -> list[dict]:
    """``episodes`` successful demonstrations per task on validation scenes, in ``folder`` (a dataset
    folder with its manifest, as ``sim/generate.py`` writes them); episodes already there are kept."""
    from ..sim.generate import config_for, record_on_seeds
    from .seeds import task_seeds

    seeds = {task: task_seeds(task, 2 * episodes + 2, "val") for task in tasks}
    return record_on_seeds(folder, DATASET_OF[embodiment], config_for(data_preset(preset)), seeds, episodes,
                           {"seeds": "validation (evaluate/seeds.py)"})


def probe_data(preset: str, var, embodiment: str, tasks, episodes: int, image_size: int, n_points: int, root=None):
    """The probe's stage-1 dataset of one embodiment, lifted as ``var``'s videos are (cached); the hand's
    videos read at ``var.human_pace``, as that stage 1 read them (``train --human-pace``), the robot's as recorded."""
    from ..datasets.boxes import add_centres
    from ..datasets.split import FrameCache, preload
    from ..datasets.stage1 import Stage1Config, load_stage1
    from ..lifting.cli import lift_dataset
    from ..train.runs import lifted_config

    base = probe_root(preset, root)
    episodes_dir = base / "episodes" / embodiment
    record_probe(episodes_dir, embodiment, tasks, episodes, preset)
    cfg = lifted_config(preset, var, n_points)
    lifted = base / "lifted" / embodiment / cfg.variant()
    lift_dataset(episodes_dir, lifted, cfg, progress=False)
    pace = var.human_pace if embodiment == "human" else 1.0
    ds = load_stage1(lifted, episodes_dir, Stage1Config(io=var.io, pace=pace), name=embodiment)
    ds.frames = FrameCache(10**6, image_size)
    preload(ds.frames, ds.episode_paths, [pc.seed for pc in ds.clouds], False, f"{embodiment} frames")
    return add_centres(ds, in_state=var.stage1_boxes)       # the scene's objects: the swap names one of them


def task_rows(ds, task: str, n: int) -> np.ndarray:
    """Up to ``n`` samples (episode, frame, block) of ``task``'s episodes, a fixed random choice."""
    rows = ds.index[[ds.clouds[e].task == task for e in ds.index[:, 0]]] if len(ds.index) else ds.index
    keep = np.sort(np.random.default_rng(0).permutation(len(rows))[:n])
    return rows[keep]


def onset_rows(ds, task: str) -> np.ndarray:
    """The samples of ``task`` at motion onset (``ONSET_WINDOW`` around each episode's ``onset_frame``): where
    the motion so far says little and only the instruction can say what happens next."""
    keep = []
    for e, f, _ in ds.index:
        pc = ds.clouds[e]
        if pc.task == task:
            on = onset_frame(pc)
            keep.append(on is not None and on + ONSET_WINDOW[0] <= f < on + ONSET_WINDOW[1])
        else:
            keep.append(False)
    return ds.index[np.array(keep, bool)] if len(ds.index) else ds.index


def sensitivity(res: dict, unit: str = "mm") -> float:
    """Instruction sensitivity: the expected future's error with a swapped instruction over the error with the
    right one (1: the words change nothing; above 1: the right words bring the prediction closer)."""
    return res[f"swapped_instruction_expected_{unit}"] / res[f"model_expected_{unit}"]


def motion_stats(ds, task: str) -> dict:
    """What the demonstrations of ``task`` look like: episodes, steps per episode, how fast the true points
    move (mm per 0.2 s step, the simulator's ``points_gt``; the lifted ones where it is missing) and the share
    of tracked point-steps. The embodiment gap in numbers: a hand slower or longer than the gripper."""
    clouds = [pc for pc in ds.clouds if pc.task == task]
    speed = [1000 * np.linalg.norm(np.diff(pc.points if pc.points_gt is None else pc.points_gt, axis=0), axis=-1).mean()
             for pc in clouds if pc.T > 1]
    return {"episodes": len(clouds), "steps": float(np.mean([pc.T for pc in clouds])) if clouds else 0.0,
            "speed_mm_per_step": float(np.mean(speed)) if speed else 0.0,
            "valid_fraction": float(np.mean([pc.valid.mean() for pc in clouds])) if clouds else 0.0}


def seen_as(var, task: str) -> str:
    """Which of ``var``'s stage-1 videos show ``task``: "robot", "human", both, or "-"."""
    shown = [{"unlabeled": "robot", "labeled": "robot", "human": "human"}[d] for d in var.stage1 if d in TASKS[task].datasets]
    return " + ".join(dict.fromkeys(shown)) or "-"


def graft(model, stage2_path) -> dict:
    """Load every weight of a stage-2 run into ``model`` but its IO sets (``predictor.io.*``): the stage-2
    network, its VLM and the Predictor's transformer, read through stage 1's point encoder and decoder. What
    is left of stage 1's motion after stage 2 trained the same transformer on actions. A co-training run kept
    training that point IO set in stage 2 (its point loss), so it is read through its own (``io_from`` of the
    returned run says which). Returns the run."""
    import torch

    from ..train.runs import load_run, run_weights
    from ..train.variants import VARIANTS

    ckpt = load_run(stage2_path)
    if ckpt["stage"] != 2:
        raise BadInput(f"--after: {stage2_path} is a stage-{ckpt['stage']} checkpoint, not a stage2.pt")
    sd = run_weights(ckpt)                                   # the weights its policy acts with
    own = model.state_dict()
    trunk = {k: v for k, v in sd.items() if not k.startswith("predictor.io.")}
    var = VARIANTS.get(ckpt["variant"])
    ckpt["io_from"] = "stage 2" if var is not None and var.cotrain else "stage 1"
    io = {k: v for k, v in sd.items() if k.startswith("predictor.io.") and k in own} if ckpt["io_from"] == "stage 2" else {}
    bad = sorted(set(trunk) ^ {k for k in own if not k.startswith("predictor.io.")})
    bad += [k for k in trunk | io if k in own and own[k].shape != sd[k].shape]
    bad += [k for k in own if k.startswith("predictor.io.") and io and k not in io]   # a partial point IO set
    if bad:
        raise BadInput(f"--after: {stage2_path} is another architecture than the stage-1 run ({bad[0]})")
    with torch.no_grad():
        model.load_state_dict({**own, **trunk, **io})
    return ckpt


def probe_checkpoint(path, embodiments, episodes: int, samples: int, root=None, tasks=None, after=None) -> dict:
    """Every probe number of one stage-1 checkpoint: embodiment -> task -> ``score_stage1``'s dict.
    ``after``: a stage-2 run whose weights replace all but stage 1's IO sets first (:func:`graft`)."""
    from ..datasets.stage1 import Stage1Stats
    from ..train.offline import score_stage1
    from ..train.runs import load_run, model_from_run, recorded_variant

    ckpt = load_run(path)                                    # refuses a missing / corrupt / stage-0 file
    if ckpt["stage"] != 1:
        raise BadInput(f"{path}: a stage-{ckpt['stage']} checkpoint; the probe scores stage 1 (a stage1.pt)")
    model, tok = model_from_run(ckpt, path)
    var = recorded_variant(ckpt)
    stats, preset = Stage1Stats.from_dict(ckpt["stats"]), ckpt["settings"]["preset"]
    display = var.display + (f", human pace {var.human_pace:g}" if var.human_pace != 1.0 else "") + (
        f", onset share {var.onset_share:g}" if var.onset_share else "") + (", boxes" if var.stage1_boxes else "")
    out = {"checkpoint": recorded_path(path), "variant": var.name, "display": display, "seed": ckpt["seed"],
           "preset": preset, "git_revision": ckpt["git_revision"], "stage1_videos": list(var.stage1), "scores": {}}
    if after is not None:
        run = graft(model, after)
        other = run.get("display", run["variant"])
        if run["io_from"] == "stage 2":                       # co-training: its own point IO, trained on in stage 2
            shown = f"{other} after stage 2 (its point IO)"
        else:
            shown = f"{display} after stage 2" if run["variant"] == var.name else f"{display}'s IO on {other}'s stage 2"
        out.update(after=recorded_path(after), io_from=run["io_from"], display=shown)
    model.eval()
    for emb in embodiments:
        names = probe_tasks(emb, tasks)
        if not names:
            continue
        ds = probe_data(preset, var, emb, names, episodes, model.cfg.vlm.vision.image_size,
                        model.cfg.predictor.n_points, root)
        out["scores"][emb] = {t: {**score_stage1(model, tok, var, stats, ds, rows, full=False), "seen_as": seen_as(var, t),
                                  "motion": motion_stats(ds, t), "onset": _onset_scores(model, tok, var, stats, ds, t)}
                              for t in names if len(rows := task_rows(ds, t, samples))}
    return out


def _onset_scores(model, tok, var, stats, ds, task: str) -> dict | None:
    """``score_stage1`` on the task's samples at motion onset and their instruction sensitivity (None: no sample)."""
    from ..train.offline import score_stage1

    rows = onset_rows(ds, task)
    if not len(rows):
        return None
    res = score_stage1(model, tok, var, stats, ds, rows, full=False)
    return {**res, "sensitivity": sensitivity(res, "mm" if var.io == "points" else "px")}


def ratio(res: dict, unit: str = "mm") -> float:
    """Model error over the better of the two baselines (below 1: better than both)."""
    return res[f"model_expected_{unit}"] / min(res[f"constant_position_{unit}"], res[f"constant_velocity_{unit}"])


def _unit(c: dict) -> str:
    return "px" if c["variant"] == "tracks-2d" else "mm"


def summary(report: dict) -> dict:
    """(variant, embodiment) -> task -> (mean, s.e., seeds) of the ratio over the checkpoints (training seeds)."""
    groups: dict = {}
    for c in report["checkpoints"]:
        for emb, tasks in c["scores"].items():
            for t, r in tasks.items():
                groups.setdefault((c["display"], emb), {}).setdefault(t, []).append(ratio(r, _unit(c)))
    return {k: {t: (float(np.mean(v)), float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0, len(v))
                for t, v in tasks.items()} for k, tasks in groups.items()}


def summary_markdown(report: dict) -> str:
    """The ratio to the best baseline, mean ± s.e. over training seeds: a row per (variant, embodiment)."""
    tasks = list(TASKS)
    lines = ["| row | videos of | " + " | ".join(tasks) + " | seeds |", "|---|---|" + "---|" * (len(tasks) + 1)]
    for (row, emb), cells in summary(report).items():
        vals = [f"{cells[t][0]:.3f} ± {cells[t][1]:.3f}" if t in cells else "" for t in tasks]
        lines.append(f"| {row} | {emb} | " + " | ".join(vals) + f" | {max(n for _, _, n in cells.values())} |")
    return "\n".join(lines) + "\n"


def ratio_chart(report: dict, path: Path, embodiment: str = "robot") -> None:
    """Grouped bars: the ratio per task, one bar per row probed on ``embodiment``'s videos (mean ± s.e.)."""
    from .experiment_report import _figure, _save

    groups = {row: cells for (row, emb), cells in summary(report).items() if emb == embodiment}
    probed = {t for cells in groups.values() for t in cells}
    tasks = [t for t in probe_tasks(embodiment) if t in probed] or probe_tasks(embodiment)   # the tasks asked for
    x, w = np.arange(len(tasks)), 0.8 / max(len(groups), 1)
    fig, ax = _figure((max(7, 1.2 * len(tasks) + 2), 4))
    for k, (row, cells) in enumerate(groups.items()):
        m = [cells[t][0] if t in cells else np.nan for t in tasks]
        e = [cells[t][1] if t in cells else 0.0 for t in tasks]
        ax.bar(x + (k - (len(groups) - 1) / 2) * w, m, w, yerr=e, capsize=2, label=row)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xticks(x, tasks, rotation=20, ha="right", fontsize=8)
    ax.set(ylabel="model / best baseline (lower is better)",
           title=f"stage 1's expected future on the {embodiment}'s demonstrations\n(below the line: beats both baselines)")
    ax.legend(fontsize=7)
    _save(fig, path)


def sensitivity_summary(report: dict) -> dict:
    """(row, embodiment) -> (mean, s.e., checkpoints) of the instruction sensitivity at motion onset, each
    checkpoint's value the mean over the tasks it has onset samples of."""
    groups: dict = {}
    for c in report["checkpoints"]:
        for emb, tasks in c["scores"].items():
            vals = [r["onset"]["sensitivity"] for r in tasks.values() if r.get("onset")]
            if vals:
                groups.setdefault((c["display"], emb), []).append(float(np.mean(vals)))
    return {k: (float(np.mean(v)), float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0, len(v))
            for k, v in groups.items()}


def sensitivity_markdown(report: dict) -> str:
    """The instruction sensitivity at motion onset per row and embodiment (``sensitivity``)."""
    lines = ["| row | videos of | instruction sensitivity at onset | checkpoints |", "|---|---|---|---|"]
    lines += [f"| {row} | {emb} | {m:.3f} ± {se:.3f} | {n} |" for (row, emb), (m, se, n) in sensitivity_summary(report).items()]
    return "\n".join(lines) + "\n"


def motion_markdown(report: dict) -> str:
    """``motion_stats`` of every (embodiment, task) the first checkpoint was probed on."""
    lines = ["| videos of | task | episodes | steps | speed (mm / step) | tracked |", "|---|---|---|---|---|---|"]
    for emb, tasks in (report["checkpoints"][0]["scores"] if report["checkpoints"] else {}).items():
        for t, r in tasks.items():
            m = r["motion"]
            lines.append(f"| {emb} | {t} | {m['episodes']} | {m['steps']:.1f} | {m['speed_mm_per_step']:.1f} | "
                         f"{100 * m['valid_fraction']:.0f} % |")
    return "\n".join(lines) + "\n"


def markdown(report: dict) -> str:
    """The summary, then one row per (checkpoint, embodiment, task): errors, ratio, the swapped instruction."""
    lines = ["Stage 1's expected future against the better of the two baselines (ratio; below 1: better than both; "
             "mean ± s.e. over training seeds):", "", summary_markdown(report),
             "The probe's demonstrations (steps of 0.2 s; speed of the true points; tracked share of point-steps):", "",
             motion_markdown(report),
             "Instruction sensitivity at motion onset: the expected future's error with a swapped instruction over the "
             f"error with the right one, on the samples from {-ONSET_WINDOW[0]} frame before to {ONSET_WINDOW[1] - 1} "
             f"after the embodiment moved {ONSET_MM:g} mm (1: the words change nothing):", "",
             sensitivity_markdown(report), "Per checkpoint:", "",
             "| row | seed | embodiment | task | stage 1 saw it as | model (mm) | constant position | constant velocity "
             "| ratio to best baseline | swapped instruction (mm) | swap - model |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in report["checkpoints"]:
        unit = _unit(c)
        for emb, tasks in c["scores"].items():
            for t, r in tasks.items():
                m, s = r[f"model_expected_{unit}"], r[f"swapped_instruction_expected_{unit}"]
                lines.append(f"| {c['display']} | {c['seed']} | {emb} | {t} | {r['seen_as']} | {m:.1f} | "
                             f"{r[f'constant_position_{unit}']:.1f} | {r[f'constant_velocity_{unit}']:.1f} | "
                             f"{ratio(r, unit):.3f} | {s:.1f} | {s - m:+.2f} |")
    return "\n".join(lines) + "\n"


def run_transfer(paths, out: Path, embodiments=EMBODIMENTS, episodes: int = 8, samples: int = 64, root=None,
                 tasks=None, after=None) -> dict:
    """Probe every checkpoint (``after``: a stage-2 run per checkpoint, grafted first); write
    ``out/transfer.json`` and ``out/transfer.md``; return the report."""
    after = list(after) if after else [None] * len(paths)
    if len(after) != len(paths):
        raise BadInput(f"--after: one stage-2 run per stage-1 checkpoint, got {len(after)} for {len(paths)}")
    from ..utils import git_revision

    report = {"episodes_per_task": episodes, "samples_per_task": samples, "git_revision": git_revision(),
              "seeds": "validation range, evaluate/seeds.py: task_seeds(task, k, 'val')",
              "checkpoints": [probe_checkpoint(p, embodiments, episodes, samples, root, tasks, a)
                              for p, a in zip(paths, after)]}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "transfer.json", json.dumps(report, indent=1))
    atomic_write_text(out / "transfer.md", markdown(report))
    for emb in {e for c in report["checkpoints"] for e in c["scores"]}:
        ratio_chart(report, out / f"transfer_{emb}.png", emb)
    return report


# ----------------------------------------------------------------------------- command line
def add_arguments(parser) -> None:
    parser.add_argument("checkpoints", nargs="+", help="stage1.pt files (outputs/checkpoints/<preset>/<variant>/seed<k>/)")
    parser.add_argument("--episodes", type=int, default=8, help="probe episodes per task and embodiment")
    parser.add_argument("--samples", type=int, default=64, help="samples scored per task")
    parser.add_argument("--after", nargs="+", default=None,
                        help="stage2.pt runs, one per checkpoint: score their weights through stage 1's IO (forgetting)")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (default: every task each embodiment can do)")
    parser.add_argument("--embodiments", default="robot,human", help="robot, human or both (comma-separated)")
    parser.add_argument("--out", default=None, help="report folder (default: outputs/transfer/report)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def main(args) -> int:
    import torch

    from ..utils import check_writable_dir

    check_int("--episodes", args.episodes, 1, MAX_EPISODES)
    check_int("--samples", args.samples, 1, 100_000)
    embodiments = [e.strip() for e in args.embodiments.split(",") if e.strip()]
    if not embodiments or any(e not in EMBODIMENTS for e in embodiments):
        raise BadInput(f"--embodiments: a comma-separated subset of {', '.join(EMBODIMENTS)}, got {args.embodiments!r}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    unknown = [t for t in tasks or () if t not in TASKS]
    if unknown or tasks == []:
        raise BadInput(f"--tasks: unknown task {unknown[0] if unknown else args.tasks!r}; known tasks: {', '.join(TASKS)}")
    out = Path(args.out) if args.out else outputs_root() / "transfer" / "report"
    check_writable_dir(out)
    if args.threads:
        check_int("--threads", args.threads, 1, 256)
        torch.set_num_threads(args.threads)
    report = run_transfer([Path(p) for p in args.checkpoints], out, tuple(embodiments), args.episodes, args.samples,
                          tasks=tasks, after=[Path(a) for a in args.after] if args.after else None)
    print(markdown(report))
    print(f"wrote {out / 'transfer.json'} and {out / 'transfer.md'}")
    return 0
