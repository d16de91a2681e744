"""Summaries of a set of rollouts: rates per task, means over task groups, the printed table.

Per task: the success rate p over n episodes with its standard error
``sqrt(p (1 - p) / n)``, the rate of each partial flag (``metrics.py``) and how
many episodes ended for each reason. Means are taken over tasks (each task
counts once, as in the paper's tables), separately for the in-domain tasks
(those with robot demonstrations: ``sim.tasks_for("labeled")``) and the tasks
outside the robot's action data (``OUT_OF_DOMAIN``: demonstrated only in
unlabeled robot video, only by the human hand, or not at all). The standard
error of a mean of m tasks is ``sqrt(sum se_i^2) / m``.
"""
from __future__ import annotations

import math

from ..sim import TASKS, tasks_for
from .metrics import FLAGS

IN_DOMAIN = tuple(tasks_for("labeled"))  # tasks the robot was shown with actions
OUT_OF_DOMAIN = tuple(t for t in TASKS if t not in IN_DOMAIN)  # the tasks no labeled demo shows
COLUMNS = ("success", "reached", "touched", "grasped", "moved_right", "moved_wrong")


def task_summary(rows: list) -> dict:
    """Rates of one task's episode rows (``EpisodeResult.outcome()`` dicts)."""
    n = len(rows)
    p = sum(r["success"] for r in rows) / n
    out = {"n": n, "successes": sum(r["success"] for r in rows), "success": p, "se": math.sqrt(p * (1 - p) / n)}
    out.update({k: sum(r[k] for r in rows) / n for k in FLAGS})
    reasons = {}
    for r in rows:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    out["reasons"] = dict(sorted(reasons.items()))
    return out


def group_mean(per_task: dict, names) -> dict | None:
    """Mean over the tasks ``names`` that were evaluated (None if none was)."""
    names = [t for t in names if t in per_task]
    if not names:
        return None
    m = len(names)
    out = {"tasks": names, "n": sum(per_task[t]["n"] for t in names)}
    out.update({k: sum(per_task[t][k] for t in names) / m for k in COLUMNS})
    out["se"] = math.sqrt(sum(per_task[t]["se"] ** 2 for t in names)) / m
    return out


def summarise(rows: list) -> dict:
    """``{"tasks": {task: task_summary}, "means": {"in_domain", "out_of_domain", "all"}}``."""
    by_task = {}
    for r in rows:
        by_task.setdefault(r["task"], []).append(r)
    per_task = {t: task_summary(by_task[t]) for t in TASKS if t in by_task}
    means = {"in_domain": group_mean(per_task, IN_DOMAIN), "out_of_domain": group_mean(per_task, OUT_OF_DOMAIN),
             "all": group_mean(per_task, list(per_task))}
    return {"tasks": per_task, "means": {k: v for k, v in means.items() if v is not None}}


def _row(label: str, s: dict) -> str:
    pct = lambda x: f"{100 * x:5.1f}%"
    return (f"{label:24s} {100 * s['success']:5.1f} ± {100 * s['se']:4.1f}%  " + "  ".join(
        f"{pct(s[k]):>{max(6, len(k))}}" for k in FLAGS) + f"  {s['n']:5d}")


def format_table(summary: dict, title: str = "") -> str:
    """The table the command prints: one row per task, then the group means."""
    head = f"{'task':24s} {'success ± s.e.':15s}  " + "  ".join(f"{k.replace('_', ' '):>{max(6, len(k))}}"
                                                            for k in FLAGS) + f"  {'n':>5s}"
    lines = ([title, ""] if title else []) + [head, "-" * len(head)]
    lines += [_row(t, s) for t, s in summary["tasks"].items()]
    labels = {"in_domain": "mean: in-domain", "out_of_domain": "mean: out of domain", "all": "mean: all tasks"}
    if summary["means"]:
        lines.append("-" * len(head))
    lines += [_row(labels[k], s) for k, s in summary["means"].items()]
    broken = {}
    for s in summary["tasks"].values():
        for r, c in s["reasons"].items():
            if r not in ("success", "time limit"):
                broken[r] = broken.get(r, 0) + c
    if broken:
        lines += ["", "broken episodes: " + "; ".join(f"{c} x {r}" for r, c in broken.items())]
    return "\n".join(lines)
