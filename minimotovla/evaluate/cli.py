"""``python -m minimotovla evaluate POLICY``: closed-loop success per task, with videos.

    python -m minimotovla evaluate expert --episodes 24            # the oracle: checks the harness
    python -m minimotovla evaluate random --tasks push_button,knock_over_can
    python -m minimotovla evaluate outputs/checkpoints/classroom/stage2.pt --workers 2 --worlds 8

POLICY is ``expert``, ``random`` or a checkpoint path (``PolicySpec.parse``).
Every setting is checked before any rollout; the policy is built once here,
so a missing, corrupt or non-action checkpoint is one ``error:`` line. The
table and the files are described in ``report.py`` and ``files.py``; the
default output folder is ``outputs_root()/evaluate/<policy name>``.
"""
from __future__ import annotations

from pathlib import Path

from ..sim import TASKS
from ..utils import BadInput, check_int, check_writable_dir, get_device, outputs_root
from .files import ROLLOUTS, slug
from .policy import PolicySpec
from .report import format_table
from .runner import DEFAULT_WORLDS, MAX_WORKERS, MAX_WORLDS, prepare, run_plan
from .seeds import MAX_EPISODES, SPLITS

DEFAULT_EPISODES = 24  # per task, as the paper's SIMPLER evaluation
DEFAULT_WORKERS = 2  # worker processes
DEFAULT_VIDEOS = 2  # recorded episodes (video + 3D viewer files) per task


def add_arguments(parser) -> None:
    parser.add_argument("policy", metavar="POLICY", help="expert, random, or a trained policy checkpoint (.pt)")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task names (default: all)")
    parser.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per task")
    parser.add_argument("--workers", type=int, default=DEFAULT_WORKERS, help="worker processes (1: in this process)")
    parser.add_argument("--worlds", type=int, default=DEFAULT_WORLDS,
                        help="worlds each worker steps side by side, one policy call per decision for all of them")
    parser.add_argument("--split", choices=list(SPLITS), default="eval",
                        help="eval: the reported seeds; val: seeds for choosing settings")
    parser.add_argument("--seed-start", type=int, default=None, help="first seed (default: the split's first)")
    parser.add_argument("--videos", type=int, default=DEFAULT_VIDEOS, help="recorded episodes per task (0: none)")
    parser.add_argument("--out", default=None, help="output folder (default: outputs/evaluate/<policy name>)")
    parser.add_argument("--device", default="cpu", help="checkpoint policies: cpu, cuda, cuda:N, mps or auto")
    parser.add_argument("--act", choices=["sample", "expected"], default="sample",
                        help="checkpoint policies: execute a sampled chunk (pi0) or the model's expected chunk")
    parser.add_argument("--position-noise", type=float, default=None, metavar="MM",
                        help="privileged policies: a perception error of MM millimetres (x, y std, per episode)")
    parser.add_argument("--boxes-from", choices=["detector", "simulator"], default="detector",
                        help="policies trained with boxes: detect them (default) or read the true centres from the "
                             "simulator (a diagnostic: the ceiling with perfect boxes)")
    parser.add_argument("--instructions", choices=["exact", "train", "heldout"], default="exact",
                        help="the episodes' instructions: the task table's (default), or a paraphrase per episode "
                             "from stage 0's training templates or the held-out ones (train/paraphrase.py)")
    parser.add_argument("--grounding", choices=["table", "words"], default="table",
                        help="a boxes policy: which objects to detect, the task table's for the exact instruction "
                             "(default) or what its detector reads from the words (train/grounding.py: ground_names)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_args(args):
    """Every setting, before any work: ``(plan, out folder)``."""
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASKS]
    if not tasks or unknown:
        raise BadInput(f"--tasks: unknown task {unknown[0] if unknown else args.tasks!r}; known tasks: {', '.join(TASKS)}")
    check_int("--episodes", args.episodes, 1, MAX_EPISODES)
    check_int("--workers", args.workers, 1, MAX_WORKERS)
    check_int("--worlds", args.worlds, 1, MAX_WORLDS)
    check_int("--videos", args.videos, 0, MAX_EPISODES)
    if args.out is not None:
        check_writable_dir(args.out, "--out")
    spec = PolicySpec.parse(args.policy)
    if spec.kind == "checkpoint":
        options = {"device": str(get_device(args.device))}
        options.update({} if args.act == "sample" else {"act": args.act})
        options.update({} if args.position_noise is None else {"noise_mm": args.position_noise})
        options.update({} if args.boxes_from == "detector" else {"boxes_from": args.boxes_from})
        options.update({} if args.grounding == "table" else {"grounding_from": args.grounding})
        spec = PolicySpec.parse(args.policy, options)
    elif args.position_noise is not None:
        raise BadInput("--position-noise applies to a privileged checkpoint only")
    elif args.boxes_from != "detector" or args.grounding != "table":
        raise BadInput("--boxes-from and --grounding apply to a checkpoint trained with boxes only")
    plan = prepare(spec, tasks, args.episodes, args.split, args.seed_start, phrasing=args.instructions)
    out = Path(args.out) if args.out is not None else outputs_root() / "evaluate" / slug(plan.policy.name)
    return plan, check_writable_dir(out, "--out")


def main(args) -> int:
    plan, out = check_args(args)
    summary = run_plan(plan, args.workers, args.videos, out, progress=not args.no_progress, worlds=args.worlds)
    first = min(s for v in summary["seeds"].values() for s in v)
    title = (f"{summary['policy']['name']}: {args.episodes} episodes per task, {args.split} seeds from {first:,} "
             f"({summary['episodes_per_second']:.2f} episodes/s, {args.workers} workers x {args.worlds} worlds)")
    print(format_table(summary, title))
    print()
    if summary.get("video_note"):
        print(f"note: {summary['video_note']}")
    print(f"results: {out}  (episodes.csv, episodes.json, summary.json, videos/)")
    if summary["recorded"]:
        print(f"3D replay: python -m minimotovla view {out / ROLLOUTS}")
    return 0
