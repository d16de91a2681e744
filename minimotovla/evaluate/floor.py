"""``python -m minimotovla floor``: is a video-only task a transfer test? Its floor, measured first.

A task that only videos show can test transfer only if the labeled demonstrations alone do not
solve it. ``push_button`` is the warning: pi0 (B), which never saw a press, succeeds on it about as
often as the rows that did, because the press ("hover above, descend") is the start of every pick.
So before a task is used, on validation seeds (``evaluate --split val``; no table is run on them):

- **ceiling**: the scripted robot expert, and for a task of the human video the human
  demonstrator, succeed in at least ``CEILING`` of their runs (the task can be done, the check is fair);
- **floor**: pi0 (B) and the privileged policy, both trained on the labeled demos alone (stage 2 of
  the preset, training seed ``--seed``; ``train/privileged.py``), stay within ``MARGIN`` of the random
  policy. A task that fails it is solved by the labeled repertoire and is redesigned, not reported.

Every task of the table that no labeled demo shows is measured (``--tasks`` to choose); the
controls ``push_button`` and ``red_cube_in_cup`` are expected to fail the floor. The rows' rollouts
go to ``OUT/<row>/`` (summary.json, episodes.csv, a video per task), the table to ``OUT/floor.md``
and every number, with the command, revision, date and seeds, to ``OUT/floor.json``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from ..presets import check_preset
from ..sim import TASKS, tasks_for
from ..utils import BadInput, atomic_write_text, check_int, git_revision, outputs_root, recorded_path
from .policy import PolicySpec

CEILING = 0.95  # the demonstrators' success rate a task needs
MARGIN = 0.10   # how far above random pi0 (B) and the privileged policy may be (success rate)
ROWS = ("expert", "random", "pi0", "privileged")  # the evaluated rows, in table order


def video_only_tasks() -> list[str]:
    """The tasks no labeled demonstration shows, in table order."""
    labeled = set(tasks_for("labeled"))
    return [t for t in TASKS if t not in labeled]


def human_rate(task: str, seeds) -> float | None:
    """The human demonstrator's success rate on ``seeds`` (None: the hand cannot do the task)."""
    from ..sim.human import success_rates, supported_tasks

    if task not in supported_tasks():
        return None
    ok, n, _, _ = success_rates([task], seeds)[task]
    return ok / n


def verdict(rates: dict, human: float | None) -> tuple[bool, str]:
    """(passes, why) for one task's rates ``{row: success}`` and the hand's rate (None: no hand)."""
    why = []
    if rates["expert"] < CEILING:
        why.append(f"the expert succeeds in {100 * rates['expert']:.0f} % only")
    if human is not None and human < CEILING:
        why.append(f"the hand succeeds in {100 * human:.0f} % only")
    for row in ("pi0", "privileged"):
        if rates[row] - rates["random"] > MARGIN:
            why.append(f"{row} is {100 * (rates[row] - rates['random']):.0f} points above random")
    return not why, "; ".join(why) or "discriminates"


def policies(preset: str, seed: int, root=None, progress: bool = True) -> dict:
    """row -> PolicySpec; pi0 (B) and the privileged policy trained here if they are not yet."""
    from ..presets import pick
    from ..train.stage2 import stage2_settings
    from .experiment import EXPERIMENT, ensure_privileged, ensure_stage

    procs = pick(EXPERIMENT, preset).procs
    pi0 = ensure_stage(2, preset, "pi0", seed, root, progress, boxes=stage2_settings(preset).boxes, procs=procs)
    privileged = ensure_privileged(preset, seed, root)
    return {"expert": PolicySpec("expert"), "random": PolicySpec("random"),
            "pi0": PolicySpec("checkpoint", str(pi0)), "privileged": PolicySpec("checkpoint", str(privileged))}


def run_floor(preset: str, tasks, episodes: int, seed: int, out: Path, workers: int = 2, root=None,
              progress: bool = True, specs: dict | None = None) -> dict:
    """Evaluate the four rows on ``tasks`` (validation seeds), the hand's rate, the verdicts; the report dict."""
    from .runner import evaluate
    from .seeds import task_seeds

    t0 = time.perf_counter()
    specs = specs or policies(preset, seed, root, progress)
    rows = {}
    for row in ROWS:
        s = evaluate(specs[row], list(tasks), episodes, workers, "val", record_videos=1, out_dir=out / row,
                     progress=progress)
        atomic_write_text(out / row / "summary.json", json.dumps(s, indent=1))
        rows[row] = {t: s["tasks"][t] for t in tasks}
    table = {}
    for t in tasks:
        rates = {row: rows[row][t]["success"] for row in ROWS}
        human = human_rate(t, task_seeds(t, episodes, "val")) if "human" in TASKS[t].datasets else None
        ok, why = verdict(rates, human)
        table[t] = {"shown_in": list(TASKS[t].datasets), "human": human, "passes": ok, "why": why,
                    **{row: {k: rows[row][t][k] for k in ("n", "successes", "success", "se")} for row in ROWS}}
    return {"preset": preset, "training_seed": seed, "episodes": episodes, "split": "val",
            "seeds": {t: [task_seeds(t, episodes, "val")[0], task_seeds(t, episodes, "val")[-1]] for t in tasks},
            "rule": {"ceiling": CEILING, "margin": MARGIN}, "checkpoints": {r: recorded_path(specs[r].path)
                                                                          for r in ("pi0", "privileged")
                                                                          if getattr(specs[r], "path", None)},
            "tasks": table, "git_revision": git_revision(), "date": time.strftime("%Y-%m-%d"),
            "seconds": round(time.perf_counter() - t0, 1)}


def markdown(rep: dict) -> str:
    """The floor table: per task, each row's success ± s.e., the hand's rate, the verdict."""
    lines = [f"# The floor of the video-only tasks ({rep['preset']} preset, training seed {rep['training_seed']}, "
             f"{rep['episodes']} validation episodes per task)", "",
             f"A task discriminates when the expert (and the hand, for human video) succeed in >= "
             f"{100 * rep['rule']['ceiling']:.0f} % and pi0 (B) and the privileged policy stay within "
             f"{100 * rep['rule']['margin']:.0f} points of random (`evaluate/floor.py`).", "",
             "| task | shown in | expert | hand | random | pi0 (B) | privileged | verdict |", "|---|---|---|---|---|---|---|---|"]
    for t, r in rep["tasks"].items():
        cell = {row: f"{100 * r[row]['success']:.0f} ± {100 * r[row]['se']:.0f}" for row in ROWS}
        hand = "-" if r["human"] is None else f"{100 * r['human']:.0f}"
        lines.append(f"| `{t}` | {', '.join(r['shown_in']) or 'none'} | {cell['expert']} | {hand} | {cell['random']} | "
                     f"{cell['pi0']} | {cell['privileged']} | {r['why']} |")
    lines += ["", f"Revision {rep['git_revision']}, {rep['date']}; {rep['seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


def add_arguments(p) -> None:
    p.add_argument("--preset", default="frozen", help="the preset whose pi0 (B) is measured (default: frozen)")
    p.add_argument("--tasks", default=None, help="comma-separated tasks (default: every task no labeled demo shows)")
    p.add_argument("--episodes", type=int, default=50, help="validation episodes per task (default: 50)")
    p.add_argument("--seed", type=int, default=0, help="training seed of pi0 (B) and the privileged policy")
    p.add_argument("--workers", type=int, default=2, help="rollout worker processes")
    p.add_argument("--out", default=None, help="report folder (default: outputs/floor/<preset>)")
    p.add_argument("--no-progress", action="store_true")


def main(args) -> int:
    preset = check_preset(args.preset)
    tasks = video_only_tasks() if args.tasks is None else [t.strip() for t in args.tasks.split(",")]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks or len(set(tasks)) != len(tasks):
        raise BadInput(f"--tasks must be distinct task names among {', '.join(TASKS)}, got {args.tasks!r}")
    episodes = check_int("--episodes", args.episodes, 1, 10_000)
    workers = check_int("--workers", args.workers, 1, 64)
    out = Path(args.out) if args.out else outputs_root() / "floor" / preset
    from ..paths import check_no_links_out

    check_no_links_out(out, "--out")
    rep = run_floor(preset, tasks, episodes, check_int("--seed", args.seed, 0, 2**31 - 1), out, workers,
                    progress=not args.no_progress)
    rep["command"] = (f"python -m minimotovla floor --preset {preset} --episodes {episodes} --seed {args.seed} "
                      f"--workers {workers}" + (f" --tasks {','.join(tasks)}" if args.tasks else "")
                      + f" --out {recorded_path(out)}")
    atomic_write_text(out / "floor.json", json.dumps(rep, indent=1))
    atomic_write_text(out / "floor.md", markdown(rep))
    print(markdown(rep), end="")
    print(f"written: {recorded_path(out / 'floor.md')}, floor.json")
    return 0
