"""The transfer experiment's primary contrasts, with bootstrap intervals (docs/experiments.md).

Every run of the experiment (one trained row, one training seed) wrote one line per episode
(``episodes.csv``: task, scene seed, success). For row r they make a 0/1 array

    X_r[s, t, k]      s: training seed, t: task, k: scene (the same scene seeds in every row)

and the row's success on a group G of tasks is the mean of X_r over s, t in G and k.

**The interval** is a bootstrap over what was drawn at random: the training seeds and the scenes. Each of
``draws`` resamples draws seeds s* (with replacement) and, per task, scenes k* (with replacement), *the same
draws for every row*: seed k of every row trained on the same demo subset (``fresh_subset``) and scene k is the
same table for every row, so a difference of two rows is computed on paired samples. The 95 % interval of a
mean or a difference is the 2.5th and 97.5th percentile of its ``draws`` values.

**The seed spread against the binomial one**: the standard deviation over training seeds of one seed's success
on a task, beside sqrt(p (1 - p) / n), what coin-flipping with the row's mean p on n episodes alone gives. A ratio
well above 1 says training seeds differ in more than the scenes they were evaluated on.

A primary contrast answers *yes* only if every difference it names is above zero with its interval.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..sim import TASKS
from ..sim.tasks import NEW_MOTIONS, tasks_for
from ..utils import BadInput, cut

# the new motions a human video alone shows, and those an unlabeled robot video alone shows
HUMAN_ONLY = tuple(t for t in NEW_MOTIONS if t in tasks_for("human") and t not in tasks_for("unlabeled"))
ROBOT_ONLY = tuple(t for t in NEW_MOTIONS if t in tasks_for("unlabeled") and t not in tasks_for("human"))
CONTROL_TASKS = ("knock_over_can", "push_button", "red_cube_in_cup")   # in the table, labelled, not contrasts


@dataclass(frozen=True)
class Contrast:
    name: str          # what it asks
    tasks: tuple       # the task group whose mean success is compared
    row: str           # the row that saw the tasks' videos (train/variants.py name)
    against: tuple     # the rows it must beat: the one without stage 1 and the one without those videos


PRIMARY = (Contrast("human-video transfer", HUMAN_ONLY, "motovla-rh", ("pi0", "motovla-rh-lto")),
           Contrast("robot-video transfer, MotoVLA (R)", ROBOT_ONLY, "motovla-r", ("pi0", "motovla-rh-lto")),
           Contrast("robot-video transfer, MotoVLA (R + H)", ROBOT_ONLY, "motovla-rh", ("pi0", "motovla-rh-lto")))


def read_episodes(path: Path) -> dict:
    """``{(task, scene seed): success}`` of one run's ``episodes.csv``; a file that is not one, one clear error."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise BadInput(f"cannot read episodes {path}: {cut(exc)}") from None
    out = {}
    for i, r in enumerate(rows):
        task, seed, ok = r.get("task"), r.get("seed"), r.get("success")
        if task not in TASKS or ok not in ("True", "False") or not (seed or "").isdigit():
            raise BadInput(f"{path}: line {i + 2} is not an episode (task, seed, success True/False)")
        out[(task, int(seed))] = ok == "True"
    return out


def row_array(folders: list, tasks: tuple) -> tuple[np.ndarray, list]:
    """X (S, T, K) of one row from its runs' folders (one per training seed), and the scene seeds per task;
    every run must hold the same scenes of every task."""
    eps = [read_episodes(Path(f) / "episodes.csv") for f in folders]
    scenes = [sorted(seed for task, seed in eps[0] if task == t) for t in tasks]
    if any(not s for s in scenes):
        raise BadInput(f"{folders[0]}: no episodes of {tasks[[not s for s in scenes].index(True)]}")
    k = min(len(s) for s in scenes)
    scenes = [s[:k] for s in scenes]
    try:
        x = np.array([[[e[(t, seed)] for seed in s] for t, s in zip(tasks, scenes)] for e in eps], dtype=np.float64)
    except KeyError as exc:
        raise BadInput(f"the runs of {Path(folders[0]).parent.name} were not evaluated on the same scenes: "
                       f"{exc.args[0]} missing") from None
    return x, scenes                                                    # (S, T, K)


def bootstrap_means(arrays: dict, draws: int = 2000, seed: int = 0) -> dict:
    """Each row's per-task mean success under ``draws`` paired resamples of seeds and scenes: row -> (draws, T)."""
    rng = np.random.default_rng(seed)
    s, t, k = next(iter(arrays.values())).shape
    si = rng.integers(0, s, (draws, s))                                 # (B, S) the same seeds for every row
    ki = rng.integers(0, k, (draws, t, k))                              # (B, T, K) the same scenes for every row
    tt = np.arange(t)[None, None, :, None]
    return {row: x[si[:, :, None, None], tt, ki[:, None]].mean(axis=(1, 3)) for row, x in arrays.items()}


def interval(values: np.ndarray) -> list:
    """The 95 % percentile interval of bootstrap ``values``."""
    return [float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))]


def seed_spread(x: np.ndarray) -> tuple[float, float]:
    """(sd over training seeds of a seed's success, the binomial sd of one seed's n episodes) of one task."""
    per_seed = x.mean(axis=1)                                           # (S,)
    p, n = float(x.mean()), x.shape[1]
    return float(per_seed.std(ddof=1)) if len(per_seed) > 1 else float("nan"), float(np.sqrt(p * (1 - p) / n))


def contrasts(runs: dict, tasks: tuple = tuple(TASKS), draws: int = 2000, seed: int = 0) -> dict:
    """Rows, per-task cells and :data:`PRIMARY` differences from ``runs``: row -> the run folders of its training
    seeds (the same seeds in every row; only seeds every row has are used). Every number a fraction."""
    common = sorted(set.intersection(*(set(f) for f in runs.values())))
    if not common:
        raise BadInput("the rows share no training seed: no paired contrast")
    arrays, scenes = {}, None
    for row, by_seed in runs.items():
        arrays[row], sc = row_array([by_seed[s] for s in common], tasks)
        if scenes is not None and sc != scenes:
            raise BadInput(f"row {row} was evaluated on other scenes than the others")
        scenes = sc
    boot = bootstrap_means(arrays, draws, seed)
    cells = {row: {t: {"mean": float(x[:, i].mean()), "ci": interval(boot[row][:, i]),
                       "seed_sd": seed_spread(x[:, i])[0], "binomial_sd": seed_spread(x[:, i])[1]}
                   for i, t in enumerate(tasks)} for row, x in arrays.items()}
    out = []
    for c in PRIMARY:
        if c.row not in arrays or not all(a in arrays for a in c.against):
            continue
        idx = [tasks.index(t) for t in c.tasks]
        mine = boot[c.row][:, idx].mean(axis=1)
        diffs = []
        for a in c.against:
            d = mine - boot[a][:, idx].mean(axis=1)
            diffs.append({"against": a, "diff": float(arrays[c.row][:, idx].mean() - arrays[a][:, idx].mean()),
                          "ci": interval(d)})
        out.append({"name": c.name, "tasks": list(c.tasks), "row": c.row, "mean": float(arrays[c.row][:, idx].mean()),
                    "ci": interval(mine), "differences": diffs, "answer": "yes" if all(d["ci"][0] > 0 for d in diffs)
                    else "no"})
    per_task = {t: {c.row: {a: {"diff": cells[c.row][t]["mean"] - cells[a][t]["mean"],
                                "ci": interval(boot[c.row][:, i] - boot[a][:, i])} for a in c.against}
                    for c in PRIMARY if c.row in arrays and all(a in arrays for a in c.against)}
                for i, t in enumerate(tasks) if t in NEW_MOTIONS + CONTROL_TASKS}
    return {"seeds": common, "episodes_per_task": len(scenes[0]), "draws": draws, "cells": cells, "primary": out,
            "per_task": per_task}


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}" if x < 0 else f"{100 * x:.1f}"


def markdown(result: dict, names: dict) -> str:
    """The primary contrasts and the per-task differences as a page; ``names``: row -> display name."""
    lines = [f"Training seeds {', '.join(map(str, result['seeds']))}; {result['episodes_per_task']} episodes per task "
             f"and seed; 95 % bootstrap intervals over seeds and scenes, paired across rows ({result['draws']} draws).",
             "", "| contrast | tasks | row | success | minus | difference | answer |", "|---|---|---|---|---|---|---|"]
    for c in result["primary"]:
        for i, d in enumerate(c["differences"]):
            head = (f"{c['name']} | {', '.join(c['tasks'])} | {names.get(c['row'], c['row'])} | "
                    f"{_pct(c['mean'])} [{_pct(c['ci'][0])}, {_pct(c['ci'][1])}]") if i == 0 else " | | |"
            lines.append(f"| {head} | {names.get(d['against'], d['against'])} | {_pct(d['diff'])} "
                         f"[{_pct(d['ci'][0])}, {_pct(d['ci'][1])}] | {c['answer'] if i == 0 else ''} |")
    lines += ["", "Per task (percentage points, the same intervals):", "", "| task | row | minus | difference |",
              "|---|---|---|---|"]
    for t, rows in result["per_task"].items():
        for row, against in rows.items():
            for a, d in against.items():
                lines.append(f"| `{t}` | {names.get(row, row)} | {names.get(a, a)} | {_pct(d['diff'])} "
                             f"[{_pct(d['ci'][0])}, {_pct(d['ci'][1])}] |")
    lines += ["", "Seed spread against the binomial one (sd of one seed's success over seeds / sd of coin-flipping "
              "on its episodes), per task:", "", "| row | " + " | ".join(f"`{t}`" for t in next(iter(
                  result["cells"].values()))) + " |", "|---|" + "---|" * len(next(iter(result["cells"].values())))]
    for row, cells in result["cells"].items():
        lines.append(f"| {names.get(row, row)} | " + " | ".join(
            "-" if not c["binomial_sd"] or c["seed_sd"] != c["seed_sd"] else f"{c['seed_sd'] / c['binomial_sd']:.1f}"
            for c in cells.values()) + " |")
    return "\n".join(lines) + "\n"
