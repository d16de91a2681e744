"""Closed-loop evaluation: the harness is checked against the scripted expert's own success
rates, is deterministic and independent of the number of workers, survives broken policies and
physics, refuses training seeds, and writes files that parse (and that the viewer opens)."""
import csv
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from minimotovla.evaluate import Policy, PolicySpec, evaluate, rollout_episode
from minimotovla.evaluate.rollout import chunk_poses
from minimotovla.evaluate.runner import prepare
from minimotovla.evaluate.seeds import VALIDATION_SEED_END, VALIDATION_SEED_START, check_eval_seeds, task_seeds
from minimotovla.sim import EVAL_SEED_START, TASKS
from minimotovla.utils import BadInput, read_json

REPO = Path(__file__).resolve().parents[1]
SMALL = (32, 32)  # observation size where the policy does not look at the image


def _same(rows_a, rows_b):
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]
    assert strip(rows_a) == strip(rows_b)


class BrokenPolicy(Policy):
    """A policy that fails in one of a few ways at step ``at``."""

    name = "broken"

    def __init__(self, how: str, at: int = 1):
        self.how, self.at = how, at

    def act(self, obs):
        if obs["t"] < self.at:
            return np.zeros((2, 7))
        if self.how == "nan":
            return np.full((1, 7), np.nan)
        if self.how == "shape":
            return np.zeros(3)
        if self.how == "physics":
            obs["world"].data.qvel[:] = np.nan
            return np.zeros((1, 7))
        raise RuntimeError("the policy crashed")


def test_rollout_is_deterministic():
    for spec, task, steps in ((PolicySpec("random"), "red_cube_on_plate", 8), (PolicySpec("expert"), "push_button", None)):
        a = rollout_episode(spec, task, EVAL_SEED_START + 5, steps, record=True, image_size=SMALL)
        b = rollout_episode(spec, task, EVAL_SEED_START + 5, steps, record=True, image_size=SMALL)
        _same([a.outcome()], [b.outcome()])
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.frames.shape == (a.steps + 1, *SMALL, 3) and a.actions.shape == (a.steps, 7)
    assert a.success and a.reason == "success" and a.reached and a.touched and a.moved_right and not a.moved_wrong


def test_the_expert_through_the_harness_matches_success_rates():
    """The oracle: the same seeds succeed through the evaluation code as in sim.expert's own loop."""
    from minimotovla.sim.expert import success_rates

    tasks = ["red_cube_on_plate", "push_button"]
    r = evaluate(PolicySpec("expert"), tasks, 3, workers=1, record_videos=0, progress=False, image_size=(16, 16))
    for task in tasks:
        seeds = task_seeds(task, 3)
        ok, n, fails = success_rates([task], seeds)[task]
        got = {e["seed"]: e["success"] for e in r["episodes"] if e["task"] == task}
        assert got == {s: s not in fails for s in seeds}
        assert r["tasks"][task]["success"] == ok / n
    assert r["means"]["in_domain"]["tasks"] == ["red_cube_on_plate"]
    assert r["means"]["out_of_domain"]["tasks"] == ["push_button"]
    seed = 1_002_007  # an evaluation seed on which the expert fails (a missed grasp) when this was written
    res = rollout_episode(PolicySpec("expert"), "blue_cube_on_towel", seed, image_size=(16, 16))
    assert res.success == (success_rates(["blue_cube_on_towel"], [seed])["blue_cube_on_towel"][0] == 1)


def test_random_policy_scores_near_zero_on_pick_and_place():
    r = evaluate(PolicySpec("random"), ["red_cube_on_plate", "stack_red_on_yellow"], 2, workers=1,
                 record_videos=0, progress=False, image_size=SMALL)
    assert r["means"]["in_domain"]["success"] == 0.0
    assert all(e["steps"] == 60 and e["reason"] == "time limit" for e in r["episodes"])


def test_two_workers_give_the_same_results_as_one():
    kw = dict(record_videos=0, progress=False, max_steps=6, image_size=SMALL)
    one = evaluate(PolicySpec("random", options={"chunk": 3}), ["push_button"], 2, workers=1, **kw)
    two = evaluate(PolicySpec("random", options={"chunk": 3}), ["push_button"], 2, workers=2, **kw)
    _same(one["episodes"], two["episodes"])
    assert [e["steps"] for e in one["episodes"]] == [6, 6]


def test_broken_policies_and_physics_fail_their_episode_only():
    reasons = {how: rollout_episode(BrokenPolicy(how), "push_button", EVAL_SEED_START, 10, image_size=SMALL)
               for how in ("nan", "shape", "physics", "raise")}
    assert reasons["nan"].reason == "policy: action chunk contains NaN or inf" and reasons["nan"].steps == 2
    assert "shape (3,)" in reasons["shape"].reason
    assert reasons["physics"].reason.startswith("physics: ") and "QVEL" in reasons["physics"].reason
    assert reasons["raise"].reason == "policy: act raised RuntimeError (the policy crashed)"
    assert not any(r.success for r in reasons.values())
    r = evaluate(BrokenPolicy("nan"), ["push_button", "knock_over_can"], 2, workers=1, record_videos=0,
                 progress=False, image_size=SMALL)  # the run goes on: every episode gets its row
    assert len(r["episodes"]) == 4 and r["tasks"]["push_button"]["reasons"] == {"policy: action chunk contains NaN or inf": 2}


def test_chunk_poses_integrate_the_deltas():
    q = np.array([0.2, 0.0, 0.15, 0.0, 0.0, 0.1, 0.0])
    chunk = np.array([[0.01, 0, 0, 0, 0, 0.1, 1.0], [0.01, 0.02, -0.01, 0, 0, 0.1, 0.5], [1.0, 0, 0, 0, 0, 0, 0]])
    p = chunk_poses(q, chunk)
    np.testing.assert_allclose(p[:, :3], [[0.21, 0, 0.15], [0.22, 0.02, 0.14], [0.27, 0.02, 0.14]])  # last one clipped
    np.testing.assert_allclose(p[:, 5], [0.2, 0.3, 0.3])
    np.testing.assert_allclose(p[:, 6], [1.0, 0.5, 0.0])


def test_seed_ranges_are_disjoint_and_checked():
    from minimotovla.train.stage0_data import TRAIN_SEED_START

    all_seeds = [s for t in TASKS for s in task_seeds(t, 24)]
    assert len(set(all_seeds)) == len(all_seeds) and min(all_seeds) == EVAL_SEED_START
    assert max(all_seeds) < VALIDATION_SEED_START and VALIDATION_SEED_END <= TRAIN_SEED_START
    check_eval_seeds(all_seeds, "eval")
    check_eval_seeds([VALIDATION_SEED_START + 3], "val")
    for seeds, split, words in (([999_999], "eval", "below 1,000,000"), ([VALIDATION_SEED_START], "eval", "validation"),
                                ([EVAL_SEED_START], "val", "validation seeds must be"),
                                ([TRAIN_SEED_START], "val", "validation seeds must be")):
        with pytest.raises(BadInput, match=words):
            check_eval_seeds(seeds, split)

    class Trained(Policy):
        used_seeds = {EVAL_SEED_START + 1}

    with pytest.raises(BadInput, match="trained or validated on"):
        prepare(Trained(), ["red_cube_on_plate"], 3)
    prepare(Trained(), ["red_cube_on_plate"], 3, seed_start=EVAL_SEED_START + 100)
    with pytest.raises(BadInput, match="unknown_task"):
        prepare(PolicySpec("expert"), ["unknown_task"], 3)


def test_outputs_parse_and_the_viewer_opens_them(tmp_path):
    import cv2

    from minimotovla.datasets.results import load_predictions
    from minimotovla.viewer.files import open_path

    r = evaluate(PolicySpec("random", options={"chunk": 3}), ["push_button"], 2, workers=1, record_videos=1,
                 out_dir=tmp_path, progress=False, max_steps=7, image_size=SMALL)
    rows = list(csv.DictReader((tmp_path / "episodes.csv").open()))
    assert [int(x["seed"]) for x in rows] == [e["seed"] for e in r["episodes"]] and rows[0]["reason"] == "time limit"
    assert json.loads((tmp_path / "episodes.json").read_text())["episodes"] == r["episodes"]
    summary = read_json(tmp_path / "summary.json")
    assert summary["tasks"]["push_button"]["n"] == 2 and summary["policy"]["kind"] == "random"
    assert summary["git_revision"] and summary["date"] and summary["seeds"]["push_button"] == task_seeds("push_button", 2)
    (rec,) = summary["recorded"]["push_button"]
    video = tmp_path / rec["video"]
    assert video.suffix in (".webm", ".mp4") and video.stat().st_size > 0
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 8  # 7 steps + the first frame
    pred = load_predictions((tmp_path / rec["episode"]).with_suffix(".pred.npz"))
    assert pred["pred_q"].shape == (3, 3, 7) and list(pred["steps"]) == [0, 3, 6]
    cat = open_path(tmp_path / "rollouts")
    assert cat.kind == "results" and cat.groups == ["random"] and len(cat.episodes()) == 1
    assert "predicted actions" in cat.recording().layers


# ------------------------------------------------------------------ the command line
BAD = [  # (command line after "evaluate", what the error line must contain)
    ("expert --tasks red_cube_on_plate,fly", "unknown task"),
    ("expert --episodes 0", "--episodes must be an integer in 1..10,000"),
    ("expert --episodes 10001", "--episodes"),
    ("expert --workers 0", "--workers must be an integer in 1..64"),
    ("expert --worlds 0", "--worlds must be an integer in 1..256"),
    ("expert --seed-start 999000", "evaluation seeds must be in 1,000,000"),
    ("expert --split val --seed-start 1000000", "validation seeds must be"),
    ("nope.pt", "not found"),
    ("corrupt.pt", "corrupt"),
    ("expert --out afile", "is not a folder"),
]


def _cli(root: Path, line: str):
    env = {**os.environ, "MINIMOTOVLA_HOME": str(root / "home"), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("MINIMOTOVLA_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "minimotovla", "evaluate", *line.split()], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def test_cli_bad_input_is_one_error_line_before_any_work(tmp_path):
    (tmp_path / "afile").write_text("a plain file")
    (tmp_path / "corrupt.pt").write_bytes(b"not a checkpoint at all")
    with ThreadPoolExecutor(2) as pool:
        procs = list(pool.map(lambda row: _cli(tmp_path, row[0]), BAD))
    for (line, expect), p in zip(BAD, procs):
        lines = [x for x in p.stderr.splitlines() if x.strip()]
        assert p.returncode == 2, f"{line!r}: exit {p.returncode}\n{p.stderr}"
        assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], f"{line!r}: {p.stderr}"
    assert not (tmp_path / "home" / "evaluate").exists()
    assert (tmp_path / "afile").read_text() == "a plain file"


def test_cli_runs_and_prints_the_table(tmp_path):
    p = _cli(tmp_path, "expert --tasks push_button --episodes 1 --workers 1 --videos 1 --no-progress")
    assert p.returncode == 0, p.stderr
    out = tmp_path / "home" / "evaluate" / "expert"
    assert "push_button" in p.stdout and "100.0 ±  0.0%" in p.stdout and str(out) in p.stdout
    assert (out / "summary.json").is_file() and list((out / "rollouts" / "expert").glob("ep_*.npz"))


def test_experiment_cli_refuses_bad_settings_before_any_work(tmp_path):
    import subprocess
    import sys

    for args, needle in [(["--variants", "pi0,nope"], "unknown variant"), (["--seeds", "0,x"], "--seeds"),
                         (["--fractions", "1.5"], "--fractions"), (["--episodes", "0"], "--episodes")]:
        r = subprocess.run([sys.executable, "-m", "minimotovla", "experiment", "--preset", "tiny",
                            "--out", str(tmp_path / "exp"), *args], capture_output=True, text=True, timeout=120,
                           env={**__import__("os").environ, "MINIMOTOVLA_HOME": str(tmp_path / "home")})
        assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "exp").exists() and not (tmp_path / "home" / "checkpoints").exists()


def test_the_report_reads_only_the_runs_of_its_own_setting(tmp_path):
    """Run folders seed<k>[_labeled<f>][<tag>]: the paper's runs, step settings and boxes runs never mix."""
    from dataclasses import replace

    from minimotovla.evaluate.experiment import experiment_config
    from minimotovla.evaluate.experiment_report import _load_runs, run_tag

    cfg = experiment_config("tiny")
    want = {  # tag: (its config, {key: run folders})
        "": (cfg, {"main": ["seed0", "seed1"], 0.5: ["seed0_labeled0.5"]}),
        "_boxes": (replace(cfg, boxes=True), {"main": ["seed0_boxes"], 0.5: ["seed0_labeled0.5_boxes"]}),
        "_steps10-preset": (replace(cfg, steps1=10), {"main": ["seed0_steps10-preset"]}),
        "_steps10-preset_boxes": (replace(cfg, steps1=10, boxes=True), {"main": ["seed0_steps10-preset_boxes"]})}
    for name in [n for _, runs in want.values() for v in runs.values() for n in v] + ["expert"]:
        folder = tmp_path / "runs" / ("expert/seed0" if name == "expert" else f"pi0/{name}")
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps({"name": name, "tasks": {}, "means": {}}))
    for tag, (c, runs) in want.items():
        assert run_tag(c) == tag
        got = _load_runs(tmp_path, tag)
        assert {k: sorted(s["name"] for s in v) for k, v in got["pi0"].items()} == runs, tag
        assert got["expert"]["main"][0]["name"] == "expert"                       # reference rows in every report


def test_efficiency_plot_puts_each_run_at_the_demos_stage2_kept(tmp_path):
    """x of a data-efficiency point = the training episodes per task that ``keep_fraction`` really kept."""
    from types import SimpleNamespace

    from minimotovla.datasets.stage2 import keep_fraction
    from minimotovla.evaluate.experiment_report import efficiency_plot

    n, tasks = 135, ["a", "b"]                                       # training episodes per task, + 1 val each
    instr = [t for t in tasks for _ in range(n + 1)]
    val = np.array([i % (n + 1) == n for i in range(len(instr))])
    for f in (0.25, 0.5, 1 / 135, 1e-4):
        ds = SimpleNamespace(paths=instr, instructions=instr, seeds=np.arange(len(instr)), val_episode=val,
                             index=np.stack([np.arange(len(instr)), np.zeros(len(instr), int)], 1))
        keep_fraction(ds, f)
        kept = len({e for e in ds.index[:, 0] if instr[e] == "a" and not val[e]})
        summary = {"means": {"in_domain": {"success": 0.5, "se": 0.1}}}
        pts = efficiency_plot({"pi0": {f: [summary], "main": [summary, summary]}}, tmp_path / "e.png", n)["pi0"]
        assert [p["demos_per_task"] for p in pts] == [kept, n], f
        assert pts[1]["seeds"] == 2 and pts[0]["mean"] == 0.5
    assert (tmp_path / "e.png").stat().st_size > 5000


def test_a_fresh_subset_per_training_seed_keeps_as_many_training_demos_and_the_validation_whole():
    """``keep_fraction(..., seed)``: per task the same number of training episodes as the first-by-seed subset,
    drawn anew per training seed (the same seed: the same subset), the validation episodes all kept."""
    from types import SimpleNamespace

    from minimotovla.datasets.stage2 import keep_fraction, kept_episodes

    n, tasks = 40, ["a", "b"]
    instr = [t for t in tasks for _ in range(n + 2)]
    val = np.array([i % (n + 2) >= n for i in range(len(instr))])

    def kept(seed):
        ds = SimpleNamespace(paths=instr, instructions=instr, seeds=np.arange(len(instr))[::-1].copy(),
                             val_episode=val, index=np.stack([np.arange(len(instr)), np.zeros(len(instr), int)], 1))
        keep_fraction(ds, 0.25, seed)
        return {e for e in ds.index[:, 0]}

    first, s0, s1, again = kept(None), kept(0), kept(1), kept(0)
    for subset in (first, s0, s1):
        assert set(np.flatnonzero(val)) <= subset                                  # validation whole
        for t in tasks:
            assert sum(instr[e] == t and not val[e] for e in subset) == kept_episodes(n, 0.25) == 10
    seeds = np.arange(len(instr))[::-1]
    assert {e for e in first if not val[e]} == {e for t in tasks for e in sorted(
        (e for e in range(len(instr)) if instr[e] == t and not val[e]), key=lambda e: seeds[e])[:10]}
    assert s0 == again and s0 != s1 and s0 != first


def test_a_second_experiment_call_does_not_train_references_it_has_evaluated(tmp_path, monkeypatch):
    """A report folder whose privileged summary is there (say, copied from a committed report) needs no
    privileged checkpoint: nothing is trained; a damaged summary is trained and evaluated again."""
    from minimotovla.evaluate import experiment as ex

    calls = []
    monkeypatch.setattr(ex, "ensure_privileged", lambda preset, seed, root=None: calls.append(seed) or "ckpt")
    monkeypatch.setattr(ex, "evaluate_once", lambda out, spec, *a, **k: calls.append(str(out.name)))
    cfg = ex.experiment_config("tiny", seeds=(0, 1), references=("privileged",))
    (tmp_path / "runs/privileged/seed0").mkdir(parents=True)
    (tmp_path / "runs/privileged/seed0/summary.json").write_text(json.dumps({"row": "privileged", "tasks": {}, "means": {}}))
    (tmp_path / "runs/privileged/seed1").mkdir(parents=True)
    (tmp_path / "runs/privileged/seed1/summary.json").write_text("{truncated")
    ex.run_references(cfg, "tiny", tmp_path)
    assert calls == [1, "seed1"]


def test_the_data_efficiency_report_rebuilds_from_summaries_without_checkpoints(tmp_path):
    """The committed summaries alone (checkpoints gone, as on a fresh clone) rebuild the plot: the main runs'
    ``labeled_per_task`` gives x; without it and without the checkpoint, one clear error."""
    import pytest

    from minimotovla.evaluate.experiment_report import _demos_per_task
    from minimotovla.utils import BadInput

    gone = str(tmp_path / "no_such_checkpoint.pt")
    main = {"checkpoint": gone, "means": {"in_domain": {"success": 0.5, "se": 0.1}}}
    assert _demos_per_task({"pi0": {"main": [dict(main, labeled_per_task=135)]}}) == 135
    with pytest.raises(BadInput, match="labeled_per_task"):
        _demos_per_task({"pi0": {"main": [main]}})
    assert _demos_per_task({"expert": {"main": [main]}}) == 1.0                     # no trained row: no plot anyway


def test_a_report_without_fractions_needs_no_demos_per_task(tmp_path):
    """``--fractions none``: the report is written even when the main runs' summaries carry no
    ``labeled_per_task`` and their checkpoints are gone (only the efficiency plot needs it)."""
    from minimotovla.evaluate.experiment import experiment_config
    from minimotovla.evaluate.experiment_report import write_report

    cell = {"success": 0.5, "se": 0.1, "n": 4, "reached": 1.0, "touched": 1.0, "grasped": 0.5, "moved_right": 0.5,
            "moved_wrong": 0.0}
    summary = {"row": "pi0 (B)", "seed": 0, "checkpoint": str(tmp_path / "gone.pt"),
               "tasks": {t: dict(cell) for t in TASKS}, "means": {"in_domain": cell, "out_of_domain": cell}}
    (tmp_path / "runs/pi0/seed0").mkdir(parents=True)
    (tmp_path / "runs/pi0/seed0/summary.json").write_text(json.dumps(summary))
    write_report(tmp_path, experiment_config("tiny", fractions=(), references=()), "tiny")
    assert "pi0 (B)" in (tmp_path / "table.md").read_text() and not (tmp_path / "data_efficiency.png").exists()


def test_the_transfer_report_writes_its_contrasts_from_the_episodes(tmp_path):
    """With the rows of a primary contrast run, the report adds ``contrasts.md`` and ``results.json: contrasts``,
    computed from the runs' ``episodes.csv``; without the control no contrast is complete and none is written."""
    from dataclasses import replace

    from transfer_fakes import fake_transfer_runs

    from minimotovla.evaluate.experiment import experiment_config
    from minimotovla.evaluate.experiment_report import write_report

    cfg = experiment_config("transfer", seeds=(0, 1), fractions=(), references=())
    fake_transfer_runs(tmp_path, cfg)
    write_report(tmp_path, cfg, "transfer")
    res = json.loads((tmp_path / "results.json").read_text())["contrasts"]
    human = res["primary"][0]
    assert human["name"] == "human-video transfer" and human["mean"] == pytest.approx((1 + 0.5 + 0.5) / 3)
    assert [d["diff"] for d in human["differences"]] == pytest.approx([0.5 / 3, 0.5 / 3])
    assert "MotoVLA (R + H), new tasks' videos left out" in (tmp_path / "contrasts.md").read_text()
    import shutil

    shutil.rmtree(tmp_path / "runs" / "motovla-rh-lto")
    (tmp_path / "contrasts.md").unlink()
    write_report(tmp_path, replace(cfg, variants=cfg.variants[:3]), "transfer")
    assert not (tmp_path / "contrasts.md").exists() and "contrasts" not in json.loads(
        (tmp_path / "results.json").read_text())


def test_the_runtime_is_logged_before_the_report_and_a_damaged_log_is_kept(tmp_path, monkeypatch):
    """A report that fails (say, a plot that needs a missing file) keeps the call's wall time in runtime.json;
    a runtime.json that is not a JSON list is one clear error and is left byte for byte as it was."""
    from minimotovla.evaluate import experiment as ex
    from minimotovla.evaluate import experiment_report

    def failing_report(*a, **k):
        raise BadInput("the report failed")

    monkeypatch.setattr(experiment_report, "write_report", failing_report)
    cfg = ex.experiment_config("tiny", variants=(), seeds=(), fractions=(), references=())
    with pytest.raises(BadInput, match="the report failed"):
        ex.run_experiment("tiny", tmp_path, cfg=cfg)
    rows = read_json(tmp_path / "runtime.json")
    assert len(rows) == 1 and rows[0]["preset"] == "tiny" and rows[0]["seconds_this_call"] >= 0
    (tmp_path / "runtime.json").write_text('{"not": "a list"}')
    with pytest.raises(BadInput, match="not a readable JSON list"):
        ex.run_experiment("tiny", tmp_path, cfg=cfg)
    assert (tmp_path / "runtime.json").read_text() == '{"not": "a list"}'


def test_the_transfer_experiments_and_the_demos_scenes_are_blocks_no_committed_summary_used():
    """The final table's evaluation seeds (``EXPERIMENT["transfer"].seed_start``) against every seed list of every
    committed result file."""
    import glob
    import json as js

    from minimotovla.evaluate.experiment import experiment_config
    from minimotovla.evaluate.seeds import check_eval_seeds, task_seeds
    from minimotovla.sim import TASKS

    cfg = experiment_config("transfer")
    block = {s for t in TASKS for s in task_seeds(t, cfg.episodes, "eval", cfg.seed_start)}
    check_eval_seeds(block, "eval")                                                # inside the evaluation range
    used = set()

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k == "seeds" and isinstance(v, dict):
                    used.update(s for seeds in v.values() if isinstance(seeds, list) for s in seeds if isinstance(s, int))
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
    root = Path(__file__).resolve().parents[1] / "results"
    final = [root / "experiment" / "transfer", root / "experiment" / "transfer_noboxes"]  # the final run's rows,
    for path in glob.glob(str(root / "**" / "*.json"), recursive=True):                # with boxes and without
        if not any(f in Path(path).parents for f in final):
            walk(js.loads(Path(path).read_text()))
    assert len(used) > 500 and not block & used                                  # 748 distinct seeds on 2026-12-24
    used.clear()
    for path in (p for f in final for p in f.glob("runs/*/*/summary.json")):
        walk(js.loads(path.read_text()))
    assert used <= block                                                         # the final runs: the block alone
    from minimotovla.demo_views import SHIPPED, SHIPPED_SEED_START

    n = max(e for e, _ in SHIPPED.values())                                      # the demo's shipped-policy scenes
    demo = {s for t in TASKS for s in task_seeds(t, n, "eval", SHIPPED_SEED_START)}
    used.clear()
    for path in glob.glob(str(root / "**" / "*.json"), recursive=True):
        walk(js.loads(Path(path).read_text()))
    assert not demo & (used | block)                                             # fresh scenes, every time


def test_the_caption_outline_stays_under_its_letters():
    """The instruction's black outline covers the white letters and ends where they end: a thicker outline stroke
    spaced its letters wider than the white ones, which then drifted apart along a long line."""
    from minimotovla.evaluate.video import _text

    img = np.full((30, 320, 3), 128, np.uint8)
    _text(img, "stack the red cube on the yellow cube", 4, 20)
    white, black = (img > 200).all(-1), (img < 40).all(-1)
    cols_w, cols_b = np.flatnonzero(white.any(0)), np.flatnonzero(black.any(0))
    assert len(cols_w) and len(cols_b)
    assert abs(cols_b.max() - cols_w.max()) <= 2 and abs(cols_b.min() - cols_w.min()) <= 2
    near = np.zeros_like(black)                       # every white pixel has its outline within a pixel
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(black, dy, 0), dx, 1)
    edge = white & ~np.roll(white, 1, 1)              # white pixels whose left neighbour is not white
    assert near[edge].mean() > 0.9
