"""The experiment's report folder, rebuilt from the runs' ``summary.json`` (and ``episodes.csv``) files alone.

    table.md / table.csv    success per task, rows as the paper's tables (mean +- s.e. over training
                            seeds; a single-seed row: +- the binomial s.e. of its episodes)
    partial.md              reached / grasped / moved the right object, in-domain and out-of-domain means
    bars.png                in-domain and out-of-action-domain mean success per row, error bars
    data_efficiency.png     in-domain success against labeled demonstrations per task (pi0 (B), MotoVLA (R + H))
    loss_curves/            every run's stage-1 and stage-2 loss curves
    contrasts.md            the transfer experiment's primary contrasts with bootstrap intervals, when its rows
                            were run (``evaluate/contrasts.py``)
    results.json            every number above, with the command, seeds, revision and date
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np

from ..datasets import schema as sc
from ..sim import TASKS
from ..utils import (
    BadInput,
    atomic_path,
    atomic_write_text,
    cut,
    git_revision,
    read_json,
    resolve_recorded,
)
from .report import IN_DOMAIN, OUT_OF_DOMAIN

REFERENCE_ROWS = {"privileged": "privileged (object poses)", "expert": "scripted expert (ceiling)",
                  "random": "random actions (floor)"}
PAPER = {"pi0": 56.8, "motovla-r": 65.6, "motovla-rh": 68.2, "tracks-2d": 64.2, "points-32": 60.9, "grid": 54.7,
         "cotrain": 47.9, "separate": 46.9}   # the paper's SIMPLER mean success (%) of each row


def _load_runs(out: Path, tag: str = "") -> dict:
    """{row: {"main": [summary per seed], fraction: [...]}} from runs/<row>/seed<k>[_labeled<f>][<tag>]/summary.json
    (only the runs of this setting, :func:`run_tag`; reference rows have none)."""
    rows = {}
    for f in sorted((out / "runs").glob("*/seed*/summary.json")):
        ref = f.parent.parent.name in REFERENCE_ROWS
        m = re.fullmatch(r"seed\d+(_labeled[0-9.e-]+)?(.*)", f.parent.name)
        if not ref and (m is None or m.group(2) != tag):
            continue
        s = read_summary(f)
        key = "main" if "_labeled" not in f.parent.name else float(f.parent.name.split("_labeled")[1].split("_")[0])
        rows.setdefault(f.parent.parent.name, {}).setdefault(key, []).append(s)
    return rows


CELL = sc.number(0, 1, allow_nan=True)           # a success rate or its s.e. (NaN: a group without episodes)
# a run's summary.json (evaluate/files.py): the fields the report reads, their types and ranges
SUMMARY_SCHEMA = {"tasks": sc.obj, "means": sc.obj, "seed": sc.integer(0, 2**63 - 1), "date": sc.text(),
                  "git_revision": sc.text(), "seeds": sc.obj, "labeled_per_task": sc.optional(sc.number(0)),
                  "checkpoint": sc.optional(sc.text())}
CELL_SCHEMA = {"success": CELL, "se": CELL, "n": sc.integer(0, 10**9), "successes": sc.integer(0, 10**9)}


def read_summary(path) -> dict:
    """A run's ``summary.json``, checked: a JSON object whose fields fit :data:`SUMMARY_SCHEMA`, each task and
    group a cell of :data:`CELL_SCHEMA`, and a ``checkpoint`` recorded as ``utils.recorded_path`` records one."""
    s = read_json(path, BadInput, "run summary", dict, allow_nan=True)
    where = f"run summary {path}"
    sc.check_fields(s, SUMMARY_SCHEMA, BadInput, where, ("tasks", "means"))
    for part in ("tasks", "means"):
        for key, cell in s[part].items():
            sc.check_fields(cell, CELL_SCHEMA, BadInput, f"{where}: {part}.{key}", ("success",))
    ck = s.get("checkpoint")
    if ck and (not ck.endswith(".pt") or not Path(ck).is_absolute() and ".." in Path(ck).parts):
        raise BadInput(f"{where}: field 'checkpoint' {cut(ck)} is not a checkpoint the project records (a .pt path, "
                       "relative to the home or the checkout without '..', or absolute)")
    return s


def _cell(summaries: list, get, se_one=None) -> tuple[float, float, int]:
    """(mean, s.e., n) of a figure over seeds; one seed: ``se_one(summary)``, the run's own s.e."""
    v = np.array([get(s) for s in summaries], float)
    if len(v) == 1:
        return float(v[0]), float(se_one(summaries[0])) if se_one else float("nan"), 1
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(len(v))), len(v)


def _binomial_se(p: float, n: int) -> float:
    return math.sqrt(max(p * (1 - p), 0.0) / max(n, 1))


def table_rows(runs: dict, variants) -> list[dict]:
    from ..train.variants import VARIANTS

    order = [v for v in variants if v in runs] + [r for r in REFERENCE_ROWS if r in runs]
    out = []
    for name in order:
        ss = runs[name].get("main", [])
        if not ss:
            continue
        row = {"key": name, "row": VARIANTS[name].display if name in VARIANTS else REFERENCE_ROWS[name],
               "seeds": sorted(int(s.get("seed", 0)) for s in ss), "paper": PAPER.get(name)}
        for t in (t for t in TASKS if all(t in s["tasks"] for s in ss)):  # a task added later: not in old runs
            row[t] = _cell(ss, lambda s, t=t: s["tasks"][t]["success"], lambda s, t=t: s["tasks"][t]["se"])
        for g, key in (("in_domain", "in-domain avg"), ("out_of_domain", "out-of-domain avg")):
            row[key] = _cell(ss, lambda s, g=g: s["means"][g]["success"], lambda s, g=g: s["means"][g]["se"])
            for m in ("reached", "grasped", "moved_right"):
                row[f"{key} {m}"] = _cell(ss, lambda s, g=g, m=m: s["means"][g][m],
                                          lambda s, g=g, m=m: _binomial_se(s["means"][g][m], s["means"][g]["n"]))
        out.append(row)
    return out


COLS = [*IN_DOMAIN, "in-domain avg", *OUT_OF_DOMAIN, "out-of-domain avg"]


def columns(rows: list) -> list[str]:
    """The columns of :data:`COLS` every row has (runs evaluated before a task was added lack it)."""
    return [c for c in COLS if all(c in r for r in rows)]


def _fmt(c) -> str:
    return f"{100 * c[0]:.1f} ± {100 * c[1]:.1f}"


BOXES_NOTE = "trained rows: stage 2 with stage 0's boxes in the state (--boxes, an extension, not the paper)"


def markdown(rows: list, episodes: int, note: str = "") -> str:
    cols = columns(rows)
    head = "| row | " + " | ".join(c.replace("_", " ") for c in cols) + " | paper (SIMPLER avg) | seeds |"
    lines = [f"Success (%), mean ± s.e. over training seeds ({episodes} episodes per task and seed)"
             + (f"; {note}." if note else "."), "",
             head, "|" + "---|" * (len(cols) + 3)]
    for r in rows:
        paper = f"{r['paper']:.1f}" if r["paper"] is not None else ""
        lines.append(f"| {r['row']} | " + " | ".join(_fmt(r[c]) for c in cols) + f" | {paper} | "
                     f"{','.join(map(str, r['seeds']))} |")
    return "\n".join(lines) + "\n"


def partial_markdown(rows: list) -> str:
    cols = [f"{g} {m}" for g in ("in-domain avg", "out-of-domain avg") for m in ("reached", "grasped", "moved_right")]
    lines = ["Partial metrics (%), mean ± s.e. over training seeds.", "",
             "| row | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    lines += [f"| {r['row']} | " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_csv(rows: list, path: Path) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = columns(rows)
    w.writerow(["row", "seeds", *[f"{c} {k}" for c in cols for k in ("mean", "se")], "paper_simpler_avg"])
    for r in rows:
        w.writerow([r["row"], " ".join(map(str, r["seeds"])), *[f"{x:.4f}" for c in cols for x in r[c][:2]],
                    r["paper"] if r["paper"] is not None else ""])
    atomic_write_text(path, buf.getvalue())


def _figure(size):
    from matplotlib.figure import Figure  # no pyplot: a notebook's backend stays as it is

    fig = Figure(figsize=size, dpi=100)
    return fig, fig.subplots()


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def bar_chart(rows: list, path: Path, note: str = "") -> None:
    x = np.arange(len(rows))
    fig, ax = _figure((max(6, 0.9 * len(rows) + 2), 4))
    for k, (key, colour) in enumerate((("in-domain avg", "C0"), ("out-of-domain avg", "C1"))):
        m = [100 * r[key][0] for r in rows]
        e = [100 * r[key][1] for r in rows]
        bars = ax.bar(x + (k - 0.5) * 0.38, m, 0.38, yerr=e, capsize=3, color=colour, label=key.replace("avg", "mean"))
        ax.bar_label(bars, labels=[f"{v:.0f}" for v in m], fontsize=7, padding=2)   # a 0 % bar is visible as "0"
    ax.set_xticks(x, [r["row"] for r in rows], rotation=30, ha="right", fontsize=8)
    ax.set(ylabel="success (%)", ylim=(0, 110),
           title="closed-loop success, % (trained rows: mean ± s.e. over seeds)" + (f"\n{note}" if note else ""))
    ax.legend(fontsize=8)
    _save(fig, path)


def efficiency_plot(runs: dict, path: Path, demos_per_task: float) -> dict:
    from ..datasets.stage2 import kept_episodes
    from ..train.variants import VARIANTS

    points = {}
    fig, ax = _figure((5, 3.5))
    for name in ("pi0", "motovla-rh"):
        if name not in runs:
            continue
        fr = sorted(k for k in runs[name] if k != "main") + (["main"] if "main" in runs[name] else [])
        xs = [kept_episodes(round(demos_per_task), 1.0 if f == "main" else f) for f in fr]   # as stage 2 kept
        cells = [_cell(runs[name][f], lambda s: s["means"]["in_domain"]["success"],
                       lambda s: s["means"]["in_domain"]["se"]) for f in fr]
        points[name] = [{"demos_per_task": x, "mean": c[0], "se": c[1], "seeds": c[2]} for x, c in zip(xs, cells)]
        line = ax.errorbar(xs, [100 * c[0] for c in cells], [100 * c[1] for c in cells], marker="o", capsize=3,
                           label=VARIANTS[name].display)
        for x, c in zip(xs, cells):                                   # how many training seeds each point holds
            ax.annotate(f"{c[2]} seed{'s' * (c[2] != 1)}", (x, 100 * c[0]), textcoords="offset points",
                        xytext=(6, -12 if name == "motovla-rh" else 6), fontsize=7, color=line[0].get_color())
    ax.set(xlabel="labeled demonstrations per in-domain task (training split)", ylabel="in-domain success (%)",
           ylim=(0, 100))
    ax.set_title("data efficiency\n(bars: s.e. over seeds; of one seed, over its episodes)", fontsize=9)
    ax.margins(x=0.15)                                                # room for the seed labels
    ax.legend(fontsize=8)
    _save(fig, path)
    return points


def copy_loss_curves(rows: list, preset: str, out: Path, boxes: bool = False) -> None:
    """Every row's loss curves (stages 1 and 2, in the run folder ``experiment.ensure_stage`` trains) into
    ``out/loss_curves``."""
    from ..train.stage2 import stage2_path, stage2_settings

    dest = out / "loss_curves"
    dest.mkdir(exist_ok=True)
    st = stage2_settings(preset, boxes=bool(boxes))
    for r in rows:
        for seed in r["seeds"]:
            for png in sorted(stage2_path(preset, r["key"], seed, st).parent.glob("stage*_loss.png")):
                shutil.copyfile(png, dest / f"{r['key']}_seed{seed}_{png.name}")


def write_report(out: Path, cfg, preset: str) -> Path:
    runs = _load_runs(out, run_tag(cfg))
    rows = table_rows(runs, cfg.variants)
    note = BOXES_NOTE if getattr(cfg, "boxes", False) else ""
    atomic_write_text(out / "table.md", markdown(rows, cfg.episodes, note))
    atomic_write_text(out / "partial.md", partial_markdown(rows))
    write_csv(rows, out / "table.csv")
    if rows:
        bar_chart(rows, out / "bars.png", "trained rows with stage 0's boxes (--boxes)" if note else "")
    eff = efficiency_plot(runs, out / "data_efficiency.png", _demos_per_task(runs)) if cfg.fractions else {}
    copy_loss_curves([r for r in rows if r["key"] not in REFERENCE_ROWS], preset, out, getattr(cfg, "boxes", False))
    results = {"preset": preset, "config": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(cfg).items()},
               "rows": rows, "data_efficiency": eff, "git_revision": git_revision(),
               "date": time.strftime("%Y-%m-%d"),
               "command": "python -m minimotovla experiment --preset " + preset + (" --boxes" if note else "")}
    primary = write_contrasts(out, cfg, {r["key"]: r["row"] for r in rows})
    if primary:
        results["contrasts"] = primary
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))
    return out


def write_contrasts(out: Path, cfg, names: dict) -> dict | None:
    """``contrasts.md`` (``evaluate/contrasts.py``) when the rows of a primary contrast were run; the numbers."""
    from .contrasts import PRIMARY, contrasts, markdown

    wanted = [r for r in cfg.variants if any(r == c.row or r in c.against for c in PRIMARY)]
    runs = {r: {s: f for s in cfg.seeds if (f := out / "runs" / r / f"seed{s}{run_tag(cfg)}").joinpath(
        "episodes.csv").is_file()} for r in wanted}
    runs = {r: by_seed for r, by_seed in runs.items() if by_seed}
    if not any(c.row in runs and all(a in runs for a in c.against) for c in PRIMARY):
        return None
    result = contrasts(runs)
    atomic_write_text(out / "contrasts.md", "# Primary contrasts\n\n" + markdown(result, names))
    return result


def run_tag(cfg) -> str:
    """The run-folder suffix of a setting ("" for the preset's steps and the paper's stage 2): the steps,
    then ``_boxes`` (stage 0's boxes in the state, ``train/grounding.py``)."""
    steps = "" if cfg.steps1 is None and cfg.steps2 is None else f"_steps{cfg.steps1 or 'preset'}-{cfg.steps2 or 'preset'}"
    return steps + ("_boxes" if getattr(cfg, "boxes", False) else "")


def labeled_per_task(run: dict) -> float:
    """Labeled *training* episodes per in-domain task a stage-2 run's data held (``run``: its loaded
    checkpoint, ``train/runs.load_run``), before ``--fractions`` kept part of them (validation left out)."""
    d = run["data"]["labeled"]
    return (d["episodes"] - len(d["val_seeds"])) / len(IN_DOMAIN)


def _demos_per_task(runs: dict) -> float:
    """Labeled training episodes per in-domain task of the main runs: from their summaries (the experiment
    writes ``labeled_per_task`` there), else from a stage-2 checkpoint that is still there; a report rebuilt
    from committed summaries needs no checkpoint."""
    mains = [s for name in ("motovla-rh", "pi0") for s in runs.get(name, {}).get("main", [])]
    for s in mains:
        if s.get("labeled_per_task"):
            return float(s["labeled_per_task"])
    for s in mains:
        if s.get("checkpoint") and resolve_recorded(s["checkpoint"]).is_file():
            from ..train.runs import load_run

            return labeled_per_task(load_run(resolve_recorded(s["checkpoint"])))
    if mains:
        raise BadInput("the data-efficiency plot needs the labeled demos per task of the main runs: their summaries "
                       "have no labeled_per_task and their checkpoints are gone")
    return 1.0
