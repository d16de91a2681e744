"""``python -m minimotovla lift``: a dataset of episodes -> dynamic point clouds.

    python -m minimotovla lift                         # every dataset of the current preset
    python -m minimotovla lift --dataset human --depth-source mono --align table
    python -m minimotovla lift --src my_episodes/ --out my_clouds/ --n-points 32

Output (cached: an episode already lifted with the same settings is skipped
unless ``--force``; every file is written atomically)::

    outputs_root()/lifted/<preset>/<dataset>/<variant>/
        ep_XXXXX.npz     one DynamicPointCloud per kept episode (minimotovla.datasets.pointcloud)
        manifest.json    one row per kept episode
        report.json      settings, kept/dropped counts with reasons, metrics against
                         the simulator's ground truth, throughput

From Python: :func:`lift_dataset` (folder -> folder) and :func:`ensure_lifted`
(preset + dataset name -> folder, generating the episodes if needed).

Ctrl-C (``interrupts.py``) ends the command after the episode being lifted: the clouds
so far are kept, with their manifest and a report marked ``"interrupted": true``, and
the same command run again lifts the rest (the clouds are its cache).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..datasets.episode import EpisodeError, load_episode, read_manifest, write_manifest
from ..datasets.pointcloud import PointCloudError, load_pointcloud, save_pointcloud
from ..interrupts import Interrupted, deferred_ctrl_c, remove_temporaries
from ..presets import check_preset, current_preset, data_preset
from ..utils import (
    BadInput,
    atomic_write_text,
    check_float,
    check_int,
    check_memory,
    check_output_kind,
    check_separate,
    check_writable_dir,
    git_revision,
    outputs_root,
    read_json,
    safe_child,
)
from .config import MAX_POINTS, MAX_QUERIES, PRESET_QUERIES, preset_config
from .metrics import lift_with_truth, summarize
from .pipeline import ALIGNMENTS, DEPTH_SOURCES, MASK_SOURCES, SAMPLINGS, LiftConfig, LiftingError

DATASETS = ("labeled", "unlabeled", "human")
REPORT = "report.json"
# Memory estimate of one lifting run: every kept cloud stays in memory for the report, and each
# point of each frame holds points, ground truth, 2D tracks, their truth, validity and float64
# intermediates of tracking and lifting (~40 float32/int32 values); plus one episode being lifted.
BYTES_PER_POINT_FRAME = 160
DEFAULT_T = 100  # frames assumed for a manifest row that does not say its T


def _source_stamp(path: Path) -> list:
    """[size, mtime_ns] of a source episode: a regenerated episode invalidates its cached cloud."""
    if not path.is_file():
        return []
    st = path.stat()
    return [int(st.st_size), int(st.st_mtime_ns)]


def _cached(path: Path, cfg: LiftConfig, stamp: list):
    """The cloud at ``path`` if it exists, is readable and was lifted with ``cfg`` from
    the same source file (``stamp``); else None."""
    if not path.is_file():
        return None
    try:
        pc = load_pointcloud(path)
    except PointCloudError:
        return None
    ok = pc.extra.get("config") == cfg.to_dict() and pc.extra.get("source_stamp") == stamp
    return pc if ok else None


def _old_report(out_dir: Path, cfg: LiftConfig) -> dict:
    """The report of a previous run with the same settings, or {}. The report is this
    command's own cache: a damaged one is ignored (and rebuilt) with a note."""
    if not (out_dir / REPORT).is_file():
        return {}
    try:
        old = read_json(out_dir / REPORT, BadInput, "report")
        if not isinstance(old, dict) or not all(isinstance(d, dict) and isinstance(d.get("file"), str)
                                                and isinstance(d.get("reason"), str) for d in old.get("dropped", [])):
            raise BadInput(f"report file {out_dir / REPORT} has an unexpected layout")
    except BadInput as exc:
        print(f"note: {exc}; it is rebuilt", file=sys.stderr)
        return {}
    return old if old.get("config") == cfg.to_dict() else {}


def _is_our_cloud(path: Path) -> bool:
    """True if ``path`` is a point cloud that lifting wrote (the only kind of file it deletes)."""
    try:
        return "source_stamp" in load_pointcloud(path).extra
    except PointCloudError:
        return False


def check_lift_memory(rows: list, cfg: LiftConfig) -> None:
    """Refuse a run whose estimated working set is above the memory budget (utils.check_memory)."""
    frames = [r.get("T") if isinstance(r.get("T"), int) and r.get("T") > 0 else DEFAULT_T for r in rows]
    estimate = (sum(frames) + max(frames, default=0)) * cfg.n_points * cfg.n_queries * BYTES_PER_POINT_FRAME
    check_memory(f"lifting {len(rows)} episodes ({sum(frames)} frames) x {cfg.n_points * cfg.n_queries} points", estimate)


def _lift_one(src_dir: Path, row: dict, cfg: LiftConfig):
    """(cloud, None, T) for a kept episode, (None, reason, T) for a dropped one (or a missing/corrupt file)."""
    try:
        ep = load_episode(src_dir / row["file"])
    except EpisodeError as exc:
        return None, str(exc), 0
    try:
        pc = lift_with_truth(ep, cfg, name=row["file"])
    except LiftingError as exc:
        return None, str(exc), ep.T
    pc.extra["episode_path"] = str((src_dir / row["file"]).resolve())  # for the viewer
    pc.extra["source_stamp"] = _source_stamp(src_dir / row["file"])
    if pc.extra["valid_fraction"] < cfg.min_valid_fraction:
        return None, (f"valid fraction {pc.extra['valid_fraction']:.3f} below "
                      f"min_valid_fraction {cfg.min_valid_fraction}"), ep.T
    return pc, None, ep.T


def lift_dataset(src_dir, out_dir, cfg: LiftConfig | None = None, force: bool = False,
                 progress: bool = True) -> dict:
    """Lift every episode of ``src_dir`` into ``out_dir``; return (and write) the report. Ctrl-C: the
    episode being lifted is finished, what is done is written (:func:`_write_interrupted`) and
    ``interrupts.Interrupted`` is raised; the next call continues."""
    with deferred_ctrl_c() as ctrl_c:
        return _lift_dataset(src_dir, out_dir, cfg, force, progress, ctrl_c)


def _lift_dataset(src_dir, out_dir, cfg, force, progress, ctrl_c) -> dict:
    """:func:`lift_dataset`, Ctrl-C read from ``ctrl_c`` (``interrupts.CtrlC``) between two episodes."""
    from tqdm import tqdm

    cfg = (cfg or LiftConfig()).validate()
    src_dir, out_dir = Path(src_dir), Path(out_dir)
    check_separate(src_dir, out_dir, "source folder", "output folder")
    check_writable_dir(out_dir)
    rows = read_manifest(src_dir)  # every row's file is checked to stay inside src_dir
    if not force and up_to_date(src_dir, out_dir, cfg):      # finished before: its report, no cloud read
        old = _old_report(out_dir, cfg)
        return {**old, "throughput": {**old.get("throughput", {}), "cached": True}}
    check_lift_memory(rows, cfg)
    outs = [safe_child(out_dir, row["file"]) for row in rows]  # ... and inside out_dir
    old = {} if force else _old_report(out_dir, cfg)
    drops = {(d["file"], tuple(d.get("source_stamp", ()))): d["reason"] for d in old.get("dropped", [])}
    kept, dropped, clouds, frames, seconds = [], [], [], 0, 0.0
    for row, out in tqdm(list(zip(rows, outs)), desc=f"lift {src_dir.name}", disable=not progress, leave=False):
        if ctrl_c.requested:
            break
        stamp = _source_stamp(src_dir / row["file"])
        pc = None if force else _cached(out, cfg, stamp)
        reason = drops.get((row["file"], tuple(stamp))) if pc is None else None
        if pc is None and reason is None:
            start = time.perf_counter()
            pc, reason, T = _lift_one(src_dir, row, cfg)
            seconds, frames = seconds + time.perf_counter() - start, frames + T
            if pc is not None:
                save_pointcloud(pc, out)
        if pc is None:
            if _is_our_cloud(out):
                out.unlink()  # a stale cloud (ours) from other settings must not look kept
            dropped.append({"file": row["file"], "reason": reason, "source_stamp": stamp})
            continue
        clouds.append(pc)
        kept.append({"file": row["file"], "task": pc.task, "embodiment": pc.embodiment, "seed": pc.seed,
                     "T": pc.T, "n": pc.n, "query_frame": pc.query_frame,
                     "valid_fraction": round(pc.extra["valid_fraction"], 4), "source_stamp": stamp,
                     "cloud_stamp": _source_stamp(out)})
    report = _report(src_dir, cfg, clouds, dropped, len(rows), frames, seconds)
    if len(kept) + len(dropped) < len(rows):
        _write_interrupted(out_dir, kept, report)
        raise Interrupted.counted(len(kept) + len(dropped), len(rows), f"{src_dir.name} episodes", "done")
    write_manifest(out_dir, kept)
    if frames == 0 and old.get("throughput"):  # everything was cached: keep the last measured speed
        report["throughput"] = {**old["throughput"], "cached": True}
    atomic_write_text(out_dir / REPORT, json.dumps(report, indent=1))
    return report


def _write_interrupted(out_dir: Path, kept: list, report: dict) -> None:
    """What an interrupted run keeps: its report (marked ``interrupted``; its drops are the next run's cache)
    first, then the manifest of the clouds lifted so far (a folder with both is lifted clouds,
    ``utils.folder_data_kind``); no temporary file is left."""
    remove_temporaries(out_dir)
    atomic_write_text(out_dir / REPORT, json.dumps({**report, "interrupted": True}, indent=1))
    write_manifest(out_dir, kept)


def _report(src_dir, cfg, clouds, dropped, total, frames, seconds) -> dict:
    ious = [pc.extra["mask_iou_mean"] for pc in clouds]
    return {"source": str(src_dir), "variant": cfg.variant(), "config": cfg.to_dict(), "git": git_revision(),
            "episodes": total, "kept": len(clouds), "dropped_count": len(dropped), "dropped": dropped,
            "mask_iou_color_vs_render": float(np.mean(ious)) if ious else None,
            "valid_but_hidden": float(np.mean([pc.extra["valid_but_hidden"] for pc in clouds])) if clouds else None,
            "metrics": summarize(clouds),
            "throughput": {"lifted_episodes_seconds": round(seconds, 3), "lifted_frames": frames,
                           "frames_per_second": round(frames / seconds, 2) if seconds > 0 else None}}


def lifted_dir(preset: str, dataset: str, cfg: LiftConfig, root=None) -> Path:
    """``<root>/lifted/<preset>/<dataset>/<variant>`` (root: outputs_root(); ``long`` uses the classroom clouds)."""
    return Path(root or outputs_root()) / "lifted" / data_preset(preset) / dataset / cfg.variant()


def ensure_lifted(preset: str | None = None, dataset: str = "human", cfg: LiftConfig | None = None,
                  root=None, force: bool = False, progress: bool = False) -> Path:
    """Generate the episodes if needed, lift them (cached) and return the lifted folder (a preset whose stage 1
    reads more videos, ``sim/generate.py: VIDEOS``: its ``<dataset>_<n>`` folder, lifted beside the others)."""
    from ..sim.generate import ensure_datasets, video_dir

    if dataset not in DATASETS:
        raise LiftingError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    preset = preset or current_preset()
    cfg = (cfg or preset_config(preset)).validate()
    ensure_datasets(preset=preset, root=root)
    src = video_dir(preset, dataset, root)
    out = lifted_dir(preset, src.name, cfg, root)
    lift_dataset(src, out, cfg, force=force, progress=progress)
    return out


def up_to_date(src_dir: Path, out_dir: Path, cfg: LiftConfig) -> bool:
    """True when ``out_dir`` is the finished lift of every episode of ``src_dir`` under ``cfg``, told without
    reading a cloud: its report has these settings and was not interrupted, and each source episode is a cloud of
    the manifest (the source and the cloud file with the size and time recorded) or a recorded drop."""
    old = _old_report(out_dir, cfg) if (out_dir / "manifest.json").is_file() else {}
    if not old or old.get("interrupted"):
        return False
    try:
        kept = {r["file"]: r for r in read_manifest(out_dir)}
        rows = read_manifest(src_dir)
    except EpisodeError:
        return False
    drops = {(d["file"], tuple(d.get("source_stamp", ()))) for d in old.get("dropped", [])}
    clouds = 0
    for row in rows:
        stamp, mine = _source_stamp(src_dir / row["file"]), kept.get(row["file"], {})
        if (row["file"], tuple(stamp)) in drops:
            continue
        if not stamp or mine.get("source_stamp") != stamp or mine.get("cloud_stamp") != _source_stamp(out_dir / row["file"]):
            return False
        clouds += 1
    return clouds == len(kept)


# ---------------------------------------------------------------- the CLI
def add_arguments(parser) -> None:
    d = LiftConfig()
    parser.add_argument("--preset", default=None, help="dataset preset (default: the current one)")
    parser.add_argument("--dataset", default="all", choices=(*DATASETS, "all"), help="which dataset to lift")
    parser.add_argument("--src", default=None, help="lift this episode folder instead (needs --out)")
    parser.add_argument("--out", default=None, help="output folder for --src")
    parser.add_argument("--n-points", type=int, default=d.n_points, help="points per cloud (paper: 200)")
    parser.add_argument("--sampling", default=d.sampling, choices=SAMPLINGS)
    parser.add_argument("--mask-source", default=d.mask_source, choices=MASK_SOURCES)
    parser.add_argument("--depth-source", default=d.depth_source, choices=DEPTH_SOURCES)
    parser.add_argument("--align", default=d.align, choices=ALIGNMENTS, help="mono depth alignment")
    parser.add_argument("--n-queries", type=int, default=None,
                        help=f"query frames per episode, n points each (paper: 1; 1..{MAX_QUERIES}; "
                             f"default: the preset's, {PRESET_QUERIES})")
    parser.add_argument("--fb-threshold", type=float, default=d.fb_threshold, help="forward-backward check (px)")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--force", action="store_true", help="lift again even if cached")
    parser.add_argument("--no-progress", action="store_true")


def _config(args) -> LiftConfig:
    """The settings; --n-queries defaults to the preset's (``PRESET_QUERIES``; 1 for --src)."""
    n_queries = args.n_queries or (1 if args.src else PRESET_QUERIES.get(data_preset(args.preset), 1))
    return LiftConfig(n_points=args.n_points, sampling=args.sampling, mask_source=args.mask_source,
                      depth_source=args.depth_source, align=args.align, fb_threshold=args.fb_threshold,
                      n_queries=n_queries, seed=args.seed).validate()


def format_report(name: str, r: dict) -> str:
    """One line of the closing table."""
    m, f = r["metrics"], lambda x, p=1: "-" if x is None else f"{x:.{p}f}"
    e2, e3 = m.get("err_2d_px", {}), m.get("err_3d_mm", {})
    return (f"{name:<10} {r['kept']:>4}/{r['episodes']:<4} {f(r['mask_iou_color_vs_render'], 3):>6} "
            f"{f(m.get('valid_fraction'), 3):>6} {f(e2.get('median'), 2):>6} {f(e2.get('p90'), 2):>6} "
            f"{f(e3.get('median')):>7} {f(e3.get('p90')):>7} {f(r['throughput']['frames_per_second']):>8}")


def check_args(args) -> None:
    """Every lift setting, before any work: bounded counts, finite numbers, --src/--out together."""
    check_int("--n-points", args.n_points, 1, MAX_POINTS)
    if args.n_queries is not None:
        check_int("--n-queries", args.n_queries, 1, MAX_QUERIES)
    check_float("--fb-threshold", args.fb_threshold, 0, 1000, allow_inf=True)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    if args.src and not args.out:
        raise BadInput("--src needs --out")
    if args.out and not args.src:
        raise BadInput("--out needs --src (without --src, clouds go to the outputs folder)")
    if args.src:
        check_separate(args.src, args.out)
        check_writable_dir(args.out, "--out")
        check_output_kind(args.out, "--out", allowed=("lifted clouds",))  # a dataset, checkpoints: never written over
    if args.preset is not None:
        check_preset(args.preset)


def main(args) -> int:
    check_args(args)
    try:
        return _run(args)
    except (LiftingError, EpisodeError) as exc:  # bad settings or a bad dataset folder: a clear message
        raise BadInput(str(exc)) from exc


def _run(args) -> int:
    """The lift command; one Ctrl-C for all of it: the episode being lifted (or generated) is finished first."""
    with deferred_ctrl_c():
        return _lift_all(args)


def _lift_all(args) -> int:
    """Generate what is missing, then lift every dataset asked for and print its line of the table."""
    cfg = _config(args)
    if args.src:
        jobs = [(Path(args.src).name, Path(args.src), Path(args.out))]
    else:
        from ..sim.generate import ensure_datasets, video_dir

        preset = args.preset or current_preset()
        ensure_datasets(preset=preset)
        names = DATASETS if args.dataset == "all" else (args.dataset,)
        srcs = [video_dir(preset, n) for n in names]          # a preset of more videos: its <dataset>_<n> folders
        jobs = [(n, src, lifted_dir(preset, src.name, cfg)) for n, src in zip(names, srcs)]
    for _, src, _ in jobs:
        read_manifest(src)                                   # every manifest checked before any output
    print(f"lift: variant {cfg.variant()}, seed {cfg.seed}")
    print(f"{'dataset':<10} {'kept':>9} {'IoU':>6} {'valid':>6} {'2D med':>6} {'2D p90':>6} "
          f"{'3D med':>7} {'3D p90':>7} {'frames/s':>8}   (px, mm; IoU: colour detector vs render)")
    done = []
    for name, src, out in jobs:
        try:
            report = lift_dataset(src, out, cfg, force=args.force, progress=not args.no_progress)
        except Interrupted as exc:
            if done:                                 # the datasets before this one are lifted in full
                raise Interrupted(f"{exc.kept} ({', '.join(done)} lifted)", exc.hint) from None
            raise
        print(format_report(name, report))
        print(f"{'':<10} -> {out} ({report['dropped_count']} dropped)")
        done.append(name)
    return 0
