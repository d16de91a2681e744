"""What the transfer experiment answers: the end of section 11 of the results page (``results_transfer.py``).

From the committed files of ``results/experiment/transfer/`` alone: the two answers in one sentence each (the
primary contrasts of ``docs/experiments.md``, with their paired bootstrap intervals), the data-efficiency
points, the links of the chain measured one by one by the transfer probe of the final runs' stage 1
(``probe/stage1/`` and ``probe/after_stage2/``, ``evaluate/transfer.py``), and the primary rows without boxes
(``results/experiment/transfer_noboxes/``) once they are there.

The chain a video-only motion must cross, each link with its number:

1. stage 1 learns the motion: its expected future on the *robot's* demonstrations beats both baselines (the
   probe's ratio below 1), better than the leave-task-out control, which never saw the motion;
2. across the hand-to-gripper gap: for a motion seen only as a hand, the ratio on the gripper's demonstrations
   against the ratio on the hand's own;
3. the motion survives stage 2: the same weights after stage 2, probed again (ratio below 1);
4. the instruction is read: the expected future's error at motion onset with a swapped instruction over the
   error with the right one (1: the words change nothing).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .contrasts import HUMAN_ONLY, ROBOT_ONLY
from .results_experiment import load_json, pm
from .transfer import ratio

FINAL = "experiment/transfer"
NO_BOXES = "experiment/transfer_noboxes"
PROBED = ("motovla-rh", "motovla-rh-lto", "motovla-r")       # the probed rows, in the order of the table


def _ci(x: list) -> str:
    return f"[{100 * x[0]:.1f}, {100 * x[1]:.1f}]"


def answer_lines(r: dict, names: dict) -> list[str]:
    """One sentence per question (human video, robot video) from the recorded primary contrasts."""
    primary = r["contrasts"]["primary"]
    out = []
    for question, prefix in (("Human-video transfer", "human-video"), ("Robot-video transfer", "robot-video")):
        parts = []
        for c in (c for c in primary if c["name"].startswith(prefix)):
            diffs = ", ".join(f"{100 * d['diff']:+.1f} points {_ci(d['ci'])} against {names[d['against']]}"
                              for d in c["differences"])
            parts.append(f"{names[c['row']]} succeeds on {', '.join(f'`{t}`' for t in c['tasks'])} in "
                         f"{100 * c['mean']:.1f} % {_ci(c['ci'])} of the episodes, {diffs}")
        if parts:
            answer = "yes" if all(c["answer"] == "yes" for c in primary if c["name"].startswith(prefix)) else "no"
            out += [f"**{question}: {answer}.** " + "; ".join(parts) + ".", ""]
    seeds = r["contrasts"]["seeds"]
    return out + [f"(Training seeds {', '.join(map(str, seeds))}, {r['contrasts']['episodes_per_task']} episodes per "
                  "task and seed; 95 % intervals of the paired bootstrap over seeds and scenes; a yes needs both "
                  "differences above zero.)"]


def data_efficiency_lines(r: dict, names: dict) -> list[str]:
    """In-domain success against labeled demos per task, one line per row (``data_efficiency.png``)."""
    eff = r.get("data_efficiency") or {}
    if not eff:
        return []
    sizes = sorted({p["demos_per_task"] for pts in eff.values() for p in pts})
    lines = ["**Data efficiency** (in-domain success in %, mean ± s.e. over training seeds; each seed draws its own "
             f"subset; `results/{FINAL}/data_efficiency.png`):", "",
             "| row | " + " | ".join(f"{n} demos per task" for n in sizes) + " | seeds |", "|---|" + "---|" * (len(sizes) + 1)]
    for key, pts in eff.items():
        by = {p["demos_per_task"]: p for p in pts}
        lines.append(f"| {names.get(key, key)} | " + " | ".join(pm(by[n]["mean"], by[n]["se"]) if n in by else "-"
                                                             for n in sizes) + f" | {min(p['seeds'] for p in pts)} |")
    return lines


def probe_cells(report: dict) -> dict:
    """variant -> embodiment -> task -> the probe's ratio per training seed; variant -> embodiment -> the
    instruction sensitivity at onset per seed (the mean over the tasks with onset samples), under key "onset"."""
    out: dict = {}
    for c in report["checkpoints"]:
        row = out.setdefault(c["variant"], {})
        for emb, tasks in c["scores"].items():
            for t, res in tasks.items():
                row.setdefault(emb, {}).setdefault(t, []).append(ratio(res))
            onset = [res["onset"]["sensitivity"] for res in tasks.values() if res.get("onset")]
            if onset:
                row.setdefault("onset", {}).setdefault(emb, []).append(float(np.mean(onset)))
    return out


def _ms(v: list) -> str:
    se = float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0
    return f"{np.mean(v):.3f} ± {se:.3f}"


def _span(cells: dict, tasks) -> tuple[float, float]:
    means = [float(np.mean(cells[t])) for t in tasks if t in cells]
    return (min(means), max(means)) if means else (float("nan"), float("nan"))


def probe_lines(results: Path, names: dict) -> list[str]:
    """The probe of the final runs' stage 1, as trained and after stage 2: a table, then the chain link by link."""
    folder = results / FINAL / "probe"
    if not (folder / "stage1" / "transfer.json").is_file() or not (folder / "after_stage2" / "transfer.json").is_file():
        return []
    s1 = probe_cells(load_json(results, f"{FINAL}/probe/stage1/transfer.json"))
    s2 = probe_cells(load_json(results, f"{FINAL}/probe/after_stage2/transfer.json"))
    tasks = (*HUMAN_ONLY, *ROBOT_ONLY, "knock_over_can")
    seeds = max(len(v) for row in s1.values() for v in row.get("robot", {}).values())
    lines = ["**Where the chain holds and where it breaks**: the transfer probe (`evaluate/transfer.py`) of the final "
             f"runs' stage 1 ({seeds} training seeds; 12 robot and 12 hand demonstrations per task on validation "
             "scenes, 60 samples per task), as trained and after stage 2 trained the same weights on actions: the "
             "expected future's error on the *robot's* demonstrations over the better of two baselines (constant "
             "position, constant velocity; below 1: better than both), and the instruction sensitivity at motion "
             "onset (1: the words change nothing), mean ± s.e. over training seeds "
             f"(`results/{FINAL}/probe/`):", "",
             "| row | stage | " + " | ".join(f"`{t}`" for t in tasks) + " | sensitivity, robot | sensitivity, human |",
             "|---|---|" + "---|" * (len(tasks) + 2)]
    for stage, cells in (("stage 1", s1), ("after stage 2", s2)):
        for v in (v for v in PROBED if v in cells):
            robot, onset = cells[v].get("robot", {}), cells[v].get("onset", {})
            lines.append(f"| {names.get(v, v)} | {stage} | " + " | ".join(_ms(robot[t]) if t in robot else "-" for t in tasks)
                         + " | " + " | ".join(_ms(onset[e]) if e in onset else "-" for e in ("robot", "human")) + " |")
    if "motovla-rh" not in s1 or "motovla-rh" not in s2:
        return lines
    rh, after = s1["motovla-rh"], s2["motovla-rh"]
    new = (*HUMAN_ONLY, *ROBOT_ONLY)
    lo, hi = _span(rh["robot"], new)
    a_lo, a_hi = _span(after["robot"], new)
    g_lo, g_hi = _span(rh.get("human", {}), HUMAN_ONLY)
    r_lo, r_hi = _span(rh["robot"], HUMAN_ONLY)
    lines += ["", f"1. **Stage 1 {'learns' if hi < 1 else 'does not learn all of'} the new motions**: MotoVLA (R + H)'s "
              f"ratio on the robot's demonstrations of the four is {lo:.2f}-{hi:.2f}"]
    if "motovla-rh-lto" in s1:
        c_lo, c_hi = _span(s1["motovla-rh-lto"]["robot"], new)
        lines[-1] += (f"; the control, which never saw them, {c_lo:.2f}-{c_hi:.2f} (reaching an object and moving it "
                      "is in every task's video).")
    else:
        lines[-1] += "."
    lines.append(f"2. **The hand-to-gripper gap** on the three motions seen only as a hand: {g_lo:.2f}-{g_hi:.2f} on "
                 f"the hand's own demonstrations, {r_lo:.2f}-{r_hi:.2f} on the gripper's: "
                 + ("crossed inside stage 1." if r_hi < 1 else "not crossed on every motion."))
    lines.append(f"3. **The motion {'survives' if a_hi < 1 else 'does not survive'} stage 2**: after stage 2 the same "
                 f"weights are at {a_lo:.2f}-{a_hi:.2f}" + (", worse than a constant velocity or position on "
                 "every new motion." if a_lo > 1 else "."))
    on1, on2 = rh.get("onset", {}), after.get("onset", {})
    if on1 and on2:
        read = "is read" if min(np.mean(on1["robot"]), np.mean(on1["human"])) > 1.1 else "is barely read"
        lines.append(f"4. **The instruction {read} at onset** (stage 1): {np.mean(on1['robot']):.2f} (robot) / "
                     f"{np.mean(on1['human']):.2f} (human) after stage 1, {np.mean(on2['robot']):.2f} / "
                     f"{np.mean(on2['human']):.2f} after stage 2.")
    return lines


def no_boxes_lines(results: Path) -> list[str]:
    """The primary rows without stage 0's boxes in either stage (the paper's pathway), once committed."""
    if not (results / NO_BOXES / "results.json").is_file():
        return []
    from ..sim.tasks import NEW_MOTIONS

    r = load_json(results, f"{NO_BOXES}/results.json")
    cols = ("in-domain avg", "knock_over_can", "push_button", *NEW_MOTIONS)
    variants, seeds = ",".join(r["config"]["variants"]), ",".join(map(str, r["config"]["seeds"]))
    command = (f"python -m minimotovla experiment --preset transfer --no-boxes --variants {variants} --seeds {seeds} "
               "--fractions none")
    lines = [f"**Without boxes** (`{command}`; the same evaluation scenes; revision {r['git_revision']}, "
             f"`results/{NO_BOXES}/README.md`): stage 1 reads no box centres and stage 2 has none in its state, so "
             "the Predictor must find the object's place in the VLM's prefix. Success in % (mean ± s.e. over "
             "training seeds):", "",
             "| row | seeds | " + " | ".join(f"`{c}`" if c in NEW_MOTIONS or "_" in c else c for c in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for row in r["rows"]:
        lines.append(f"| {row['row']} | {len(row['seeds'])} | " + " | ".join(pm(*row[c][:2]) for c in cols) + " |")
    return lines
