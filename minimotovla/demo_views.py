"""Two steps of the demo (``demo.py``) that show rather than measure: what stage 1 predicts, and trained robots.

- ``stage1_view`` (:func:`stage1_views`): the demo's stage-1 run (MotoVLA (R + H)) predicting the future point
  cloud over a held-out human and a held-out robot video, against the lifted truth: two viewer pages
  (``viewer/stage1.py``).
- ``shipped``: the policies shipped in ``data/`` (``train/shipped.py``: the transfer experiment's pi0 (B),
  MotoVLA (R) and MotoVLA (R + H), training seed 0, the full recipe) rolled out on fresh scenes, a block of
  evaluation seeds that no committed result uses; a table, and rollout videos of one success and one failure
  of each task (the instruction and the predicted chunk drawn on the frames), found by the evaluation and
  rolled out again with the recorder on (an episode is a function of its task and seed).
"""
from __future__ import annotations

import json
from pathlib import Path

from .presets import pick
from .utils import atomic_write_text

SHIPPED_SEED_START = 1_007_000  # first scene of the shipped policies' demo episodes (task k: + 10,000 k);
                                # tests/test_evaluate.py keeps every committed summary off this block
SHIPPED = {  # (episodes per task, tasks: None for all) of the shipped-policy step, per preset
    "tiny": (1, ("red_cube_on_plate",)),
    "smoke": (1, ("red_cube_on_plate", "knock_over_can")),
    "classroom": (12, None),
}
VIEWS = (("human", "human"), ("unlabeled", "robot"))  # (stage-1 dataset, page name)


def stage1_views(ctx, path: Path) -> list[Path]:
    """Viewer pages of the stage-1 run ``path``'s predicted future clouds on a held-out human and robot video."""
    from .train.runs import load_run, model_from_run
    from .viewer.export import save_html
    from .viewer.stage1 import run_data, stage1_view

    ckpt = load_run(path, stage=1)
    data = run_data(ckpt, model_from_run(ckpt, path)[0])                 # loaded once for both pages
    written, summaries = [], {}
    for dataset, name in VIEWS:
        ds = next(d for d in data if d.name == dataset)
        split = "val" if len(ds.split_index("val")) else "train"      # the tiny preset holds out no video
        if split == "train":
            print(f"  note: no held-out {dataset} video at the {ctx.preset} preset; showing a training one")
        rec, s = stage1_view(path, dataset, split=split, data=data)
        html = save_html(rec, ctx.out / f"viewer_stage1_{name}.html")
        summaries[name] = s
        print(f"  stage 1 on a {s['split']} {name} video ({s['episode']}, '{s['instruction']}'): predicted "
              f"{s['predicted_mm']:.1f} mm from the lifted future, 'nothing moves' {s['nothing_moves_mm']:.1f} mm "
              f"-> {html}")
        written.append(html)
    js = ctx.out / "stage1_view.json"
    atomic_write_text(js, json.dumps(summaries, indent=1))
    return written + [js]


def step_shipped(ctx) -> list[Path]:
    """The shipped trained policies on fresh scenes: a table and videos of a success and a failure per task."""
    from .evaluate.policy import PolicySpec
    from .evaluate.runner import evaluate
    from .sim import TASKS
    from .train.shipped import VARIANTS, shipped_policy_path

    episodes, tasks = pick(SHIPPED, ctx.preset)
    tasks, workers = list(tasks or TASKS), 1 if ctx.preset == "tiny" else 2
    out, rows, written = ctx.out / "shipped", {}, []
    for variant in VARIANTS:
        spec = PolicySpec("checkpoint", str(shipped_policy_path(variant)))
        s = evaluate(spec, tasks, episodes, workers, "eval", SHIPPED_SEED_START, record_videos=0,
                     out_dir=out / variant, progress=False)
        written += record_examples(spec, s["episodes"], tasks, out / variant / "examples", workers)[0]
        rows[variant] = s
    table = shipped_table(rows, tasks, episodes)
    md = out / "table.md"
    atomic_write_text(md, table)
    atomic_write_text(out / "results.json", json.dumps({v: {"means": s["means"], "tasks": s["tasks"],
                                                            "seeds": s["seeds"], "policy": s["policy"]}
                                                        for v, s in rows.items()}, indent=1))
    print(table)
    return [md, out / "results.json"] + written


def record_examples(spec, episodes: list, tasks, out: Path, workers: int) -> tuple[list[Path], dict]:
    """Record a success and a failure of each task (those there are) among an evaluation's ``episodes`` again,
    into ``out``: (the WebM videos, the summary of the recorded episodes: ``recorded`` holds their files)."""
    from .evaluate.runner import record_episodes

    shown = record_episodes(spec, {t: success_and_failure(episodes, t) for t in tasks}, "eval", out, workers)
    return [out / f["video"] for v in shown["recorded"].values() for f in v], shown


def success_and_failure(episodes: list, task: str) -> list[int]:
    """The scene seeds of the first success and the first failure of ``task`` among ``episodes`` (those there are)."""
    seeds = []
    for ok in (True, False):
        seeds += [e["seed"] for e in episodes if e["task"] == task and bool(e["success"]) == ok][:1]
    return seeds


def shipped_table(rows: dict, tasks: list, episodes: int) -> str:
    """Markdown: one row per shipped policy, in-domain success with its standard error, then every task."""
    first = next(iter(rows.values()))
    head = ["policy", "in-domain"] + [t.replace("_", " ") for t in tasks]
    lines = [f"Shipped policies (`data/`, the transfer experiment's recipe, training seed 0) on {episodes} fresh "
             f"scenes per task (evaluation seeds from {SHIPPED_SEED_START:,}); success %, in-domain ± s.e.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in rows.values():
        m = s["means"].get("in_domain")
        cells = [s["policy"]["name"], f"{100 * m['success']:.1f} ± {100 * m['se']:.1f}" if m else "-"]
        lines.append("| " + " | ".join(cells + [f"{100 * s['tasks'][t]['success']:.0f}" for t in tasks]) + " |")
    assert all(s["seeds"] == first["seeds"] for s in rows.values())     # every policy on the same scenes
    return "\n".join(lines) + "\n"
