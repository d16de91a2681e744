"""``python -m minimotovla report [--results results] [--out docs/results.md] [--check]``: the results page.

``docs/results.md`` is the one place for the project's current results. It is written from the committed
JSON/CSV files under ``results/`` alone, so it is a function of those files: no current date, no absolute
path, no path found inside a result file. ``results_experiment.py`` writes sections 1-4 (the main
experiment), this file sections 5-9 and the page, ``results_transfer.py`` section 10 (what the transfer
experiment stands on: the floor check, the instruction sensitivity, the objects from the words).
``tests/test_results_page.py`` checks that the committed page is what this command writes; ``--check`` does
the same from the command line (exit 1 if the page on disk differs).

Sections: the closed loop at the frozen preset (the main table), the primary contrasts against pi0 (B),
partial metrics, data efficiency, stage 0, stage 1, the transfer probe and the classroom preset; above them
a paragraph of the findings, computed from the same numbers.
"""
from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from ..utils import BadInput, atomic_write_text
from . import results_experiment as rs
from .report import IN_DOMAIN, OUT_OF_DOMAIN
from .results_experiment import day, load_json, pct, pm, seed_ranges
from .results_transfer import final_transfer_section, transfer_experiment_section

TITLE = "# Results"
STAGE0 = "stage0/shipped_seed0.json"              # vlm-report of the shipped backbone data/stage0_classroom.pt
STAGE1 = (  # (label, offline file, run file, flag of `train --stage 1` that made it), all in results/stage1/
    ("VLM decoder trained (the paper's choice)", "offline_motovla-rh_decoder_trained.json",
     "run_motovla-rh_decoder_trained.json", " --no-freeze-vlm"),
    ("whole VLM frozen (the default)", "offline_motovla-rh_frozen_vlm.json", "run_motovla-rh_frozen_vlm.json", ""),
)
TRANSFER = ("stage1", "after_stage2", "after_stage2_r", "paced", "after_stage2_cotrain")  # results/transfer/*/
CLASSROOM_DIR = "classroom/recipe"  # the classroom recipe (notebooks 05-06): its runs, evaluations and validation
CLASSROOM = (("pi0 (B)", "eval_pi0.json"), ("MotoVLA (R + H)", "eval_motovla-rh.json"),
             ("random actions (floor)", "eval_random.json"))         # results/classroom/recipe/
Z = 2.0  # a difference counts in the summary when it is more than Z s.e. of the difference


@dataclass(frozen=True)
class PageSettings:
    results: Path    # the committed results folder the page is read from (--results)
    out: Path        # the page (--out); never inside ``results``


# ------------------------------------------------------------------ sections 5-8: stage 0, stage 1, transfer, classroom
def dated(rec: dict) -> str:
    """When a result file says it was measured: its ``date``, if it records one."""
    return f"measured {day(rec['date'])}" if rec.get("date") else "the file records no date"


def stage0_section(rep: dict) -> str:
    t, s = rep["table"], rep["settings"]
    px = rep["image_size"]

    def row(name: str, who: str) -> str:
        return (f"| {name} | {pct(t['exists_acc'][who])} | {t['list_f1'][who]:.3f} | "
                f"{t['detect_centre_err_px'][who]:.2f} / {t['detect_centre_err_median_px'][who]:.2f} | "
                f"{pct(t['detect_iou50'][who])} | {t['probe_median_px'][who]:.2f} |")

    lo, hi = s["heldout_seeds"]
    return "\n".join([
        "## 5. Stage 0: what the shipped backbone sees", "",
        f"Command: `python -m minimotovla vlm-report data/stage0_classroom.pt` (file `results/{STAGE0}`); preset "
        f"`{rep['preset']}`; the backbone trained on {s['n_train']} scenes x {s['steps']} steps (batch {s['batch']} "
        f"images x {s['per_image']} questions, manipulation share {s['manip']}), training seed {s['seed']}; "
        f"{rep['n_heldout_scenes']} {'held-out' if rep['split'] == 'heldout' else rep['split']} scenes (seeds "
        f"{lo:,}-{hi - 1:,}); report at revision {rep['git_revision']}, {dated(rep)}.", "",
        f"Yes/no accuracy (%) on \"is there an X\", F1 of the listed objects, box-centre error (px of {px}), share "
        "of boxes with IoU > 0.5 (%), and the median error (px) of a linear probe on the frozen image features. "
        "The blind baseline gives the best image-free answer to each prompt, fitted on the training scenes.", "",
        "| | yes/no (%) | object-list F1 | box centre, mean / median (px) | IoU > 0.5 (%) | frozen-feature "
        "probe, median (px) |", "|---|---|---|---|---|---|",
        row("shipped backbone `data/stage0_classroom.pt`", "model"), row("blind baseline", "blind")])


def stage1_section(results: Path) -> str:
    lines = ["## 6. Stage 1: the cloud error of MotoVLA (R + H)", "",
             "Mean distance (mm) between predicted and true future points over the valid point-steps of a chunk, "
             "on validation videos, robot / human: one sampled chunk, the model's expected future (mean over "
             "noises), the two baselines (constant position, constant velocity), and the swapped-instruction "
             "effect (one sampled chunk with another task's instruction minus the right one: above 0, the "
             "instruction helps).", "",
             "| stage 1, robot / human (mm) | one sampled chunk | expected future | constant position | constant "
             "velocity | swapped - right | beats both baselines |", "|---|---|---|---|---|---|---|"]
    notes = []
    for label, off_name, run_name, flag in STAGE1:
        off, run = load_json(results, f"stage1/{off_name}"), load_json(results, f"stage1/{run_name}")
        d = [off["datasets"][k] for k in ("unlabeled", "human")]

        def both(key: str, d=d) -> str:
            return " / ".join(f"{x[key]:.1f}" for x in d)

        swap = " / ".join(f"{x['swapped_instruction_mm'] - x['model_mm']:+.2f}" for x in d)
        beats = " / ".join("yes" if x["beats_both_baselines"] else "no" for x in d)
        lines.append(f"| {off['display']}, {label} | {both('model_mm')} | {both('model_expected_mm')} | "
                     f"{both('constant_position_mm')} | {both('constant_velocity_mm')} | {swap} | {beats} |")
        loop, data = run["settings"]["loop"], run["data"]
        notes.append(f"- {label}: `python -m minimotovla train --stage 1 --preset {run['settings']['preset']} "
                     f"--variant {off['variant']} --seed {off['seed']}{flag}`, then `python -m minimotovla offline "
                     f"<its stage1.pt> --samples {d[0]['samples']}` (file `results/stage1/{off_name}`); "
                     f"{loop['steps']} steps of {loop['batch']}, training seed {off['seed']}; "
                     f"{d[0]['samples']} samples from {d[0]['episodes']} robot and {d[1]['samples']} from "
                     f"{d[1]['episodes']} human validation episodes ({data['unlabeled']['episodes']} robot and "
                     f"{data['human']['episodes']} human videos in all); revision {off['git_revision']}, "
                     f"{dated(off)}.")
    return "\n".join(lines + [""] + notes)


def transfer_section(results: Path) -> str:
    from .transfer import summary

    lines = ["## 7. The transfer probe: stage 1 on the robot's and the hand's presses", "",
             "The model's expected future cloud error over the better of constant position and constant velocity "
             "(below 1: better than both; lower is better), mean ± s.e. over training seeds, on scripted "
             "demonstrations of validation scenes (`python -m minimotovla transfer`, "
             "`minimotovla/evaluate/transfer.py`). The robot's presses are `push_button` done by the gripper, the "
             "hand's by the human hand; `knock_over_can` on the robot's videos is the task both MotoVLA rows saw "
             "in robot video. The rows after stage 2 read the stage-2 network through stage 1's point encoder "
             "and decoder.", "",
             "| row | stage 1 saw the press as | robot's presses | hand's presses | knock over can (robot) | training seeds | "
             "file | revision |", "|---|---|---|---|---|---|---|---|"]
    seen, settings, dates, presets = set(), set(), set(), set()
    for folder in TRANSFER:
        rep = load_json(results, f"transfer/{folder}/transfer.json")
        settings.add((rep["episodes_per_task"], rep["samples_per_task"]))
        dates.add(dated(rep))
        presets |= {c["preset"] for c in rep["checkpoints"]}
        saw = {c["display"]: c["scores"]["robot"]["push_button"]["seen_as"] for c in rep["checkpoints"]
               if "push_button" in c["scores"].get("robot", {}) and not c.get("after")}   # stage-1 rows only
        groups = summary(rep)
        for row in dict.fromkeys(r for r, _ in groups):
            if row in seen:
                continue
            seen.add(row)

            def cell(emb: str, task: str, row=row, groups=groups) -> str:
                c = groups.get((row, emb), {}).get(task)
                return "" if c is None else f"{c[0]:.3f} ± {c[1]:.3f}" if c[2] > 1 else f"{c[0]:.3f}"

            n = rs.seed_list(sorted({c["seed"] for c in rep["checkpoints"] if c["display"] == row}))
            lines.append(f"| {row} | {saw.get(row, '')} | {cell('robot', 'push_button')} | "
                         f"{cell('human', 'push_button')} | {cell('robot', 'knock_over_can')} | {n} | "
                         f"`{folder}/` | {rep['git_revision']} |")
    per = "; ".join(f"{e} episodes and {s} samples per task and embodiment" for e, s in sorted(settings))
    return "\n".join(lines + ["", f"Stage 1 of the {', '.join(sorted(presets))} preset. "
                                  f"Files: `results/transfer/<file>/transfer.json` ({per}; a one-seed row has no "
                                  f"s.e.); {'; '.join(sorted(dates)).replace('the file records', 'the files record')}."])


def classroom_seed(ev: dict) -> str:
    """The training seed of an evaluated checkpoint, from the seed folder in its recorded checkpoint name."""
    m = re.search(r"seed(\d+)", str((ev["policy"] or {}).get("path") or ""))
    return m.group(1) if m else ("-" if ev["policy"]["kind"] != "checkpoint" else "not recorded")


def _stage2_recipe(run: dict) -> str:
    """A stage-2 run's recipe in words, from the settings it records."""
    st, loop = run["settings"], run["settings"]["loop"]
    return (f"{loop['steps']} x {loop['batch']} at lr {loop['lr']:g}, {loop.get('decay', 'constant')} rate, "
            f"{loop.get('precision', 'fp32')}" + (", VLM frozen" if st.get("freeze_vlm") else "")
            + (", boxes" if st.get("boxes") else "") + f", {st.get('keep', 'best')} weights")


def classroom_section(results: Path) -> str:
    """Section 8: the classroom recipe's policies in closed loop, and the validation rollouts that chose it."""
    cols = [*IN_DOMAIN, "in-domain avg", "out-of-domain avg"]
    s1 = load_json(results, f"{CLASSROOM_DIR}/run_motovla-rh_stage1.json")
    s2 = load_json(results, f"{CLASSROOM_DIR}/run_motovla-rh_stage2.json")
    lines = ["## 8. Classroom preset: the recipe a student trains (notebooks 05 and 06)", "",
             "Success (%) ± binomial s.e. of one training seed's episodes (a group mean of m tasks: sqrt(sum "
             f"se^2) / m) at the classroom preset (50 labeled demos per task): stage 1 of MotoVLA (R + H) "
             f"{s1['step']} steps of {s1['settings']['loop']['batch']}, stage 2 {_stage2_recipe(s2)} "
             f"(`run_*_stage2.json`). Out of domain: the {len(OUT_OF_DOMAIN)} tasks without labeled demos.", "",
             "| row | " + " | ".join(c.replace("_", " ") for c in cols) + " | training seed | evaluated | revision |",
             "|---|" + "---|" * (len(cols) + 3)]
    evs = []
    for label, name in CLASSROOM:
        ev = load_json(results, f"{CLASSROOM_DIR}/{name}")
        evs.append(ev)
        cells = [ev["means"]["in_domain" if c.startswith("in") else "out_of_domain"] if c.endswith("avg")
                 else ev["tasks"][c] for c in cols]
        lines.append(f"| {label} | " + " | ".join(pm(c["success"], c["se"]) for c in cells) +
                     f" | {classroom_seed(ev)} | {day(ev['date'])} | {ev['git_revision']} |")
    ev = evs[0]
    n = {t["n"] for e in evs for t in e["tasks"].values()}
    lines += ["", f"Command: `python -m minimotovla evaluate POLICY --episodes {'/'.join(map(str, sorted(n)))} "
                  f"--split {ev['split']} --workers {ev['workers']} --videos 0` with POLICY the row's stage-2 "
                  "checkpoint of `python -m minimotovla train --stage 2 --preset classroom --variant VARIANT` "
                  f"or `random`; evaluation seeds {seed_ranges(ev['seeds'])}. Files: `results/{CLASSROOM_DIR}/`.",
              "", "The validation rollouts that chose the recipe (training seed 0, in-domain tasks, the same scenes "
                  "for every row; `validation/`):", "",
              "| row | recipe | in-domain success | seconds of training | evaluated | revision |",
              "|---|---|---|---|---|---|"]
    for folder in sorted((results / CLASSROOM_DIR / "validation").iterdir()):
        tr, ev = load_json(results, f"{CLASSROOM_DIR}/validation/{folder.name}/training.json"), \
            load_json(results, f"{CLASSROOM_DIR}/validation/{folder.name}/summary.json")
        m = ev["means"]["all"]
        lines.append(f"| {tr['display']} | {_stage2_recipe(tr)} | {pm(m['success'], m['se'])} (n = {m['n']}) | "
                     f"{tr['seconds']:.0f} | {day(ev['date'])} | {ev['git_revision']} |")
    return "\n".join(lines)


SPEED_ROWS = (("pi0 (B)", "readout/runs/d150_pi0_boxes", "speed/runs/pi0_frozen_6000x256_bf16"),
              ("MotoVLA (R + H)", "readout/runs/d150_motovla-rh_boxes", "speed/runs/motovla-rh_frozen_6000x256_bf16"))


def _recipe(training: dict) -> str:
    loop = training["settings"]["loop"]
    return f"{loop['steps']} x {loop['batch']}, lr {loop['lr']:g}, {loop.get('precision', 'fp32')}"


def speed_section(results: Path) -> str:
    """Section 9: the frozen preset's stage 2 before and after the speed recipe, on validation rollouts, and the
    bench's samples/s of the Predictor on the cache (``results/speed/``)."""
    lines = ["## 9. Speed: the frozen preset's stage 2 before and after", "",
             "Validation rollouts (in-domain tasks, the same seeds for both recipes, training seed 0) of stage 2 at "
             "the frozen preset trained with the earlier recipe and with the current one (bf16 mixed precision, "
             "`train --procs 2`); seconds of stage-2 training as `train` records them.", "",
             "| row | recipe | in-domain success | validation loss of the kept (last) weights | seconds of training "
             "| evaluated | revision |",
             "|---|---|---|---|---|---|---|"]
    for label, before, after in SPEED_ROWS:
        for folder in (before, after):
            tr, ev = load_json(results, f"{folder}/training.json"), load_json(results, f"{folder}/summary.json")
            m = ev["means"]["in_domain"]
            lines.append(f"| {label} | {_recipe(tr)} | {pm(m['success'], m['se'])} (n = {m['n']}) | "
                         f"{tr['best_val']:.3f} | {tr['seconds']:.0f} | {day(ev['date'])} | "
                         f"{ev['git_revision']} |")
    b0, b1 = load_json(results, "speed/bench_before.json"), load_json(results, "speed/bench_after.json")
    e0, e1 = b0["experiment"]["stage2_cached"], b1["experiment"]
    lines += ["", "`python -m minimotovla bench`, the Predictor on a synthetic cache of the classroom sizes, samples/s: "
                  f"{e0['samples_per_s']:.0f} before (batch {e0['batch']}, float32, one thread), "
                  f"{e1['stage2_cached']['samples_per_s']:.0f} after at the frozen recipe on one thread and "
                  f"{e1['stage2_cached_procs']['samples_per_s']:.0f} with two processes "
                  f"({e1['stage2_cached_procs']['fraction_of_matmul_peak']:.1%} of twice the one-thread float32 "
                  "matmul peak). Commands, wall times and profiles: `results/speed/README.md`."]
    return "\n".join(lines)


# ------------------------------------------------------------------ the page
def _names(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def summary_paragraph(results: Path, exp: dict, eff: dict) -> str:
    """One paragraph of what the numbers say, every number and every claim computed from the files."""
    by, cfg = exp["by_key"], exp["record"]["config"]
    base, rh = by[rs.BASE], by.get("motovla-rh")
    labels = dict(rs.CONTRASTS)
    out = [f"At the frozen preset (150 labeled demos per task, stage 0's boxes in the state, training seeds "
           f"{rs.seed_list(cfg['seeds'])}, {cfg['episodes']} evaluation episodes per task) pi0 (B) succeeds in "
           f"{pm(*base['in-domain avg'][:2])} % of the in-domain and {pm(*base['out-of-domain avg'][:2])} % "
           "of the out-of-domain episodes"
           + (f", MotoVLA (R + H) in {pm(*rh['in-domain avg'][:2])} % and {pm(*rh['out-of-domain avg'][:2])} %"
              if rh else "")
           + (f", the privileged policy (object poses) in {pm(*by['privileged']['in-domain avg'][:2])} % and "
              f"{pm(*by['privileged']['out-of-domain avg'][:2])} %" if "privileged" in by else "") + "."]
    cons = rs.contrasts(exp)
    for sign, word in ((1, "above"), (-1, "below")):
        hits = [f"{c['row']} on {labels[k].split(' (')[0]} ({100 * c[k][0]:+.1f} ± {100 * c[k][1]:.1f} points, "
                f"{abs(c[k][2]):.1f} s.e.)" for k, _ in rs.CONTRASTS for c in cons if sign * c[k][2] > Z]
        out.append(f"More than {Z:g} s.e. of the difference {word} pi0 (B): "
                   + (_names(hits) if hits else "no trained row on " + _names([labels[k] for k, _ in rs.CONTRASTS]))
                   + ".")
    calm = [labels[k].split(" (")[0] for k, _ in rs.CONTRASTS if all(abs(c[k][2]) <= Z for c in cons)]
    if calm:
        out.append(f"On {_names(calm)} every trained row is within {Z:g} s.e. of pi0 (B).")
    if {"pi0", "motovla-rh"} <= set(eff):
        pts = []
        for p, q in zip(eff["pi0"], eff["motovla-rh"]):
            z = rs.difference(q["values"], p["values"])[2]
            pts.append(f"{pct(q['mean'])} against {pct(p['mean'])} % on {p['demos']:g} ({z:+.1f} s.e.)")
        out.append("In-domain, MotoVLA (R + H) against pi0 (B) by labeled demos per task: " + _names(pts) + ".")
    s0 = load_json(results, STAGE0)["table"]
    out.append(f"The shipped stage-0 backbone puts box centres {s0['detect_centre_err_px']['model']:.2f} px (mean) "
               f"from the truth, the blind baseline {s0['detect_centre_err_px']['blind']:.2f} px.")
    beats = []
    for label, off_name, _, _ in STAGE1:
        d = load_json(results, f"stage1/{off_name}")["datasets"]
        beats.append(all(d[k]["sample_beats_both_baselines"] for k in ("unlabeled", "human")))
    out.append("One sampled stage-1 chunk of MotoVLA (R + H) beats both baselines on robot and human videos "
               + ("in both stage-1 settings." if all(beats) else "in " + _names(
                   [lab for (lab, *_), b in zip(STAGE1, beats) if b] or ["neither stage-1 setting"]) + "."))
    from .transfer import summary

    tr = summary(load_json(results, "transfer/stage1/transfer.json"))
    if ("MotoVLA (R + H)", "robot") in tr and ("MotoVLA (R + H)", "human") in tr:
        r, h = tr[("MotoVLA (R + H)", "robot")]["push_button"], tr[("MotoVLA (R + H)", "human")]["push_button"]
        other = tr.get(("MotoVLA (R)", "robot"), {}).get("push_button")
        out.append(f"Its stage 1 predicts the robot's presses at {r[0]:.2f} ± {r[1]:.2f} of the better baseline "
                   + (f"(MotoVLA (R), which saw no press: {other[0]:.2f} ± {other[1]:.2f}) " if other else "")
                   + f"and the hand's at {h[0]:.2f} ± {h[1]:.2f}.")
    cls = [(label, load_json(results, f"{CLASSROOM_DIR}/{name}")["means"]) for label, name in CLASSROOM]
    out.append("At the classroom preset (50 labeled demos per task, one training seed, the recipe of notebook 06) "
               "in-domain success is "
               + _names([f"{pct(m['in_domain']['success'])} % for {label}" for label, m in cls]) + ".")
    return " ".join(out)


def render(settings: PageSettings) -> str:
    """The page's text, from ``settings.results`` alone."""
    results = settings.results
    if not results.is_dir():
        raise FileNotFoundError(f"--results: no results folder {results}")
    exp = rs.experiment(results)
    eff = rs.efficiency(exp)
    fig = results / rs.EXPERIMENT / "data_efficiency.png"
    if not fig.is_file():
        raise FileNotFoundError(f"missing input file {results.name}/{rs.EXPERIMENT}/data_efficiency.png")
    link = Path(os.path.relpath(fig.resolve(), settings.out.resolve().parent)).as_posix()
    sections = [rs.main_section(exp), rs.contrast_section(exp), rs.partial_section(exp),
                rs.efficiency_section(exp, eff, link), stage0_section(load_json(results, STAGE0)),
                stage1_section(results), transfer_section(results), classroom_section(results),
                speed_section(results), transfer_experiment_section(results)]
    sections += [s for s in (final_transfer_section(results),) if s]            # once the final table has a report
    head = [TITLE, "",
            "Written by `python -m minimotovla report` from the committed result files under `results/` "
            "(`minimotovla/evaluate/results_page.py`); `python -m minimotovla report --check` tells whether this "
            "page matches them. Every section names the command that made its numbers, the preset, the training "
            "and evaluation seeds, and the revision and date its files record. Percentages have one decimal; "
            "± is one standard error.", "",
            summary_paragraph(results, exp, eff), "",
            "Sections: " + "; ".join(s.split("\n", 1)[0].removeprefix("## ") for s in sections) + "."]
    return "\n".join(head) + "\n\n" + "\n\n".join(sections) + "\n"


def check_out(settings: PageSettings) -> None:
    """Refuse an ``--out`` inside the results folder (every input file lies there)."""
    res, out = settings.results.resolve(), settings.out.resolve()
    if out == res or out.is_relative_to(res):
        raise BadInput(f"--out {settings.out} lies inside the results folder {settings.results}: the page is "
                       "written from those files, never into them")
    if out.is_dir():
        raise BadInput(f"--out {settings.out} is a folder; give the page's file name")


def add_arguments(parser) -> None:
    parser.add_argument("--results", default="results", help="the committed results folder (default: results)")
    parser.add_argument("--out", default="docs/results.md", help="the page to write (default: docs/results.md)")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 if the page on disk differs from what would be written")


def main(args) -> int:
    settings = PageSettings(Path(args.results), Path(args.out))
    if not settings.results.is_dir():
        raise FileNotFoundError(f"--results: no results folder {settings.results}")
    check_out(settings)
    text = render(settings)
    if args.check:
        if not settings.out.is_file():
            print(f"{settings.out} does not exist: run `python -m minimotovla report` to write it", file=sys.stderr)
            return 1
        if settings.out.read_text() != text:
            print(f"{settings.out} differs from what `python -m minimotovla report` writes from {settings.results}"
                  f" (run it without --check to rewrite the page)", file=sys.stderr)
            return 1
        print(f"{settings.out} matches {settings.results}")
        return 0
    atomic_write_text(settings.out, text)
    print(f"wrote {settings.out}")
    return 0
