"""The main experiment's sections of the results page (``results_page.py``), from the committed files of
``results/experiment/frozen150_boxes/`` only: its ``results.json`` and the runs' ``summary.json`` files.

Sections 1-4 of ``docs/results.md``: the closed-loop table, the contrasts against pi0 (B), the partial
metrics and data efficiency, each a ``*_section`` function returning Markdown; the helpers also serve the
page's summary paragraph and its other sections. Nothing here prints a path found inside a result file,
a current date or an absolute path: the page is a function of the files.

The s.e. of a row's mean over n training seeds is ``s / sqrt(n)``, ``s`` the standard deviation of its
per-seed values (ddof = 1; ``experiment_report._cell``); a one-seed row carries the binomial s.e. of its
episodes. A difference of two trained rows A - B has ``s.e. = sqrt(se_A^2 + se_B^2)`` (the rows' seeds
taken as independent samples), and ``z = (A - B) / s.e.`` says how many s.e. it is.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .experiment_report import REFERENCE_ROWS, _binomial_se, _cell, _load_runs, columns, markdown, run_tag, table_rows
from .metrics import LIFT_HEIGHT, MOVE_DIST, REACH_DIST, TILT_ANY

EXPERIMENT = "experiment/frozen150_boxes"        # the main experiment's folder inside results/
CONTRASTS = (("push_button", "push button (human video only)"),
             ("knock_over_can", "knock over can (unlabeled robot video only)"),
             ("in-domain avg", "in-domain avg"))
BASE = "pi0"                                      # the row every trained row is compared with
FLAG_NAMES = {"reached": "reached", "touched": "touched", "grasped": "grasped", "moved_right": "moved right object",
              "moved_wrong": "moved another object"}

# ------------------------------------------------------------------ reading and formatting
def load_json(results: Path, rel: str) -> dict:
    """``results/rel`` as JSON; a missing file is a FileNotFoundError naming it (one ``error:`` line)."""
    path = results / rel
    if not path.is_file():
        raise FileNotFoundError(f"missing input file {results.name}/{rel}")
    return json.loads(path.read_text())


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def pm(mean: float, se: float) -> str:
    """A rate as "mean ± s.e." in %, one decimal."""
    return f"{100 * mean:.1f} ± {100 * se:.1f}"


def day(stamp: str) -> str:
    return str(stamp)[:10]


def span(values) -> str:
    """"a" or "a to b" over sorted distinct values."""
    v = sorted(set(values))
    return v[0] if len(v) == 1 else f"{v[0]} to {v[-1]}"


def seed_ranges(seeds: dict) -> str:
    """The evaluation seeds of a summary (task -> list), as the rule they follow."""
    starts, n = [v[0] for v in seeds.values()], {len(v) for v in seeds.values()}
    stride = starts[1] - starts[0] if len(starts) > 1 else 0
    regular = len(n) == 1 and all(v == list(range(v[0], v[0] + len(v))) for v in seeds.values()) and all(
        s == starts[0] + k * stride for k, s in enumerate(starts))
    if not regular:
        return "; ".join(f"{t}: {v[0]:,}-{v[-1]:,}" for t, v in seeds.items())
    return (f"{n.pop()} per task, consecutive from {starts[0]:,} + {stride:,} x k for the k-th task "
            f"({', '.join(seeds)})")


def seed_list(seeds) -> str:
    return ", ".join(map(str, seeds))


# ------------------------------------------------------------------ the main experiment
def experiment(results: Path) -> dict:
    """The experiment's recorded ``results.json``, its run summaries and the table rows rebuilt from them
    (``experiment_report.table_rows``, the function that wrote ``table.csv``); the two must agree."""
    rec = load_json(results, f"{EXPERIMENT}/results.json")
    runs = _load_runs(results / EXPERIMENT, run_tag(SimpleNamespace(**rec["config"])))
    if not runs:
        raise FileNotFoundError(f"missing input files {results.name}/{EXPERIMENT}/runs/*/seed*/summary.json")
    rows = table_rows(runs, rec["config"]["variants"])
    recorded = {r["key"]: r for r in rec["rows"]}
    for r in rows:
        for c in columns(rows):
            if r["key"] not in recorded or not np.allclose(r[c][:2], recorded[r["key"]][c][:2], equal_nan=True):
                raise ValueError(f"{results.name}/{EXPERIMENT}: the run summaries and results.json disagree on "
                                 f"{r['row']}, {c}")
    return {"record": rec, "runs": runs, "rows": rows, "by_key": {r["key"]: r for r in rows}}


def value(summary: dict, col: str) -> float:
    """Success of one run on a task or a group mean ("in-domain avg", "out-of-domain avg")."""
    groups = {"in-domain avg": "in_domain", "out-of-domain avg": "out_of_domain"}
    return summary["means"][groups[col]]["success"] if col in groups else summary["tasks"][col]["success"]


def per_seed(summaries: list, col: str) -> list[float]:
    return [value(s, col) for s in sorted(summaries, key=lambda s: int(s.get("seed", 0)))]


def difference(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """(mean(a) - mean(b), its s.e. sqrt(se_a^2 + se_b^2), how many s.e.); se = std (ddof 1) / sqrt(n)."""
    se = math.sqrt(sum(float(np.var(v, ddof=1)) / len(v) for v in (a, b)))
    d = float(np.mean(a) - np.mean(b))
    return d, se, d / se if se > 0 else float("nan")


def contrasts(exp: dict) -> list[dict]:
    """Every trained row minus pi0 (B) on the CONTRASTS columns, from per-seed values."""
    base = exp["runs"][BASE]["main"]
    out = []
    for r in exp["rows"]:
        if r["key"] in REFERENCE_ROWS or r["key"] == BASE:
            continue
        ss = exp["runs"][r["key"]]["main"]
        out.append({"row": r["row"], **{c: difference(per_seed(ss, c), per_seed(base, c)) for c, _ in CONTRASTS}})
    return out


def _command(rec: dict) -> str:
    """The experiment command with the settings results.json records written out."""
    c = rec["config"]
    parts = [f"python -m minimotovla experiment --preset {rec['preset']}", f"--variants {','.join(c['variants'])}",
             f"--seeds {','.join(map(str, c['seeds']))}", f"--episodes {c['episodes']}",
             f"--fractions {','.join(map(str, c['fractions'])) or 'none'}", f"--workers {c['workers']}"]
    parts += [f"--{k} {c[k]}" for k in ("steps1", "steps2") if c.get(k) is not None]
    return " ".join(parts + (["--boxes"] if c.get("boxes") else []))


def main_section(exp: dict) -> str:
    rec, runs = exp["record"], exp["runs"]
    mains = [s for r in exp["rows"] for s in runs[r["key"]]["main"]]
    seeds = mains[0]["seeds"]
    same = all(s["seeds"] == seeds for s in mains)
    prov = ["| row | training seeds | evaluated | revisions |", "|---|---|---|---|"]
    for r in exp["rows"]:
        ss = sorted(runs[r["key"]]["main"], key=lambda s: s["date"])
        revs = list(dict.fromkeys(s["git_revision"] for s in ss))
        prov.append(f"| {r['row']} | {seed_list(r['seeds'])} | {span(day(s['date']) for s in ss)} | "
                    f"{', '.join(revs)} |")
    labeled = {s.get("labeled_per_task") for s in mains if s.get("labeled_per_task")}
    return "\n".join([
        "## 1. Closed loop at the frozen preset, 150 labeled demos per task, boxes", "",
        f"Command: `{_command(rec)}` (recorded in `results.json` as `{rec['command']}`); preset "
        f"`{rec['preset']}`; training seeds {seed_list(rec['config']['seeds'])}; evaluation split "
        f"`{rec['config']['split']}`, evaluation seeds {seed_ranges(seeds)}"
        + ("" if same else " (not the same for every run)") + f"; labeled training demos per in-domain task in "
        f"stage 2: {', '.join(f'{x:g}' for x in sorted(labeled))} (150 minus the validation demos). Report "
        f"written at revision {rec['git_revision']} on {rec['date']}; each run's evaluation date and revision are "
        "in the second table. Files: `results/" + EXPERIMENT + "/` (`results.json`, `table.csv`, "
        "`runs/*/seed*/summary.json`).", "",
        "Each cell: success (%), mean ± s.e. over the training seeds (last column); the s.e. is the standard "
        "deviation of the per-seed values over sqrt(number of seeds). A one-seed row ("
        + ", ".join(r["row"] for r in exp["rows"] if len(r["seeds"]) == 1) + ") carries the binomial s.e. of its "
        f"{rec['config']['episodes']} episodes per task, sqrt(p (1 - p) / n), and a group mean of m tasks "
        "sqrt(sum se^2) / m. In-domain: the four tasks with labeled robot demos; out-of-domain: `knock_over_can` "
        "(unlabeled robot video only), `push_button` (human video only), `red_cube_in_cup` (no video). The "
        "paper's column is its SIMPLER average.", "",
        markdown(exp["rows"], rec["config"]["episodes"], "").split("\n", 2)[2].rstrip(), "",
        *prov])


def contrast_section(exp: dict) -> str:
    lines = ["## 2. The primary contrasts: each trained row minus pi0 (B)", "",
             "Each cell: difference in success (percentage points) ± its s.e. (how many s.e.). From the per-seed "
             "values of `runs/<row>/seed<k>_boxes/summary.json`: d = mean_A - mean_B, s.e.(d) = "
             "sqrt(s_A^2 / n_A + s_B^2 / n_B), s the standard deviation (n - 1 in the denominator) of a row's n "
             "per-seed values, the two rows' seeds taken as independent; z = d / s.e.(d). Same command and seeds "
             "as section 1.", "",
             "| row | " + " | ".join(label for _, label in CONTRASTS) + " |", "|---|" + "---|" * len(CONTRASTS)]
    for c in contrasts(exp):
        lines.append(f"| {c['row']} | " + " | ".join(f"{100 * c[k][0]:+.1f} ± {100 * c[k][1]:.1f} "
                                                      f"({c[k][2]:+.1f} s.e.)" for k, _ in CONTRASTS) + " |")
    return "\n".join(lines)


def partial_section(exp: dict) -> str:
    """Every partial flag per row (``metrics.py``), as ``partial.md`` computes reached / grasped / moved right."""
    lines = ["## 3. Partial metrics", "",
             "Share of episodes (%) in which the flag held at any control step (`minimotovla/evaluate/metrics.py`): "
             f"the pinch site came within {100 * REACH_DIST:g} cm of the task object's surface (reached), an arm or "
             f"finger geom touched it (touched), it was lifted more than {100 * LIFT_HEIGHT:g} cm while touching "
             f"the gripper (grasped), it moved more than {100 * MOVE_DIST:g} cm (the button: pressed at all; the "
             f"can: or tilted {math.degrees(TILT_ANY):g} degrees) (moved right object), some other object moved "
             "(moved another object). Mean ± s.e. over training "
             "seeds as in section 1 (one-seed rows: binomial s.e. of the group's episodes). Same command and "
             "seeds as section 1; the first three columns are `partial.md`'s."]
    for group, key in (("in-domain", "in_domain"), ("out-of-domain", "out_of_domain")):
        lines += ["", f"{group.capitalize()} tasks (mean over tasks):", "",
                  "| row | " + " | ".join(FLAG_NAMES.values()) + " |", "|---|" + "---|" * len(FLAG_NAMES)]
        for r in exp["rows"]:
            ss = exp["runs"][r["key"]]["main"]
            cells = [_cell(ss, lambda s, f=f: s["means"][key][f],
                           lambda s, f=f: _binomial_se(s["means"][key][f], s["means"][key]["n"])) for f in FLAG_NAMES]
            lines.append(f"| {r['row']} | " + " | ".join(pm(*c[:2]) for c in cells) + " |")
    return "\n".join(lines)


def efficiency(exp: dict) -> dict:
    """{row key: [{demos, mean, se, seeds, values, dates}]} of the data-efficiency runs (fractions, then
    the main run), from the summaries; the demos per task are results.json's ``data_efficiency``."""
    rec = exp["record"]["data_efficiency"]
    out = {}
    for name, points in rec.items():
        groups = exp["runs"][name]
        keys = sorted(k for k in groups if k != "main") + ["main"]
        if len(keys) != len(points):
            raise ValueError(f"{EXPERIMENT}/results.json: data_efficiency of {name} has {len(points)} points, "
                             f"the runs {len(keys)}")
        out[name] = []
        for k, p in zip(keys, points):
            ss = sorted(groups[k], key=lambda s: int(s.get("seed", 0)))
            vals = per_seed(ss, "in-domain avg")
            mean, se, _ = _cell(ss, lambda s: value(s, "in-domain avg"), lambda s: s["means"]["in_domain"]["se"])
            if not math.isclose(mean, p["mean"], abs_tol=1e-9):
                raise ValueError(f"{EXPERIMENT}/results.json: data_efficiency of {name} disagrees with the runs")
            out[name].append({"demos": p["demos_per_task"], "mean": mean, "se": se, "values": vals,
                              "seeds": [int(s.get("seed", 0)) for s in ss], "dates": [day(s["date"]) for s in ss],
                              "stamps": [s["date"] for s in ss],
                              "revisions": [s["git_revision"] for s in ss]})
    return out


def efficiency_section(exp: dict, eff: dict, figure: str) -> str:
    names = [n for n in ("pi0", "motovla-rh") if n in eff]
    display = {r["key"]: r["row"] for r in exp["rows"]}
    seeds = sorted({s for n in names for p in eff[n] for s in p["seeds"]})
    fr = exp["record"]["config"]["fractions"]
    total = " / ".join(f"{x:g}" for x in sorted({s["labeled_per_task"] for n in names for s in exp["runs"][n]["main"]}))
    runs = sorted((t, day(t), v) for n in names for p in eff[n] for t, v in zip(p["stamps"], p["revisions"]))
    revisions = list(dict.fromkeys(v for *_, v in runs))
    lines = ["## 4. Data efficiency", "",
             f"In-domain success (%) against the labeled demos per in-domain task stage 2 kept (`--fractions "
             f"{','.join(map(str, fr))}` of the {total} training demos, and all of them), mean ± s.e. over training "
             f"seeds {seed_list(seeds)}, with the per-seed values; the last column is the difference with its s.e. "
             "as in section 2. Same command, evaluation seeds and episodes as section 1 (in-domain tasks; runs "
             f"`runs/<row>/seed<k>_labeled<fraction>_boxes/`); evaluated {span(d for _, d, _ in runs)}"
             f" at revisions {', '.join(revisions)}.", "",
             f"![in-domain success against labeled demos per task]({figure})", "",
             "| labeled demos per task | " + " | ".join(f"{display[n]} | per seed" for n in names)
             + (" | MotoVLA (R + H) - pi0 (B) |" if len(names) == 2 else " |"),
             "|---|" + "---|---|" * len(names) + ("---|" if len(names) == 2 else "")]
    for k, p in enumerate(eff[names[0]]):
        cells = [f"{pm(q['mean'], q['se'])} | {' / '.join(pct(v) for v in q['values'])}"
                 for q in (eff[n][k] for n in names)]
        if len(names) == 2:
            d, se, z = difference(eff[names[1]][k]["values"], eff[names[0]][k]["values"])
            cells.append(f"{100 * d:+.1f} ± {100 * se:.1f} ({z:+.1f} s.e.)")
        lines.append(f"| {p['demos']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
