"""Section 10 of the results page (``results_page.py``): what the transfer experiment stands on, before its run.

Three committed measurements, each from its own folder: which of the tasks shown only in video can tell a
transfer from the labeled demos (``results/floor/``), how much stage 1's first move depends on the instruction
(``results/instruction/``), and whether a policy finds its objects from words it never saw
(``results/grounding/``). Written from those files alone, as the rest of the page.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .results_answer import answer_lines, data_efficiency_lines, no_boxes_lines, probe_lines
from .results_experiment import day, load_json, pct, pm

# results/instruction/<folder>: (what that stage 1 changed), in the order the rows were measured
INSTRUCTION = (("baseline", "uniform samples (the paper's draw); the swap: the next task in the table"),
               ("baseline_scene_swap", "uniform samples; the swap: another task the scene allows (from here on)"),
               ("onset_share_0.5", "half of each batch at motion onset (`--onset-share 0.5`)"),
               ("stage1_boxes_absolute", "the object's and target's box centres beside every point (first form)"),
               ("stage1_boxes", "the way from each point's pixel to the boxes (`--stage1-boxes`)"),
               ("onset_share_0.5_3000", "half of each batch at onset, 3000 steps, no boxes"),
               ("stage1_boxes_3000", "the way to the boxes, 3000 steps"),
               ("stage1_boxes_onset", "the way to the boxes and half of each batch at onset, 3000 steps"))
GROUNDING = (("exact_table", "the task table's", "the task table (`task_of`)"),
             ("exact_words", "the task table's", "the detector, from the words"),
             ("heldout_words", "a held-out paraphrase", "the detector, from the words"))


def _onset(checkpoint: dict, embodiment: str) -> tuple[float, float]:
    """(mean sensitivity over the tasks, mean onset error with the right words in mm) of one probed stage 1."""
    rows = [r["onset"] for r in checkpoint["scores"].get(embodiment, {}).values() if r.get("onset")]
    return (float(np.mean([r["sensitivity"] for r in rows])), float(np.mean([r["model_expected_mm"] for r in rows])))


def transfer_experiment_section(results: Path) -> str:
    floor = load_json(results, "floor/floor.json")
    lines = ["## 10. The transfer experiment: its tasks, the instruction, the words", "",
             f"**Floor check** (`{floor['command']}`, {floor['preset']} preset, training seed {floor['training_seed']}, "
             f"{floor['episodes']} {floor['split']} episodes per task, revision {floor['git_revision']}, "
             f"{floor['date']}): a task shown only in video can answer the transfer question if the demonstrator "
             f"succeeds in at least {pct(floor['rule']['ceiling'])} % of its episodes and the policies trained on "
             f"the labeled demos alone stay within {pct(floor['rule']['margin'])} points of random.", "",
             "| task | shown in | expert (%) | hand (%) | pi0 (B) (%) | privileged (%) | random (%) | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for task, t in floor["tasks"].items():
        cells = [pm(t[k]["success"], t[k]["se"]) for k in ("pi0", "privileged", "random")]
        hand = "-" if t.get("human") is None else pct(t["human"])
        lines.append(f"| `{task}` | {', '.join(t['shown_in']) or '-'} | {pct(t['expert']['success'])} | {hand} | "
                     + " | ".join(cells) + f" | {t['why']} |")
    lines += ["", "**Instruction sensitivity at motion onset** (`results/instruction/README.md`; classroom stage 1 of "
              "MotoVLA (R + H), training seed 0, 12 validation episodes per task and embodiment): stage 1's "
              "expected-future error with a swapped instruction over the error with the right one, on the samples "
              "around the frame where the gripper or the hand starts to move (1: the words change nothing; the "
              "target is 1.3).", "",
              "| stage 1 (1000 steps unless it says) | robot | human | onset error, right words (robot / human) | probed |",
              "|---|---|---|---|---|"]
    for folder, what in INSTRUCTION:
        rep = load_json(results, f"instruction/{folder}/transfer.json")
        c = rep["checkpoints"][0]
        (sr, er), (sh, eh) = _onset(c, "robot"), _onset(c, "human")
        lines.append(f"| {what}; `{folder}/` | {sr:.3f} | {sh:.3f} | {er:.1f} / {eh:.1f} mm | {rep['git_revision']} |")
    lines += ["", "**Objects from the words** (`results/grounding/README.md`): pi0 (B) with boxes at the transfer "
              "preset (training seed 0) whose detector, the backbone `data/stage0_transfer.pt`, also answers which "
              "objects an instruction names; 12 validation episodes per task.", "",
              "| instructions | objects from | in-domain success (%) | all tasks (%) | evaluated | revision |",
              "|---|---|---|---|---|---|"]
    for folder, instructions, source in GROUNDING:
        s = load_json(results, f"grounding/{folder}/summary.json")
        m, a = s["means"]["in_domain"], s["means"]["all"]
        lines.append(f"| {instructions} | {source} | {pm(m['success'], m['se'])} | {pm(a['success'], a['se'])} | "
                     f"{day(s['date'])} | {s['git_revision']} |")
    return "\n".join(lines + [""] + validation_lines(results))


VALIDATION = "experiment/transfer_validation"


def validation_lines(results: Path) -> list[str]:
    """The transfer preset on validation seeds (``results/experiment/transfer_validation/``): per new task, stage 1's
    ratio to the better baseline after stage 1 and after stage 2, and closed-loop success beside pi0 (B)'s."""
    from ..sim.tasks import NEW_MOTIONS
    from .transfer import ratio

    s1 = load_json(results, f"{VALIDATION}/probe_rh_seed0_stage1/transfer.json")["checkpoints"][0]
    s2 = load_json(results, f"{VALIDATION}/probe_rh_seed0_after_stage2/transfer.json")["checkpoints"][0]
    rh, pi0 = load_json(results, f"{VALIDATION}/rh_seed0/summary.json"), load_json(results, "grounding/exact_table/summary.json")
    lines = [f"**The transfer preset on validation seeds** (`results/{VALIDATION}/README.md`; MotoVLA (R + H), training "
             f"seed 0, revision {rh['git_revision']}): the transfer probe of stage 1 on 12 robot demonstrations per new "
             "task (its expected future's error over the better of two baselines; below 1: better than both), after "
             "stage 1 and after stage 2 trained the same weights on actions, and closed-loop success on 12 validation "
             "episodes per task.", "",
             "| task | stage 1 saw it as | probe after stage 1 | after stage 2 | MotoVLA (R + H) (%) | pi0 (B) (%) |",
             "|---|---|---|---|---|---|"]
    for task in NEW_MOTIONS:
        a, b = s1["scores"]["robot"][task], s2["scores"]["robot"][task]
        lines.append(f"| `{task}` | {a['seen_as']} video | {ratio(a):.3f} | {ratio(b):.3f} | "
                     f"{pm(rh['tasks'][task]['success'], rh['tasks'][task]['se'])} | "
                     f"{pm(pi0['tasks'][task]['success'], pi0['tasks'][task]['se'])} |")
    m, n = rh["means"]["in_domain"], pi0["means"]["in_domain"]
    lines += ["", f"In-domain: MotoVLA (R + H) {pm(m['success'], m['se'])} %, pi0 (B) {pm(n['success'], n['se'])} %. "
              f"Instruction sensitivity at onset after stage 1 {_onset(s1, 'robot')[0]:.3f} (robot) / "
              f"{_onset(s1, 'human')[0]:.3f} (human), after stage 2 {_onset(s2, 'robot')[0]:.3f} / "
              f"{_onset(s2, 'human')[0]:.3f}."]
    return lines


FINAL = "experiment/transfer"


def final_transfer_section(results: Path) -> str | None:
    """Section 11: the final transfer table (``results/experiment/transfer/``), its primary contrasts with their
    bootstrap intervals (``evaluate/contrasts.py``); None while that folder has no report."""
    if not (results / FINAL / "results.json").is_file():
        return None
    from ..sim import TASKS
    from .contrasts import markdown

    r = load_json(results, f"{FINAL}/results.json")
    cfg, names = r["config"], {row["key"]: row["row"] for row in r["rows"]}
    every = sorted(set.intersection(*(set(row["seeds"]) for row in r["rows"] if row["key"] in cfg["variants"])))
    lines = ["## 11. The transfer experiment: the final table", "",
             f"`{r['command']}` ({r['preset']} preset; {cfg['episodes']} episodes per task and training seed on the "
             f"evaluation scenes from {cfg['seed_start']:,} on, a block no other summary used; revision "
             f"{r['git_revision']}, {r['date']}). Training seeds with every row evaluated: "
             f"{', '.join(map(str, every)) or 'none'} of {', '.join(map(str, cfg['seeds']))} "
             f"(`results/{FINAL}/README.md`). Success in % (mean ± s.e. over training seeds):", "",
             "| row | " + " | ".join(f"`{t}`" for t in TASKS) + " | in-domain avg |",
             "|---|" + "---|" * (len(TASKS) + 1)]
    for row in r["rows"]:
        lines.append(f"| {row['row']} | " + " | ".join(pm(*row[t][:2]) for t in [*TASKS, "in-domain avg"]) + " |")
    if r.get("contrasts"):
        lines += ["", *answer_lines(r, names), "",
                  "**The primary contrasts** (`docs/experiments.md`, written before the run):", "",
                  markdown(r["contrasts"], names).rstrip("\n")]
    for part in (data_efficiency_lines(r, names), probe_lines(results, names), no_boxes_lines(results)):
        lines += ["", *part] if part else []
    return "\n".join(lines)

