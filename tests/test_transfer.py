"""The cross-embodiment probe (evaluate/transfer.py) on the tiny preset.

References: the probe's scenes against the seed ranges of evaluate/seeds.py and the datasets' seeds;
the constant-position baseline against the mean length of the true changes, computed from the
lifted clouds by hand; which videos show a task against the task table; a second run against the
first (nothing recorded again)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from minimotovla.evaluate import transfer as tr
from minimotovla.evaluate.seeds import task_seeds
from minimotovla.train.variants import VARIANTS

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("push_button", "knock_over_can")


@pytest.fixture(scope="module")
def probed(tiny_datasets, tmp_path_factory):
    """(home, stage-1 checkpoint of MotoVLA (R + H), report) of one probe on two tasks."""
    from minimotovla.train.stage0 import train_stage0
    from minimotovla.train.stage1 import train_stage1

    home = Path(tiny_datasets).parents[1]
    torch.set_num_threads(1)
    train_stage0("tiny", root=home, progress=False)
    ckpt = train_stage1("tiny", "motovla-rh", seed=5, steps=2, root=home, progress=False)["path"]
    out = tmp_path_factory.mktemp("transfer")
    return home, ckpt, tr.run_transfer([ckpt], out, episodes=1, samples=4, root=home, tasks=TASKS), out


def test_probe_scenes_are_validation_scenes_no_dataset_uses(probed, tiny_datasets):
    home, _, _, _ = probed
    data_seeds = {r["seed"] for d in ("labeled", "unlabeled", "human")
                  for r in json.loads((Path(tiny_datasets) / d / "manifest.json").read_text())["episodes"]}
    for emb in tr.EMBODIMENTS:
        rows = json.loads((tr.probe_root("tiny", home) / "episodes" / emb / "manifest.json").read_text())["episodes"]
        assert {r["task"] for r in rows} == set(tr.probe_tasks(emb, TASKS))         # the hand has no can to knock
        for r in rows:
            assert r["seed"] in task_seeds(r["task"], 4, "val") and r["seed"] not in data_seeds
            assert r["embodiment"] == emb


def test_scores_baseline_and_what_stage_1_saw(probed):
    home, ckpt, report, out = probed
    from minimotovla.datasets.stage1 import make_batch
    from minimotovla.train.runs import load_run, model_from_run

    c = report["checkpoints"][0]
    assert set(c["scores"]) == {"robot", "human"} and set(c["scores"]["human"]) == {"push_button"}
    assert c["scores"]["robot"]["push_button"]["seen_as"] == "human"     # (R + H) saw the button pressed by a hand
    assert c["scores"]["robot"]["knock_over_can"]["seen_as"] == "robot"
    assert tr.seen_as(VARIANTS["motovla-r"], "push_button") == "-" and tr.seen_as(VARIANTS["motovla-rh"],
                                                                                    "red_cube_in_cup") == "-"
    cfg = model_from_run(load_run(ckpt), ckpt)[0].cfg
    ds = tr.probe_data("tiny", VARIANTS["motovla-rh"], "robot", TASKS, 1, cfg.vlm.vision.image_size,
                       cfg.predictor.n_points, home)
    rows = tr.task_rows(ds, "push_button", 4)
    b = make_batch(ds, rows)
    by_hand = 1000 * np.linalg.norm(b["target"].numpy(), axis=-1)[b["mask"].numpy()].mean()   # no change predicted
    r = c["scores"]["robot"]["push_button"]
    assert r["samples"] == len(rows) and r["constant_position_mm"] == pytest.approx(by_hand, rel=1e-5)
    assert np.isfinite(r["model_expected_mm"]) and tr.ratio(r) > 0
    md = (out / "transfer.md").read_text()
    assert md.count("| 5 | robot | push_button |") == md.count("| 5 | human | push_button |") == 1   # one per checkpoint
    assert {p.name for p in out.glob("*.png")} == {"transfer_robot.png", "transfer_human.png"}
    pc = next(pc for pc in ds.clouds if pc.task == "push_button")
    gt = pc.points_gt if pc.points_gt is not None else pc.points
    speed = 1000 * np.mean([np.linalg.norm(gt[t + 1] - gt[t], axis=1).mean() for t in range(pc.T - 1)])
    assert r["motion"] == pytest.approx({"episodes": 1, "steps": pc.T, "speed_mm_per_step": speed,
                                         "valid_fraction": pc.valid.mean()}, rel=1e-6)
    two = {"checkpoints": [c, {**c, "seed": 6, "scores": {"robot": {"push_button": {**r, "model_expected_mm": 0.0}}}}]}
    mean, se, n = tr.summary(two)[("MotoVLA (R + H)", "robot")]["push_button"]
    assert n == 2 and mean == pytest.approx(tr.ratio(r) / 2) and se == pytest.approx(tr.ratio(r) / 2)  # std/sqrt(2)


def test_a_second_probe_records_and_lifts_nothing_again(probed):
    home, ckpt, _, _ = probed
    base = tr.probe_root("tiny", home)
    files = sorted(base.rglob("*.npz"))
    stamps = [p.stat().st_mtime_ns for p in files]
    tr.run_transfer([ckpt], base.parent / "again", ("robot",), episodes=1, samples=2, root=home, tasks=TASKS)
    assert sorted(base.rglob("*.npz")) == files and [p.stat().st_mtime_ns for p in files] == stamps


def _cli(*args, home=None):
    env = {**os.environ, "MINIMOTOVLA_HOME": str(home)} if home else os.environ
    return subprocess.run([sys.executable, "-m", "minimotovla", "transfer", *args], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)


def test_the_command_refuses_bad_input_with_one_line(probed, tmp_path):
    home, ckpt, _, _ = probed
    from minimotovla.train.stage2 import train_stage2

    stage2 = train_stage2("tiny", "pi0", seed=5, steps=1, root=home, progress=False)["path"]
    for args, msg in (((str(stage2),), "stage-2 checkpoint"), ((str(tmp_path / "none.pt"),), ""),
                      ((str(ckpt), "--tasks", "fly"), "unknown task 'fly'"),
                      ((str(ckpt), "--embodiments", "robot,cat"), "--embodiments"),
                      ((str(ckpt), "--episodes", "0"), "--episodes")):
        r = _cli(*args, "--out", str(tmp_path / "out"), home=home)
        assert r.returncode == 2 and r.stderr.startswith("error:") and msg in r.stderr, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "transfer.json").exists()


def test_graft_takes_every_weight_of_stage_2_but_stage_1s_io(probed):
    """After the graft the Predictor's transformer and the VLM are the stage-2 run's, bit for bit, and the
    point encoder/decoder stage 1's; a stage-1 file is refused as the stage-2 run."""
    from minimotovla.train.runs import load_run, model_from_run
    from minimotovla.train.stage2 import train_stage2
    from minimotovla.utils import BadInput

    home, ckpt, _, _ = probed
    stage2 = train_stage2("tiny", "motovla-rh", seed=5, steps=1, root=home, progress=False)["path"]
    model, _ = model_from_run(load_run(ckpt), ckpt)
    io_before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("predictor.io.")}
    trunk_before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("predictor.blocks.")}
    run = tr.graft(model, stage2)
    theirs = run["best"] if run.get("best") else run["model"]
    for k, v in model.state_dict().items():
        ref = io_before[k] if k.startswith("predictor.io.") else theirs[k]
        assert torch.equal(v, ref), k
    assert any(not torch.equal(trunk_before[k], theirs[k]) for k in trunk_before)    # the graft changed weights
    with pytest.raises(BadInput, match="stage-1 checkpoint, not a stage2.pt"):
        tr.graft(model, ckpt)
    with pytest.raises(BadInput, match="one stage-2 run per stage-1 checkpoint"):
        tr.run_transfer([ckpt, ckpt], home / "x", after=[stage2], root=home)


def test_a_paced_stage1_is_probed_on_the_hand_at_its_pace_and_reported_as_its_own_row(probed, monkeypatch):
    """A ``--human-pace 1.5`` run: the hand's probe videos read at 1.5 frames per step (as that stage 1 read
    them), the robot's as recorded; its row is not averaged with the unpaced run's."""
    from minimotovla.datasets import stage1 as d1
    from minimotovla.train.stage1 import train_stage1

    home, ckpt, _, out = probed
    paced = train_stage1("tiny", "motovla-rh", seed=5, steps=2, root=home, progress=False, human_pace=1.5)["path"]
    paces, load = [], d1.load_stage1
    monkeypatch.setattr(d1, "load_stage1", lambda *a, name=None: paces.append((name, a[2].pace)) or load(*a, name=name))
    report = tr.run_transfer([ckpt, paced], out / "paced", episodes=1, samples=4, root=home, tasks=TASKS)
    assert paces == [("robot", 1.0), ("human", 1.0), ("robot", 1.0), ("human", 1.5)]
    assert [c["display"] for c in report["checkpoints"]] == ["MotoVLA (R + H)", "MotoVLA (R + H), human pace 1.5"]
    assert {row for row, _ in tr.summary(report)} == {"MotoVLA (R + H)", "MotoVLA (R + H), human pace 1.5"}


def test_a_cotraining_run_is_read_through_the_point_io_it_trained_in_stage_2(probed):
    """Co-training keeps the point loss in stage 2, so its stage-2 point IO set is the one its network was trained
    with: the graft takes it (every weight of the run, the action IO aside); its row says so."""
    from minimotovla.train.runs import load_run, model_from_run
    from minimotovla.train.stage2 import train_stage2

    home, ckpt, _, out = probed
    stage2 = train_stage2("tiny", "cotrain", seed=5, steps=2, root=home, progress=False)["path"]
    model, _ = model_from_run(load_run(ckpt), ckpt)
    before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("predictor.io.")}
    run = tr.graft(model, stage2)
    theirs = run["best"] if run.get("best") else run["model"]
    assert run["io_from"] == "stage 2"
    for k, v in model.state_dict().items():
        assert torch.equal(v, theirs[k]), k
    assert any(not torch.equal(before[k], theirs[k]) for k in before)        # stage 2 moved the point IO
    report = tr.run_transfer([ckpt], out / "cotrain", ("robot",), episodes=1, samples=2, root=home, tasks=TASKS,
                             after=[stage2])
    assert report["checkpoints"][0]["display"] == "co-training after stage 2 (its point IO)"


def test_onset_is_where_the_points_first_move_5_mm_and_the_sensitivity_is_the_swap_ratio(probed):
    home, ckpt, report, out = probed
    from minimotovla.train.runs import load_run, model_from_run

    cfg = model_from_run(load_run(ckpt), ckpt)[0].cfg
    ds = tr.probe_data("tiny", VARIANTS["motovla-rh"], "human", ["push_button"], 1, cfg.vlm.vision.image_size,
                       cfg.predictor.n_points, home)
    pc = next(pc for pc in ds.clouds if pc.task == "push_button")
    gt = pc.points_gt if pc.points_gt is not None else pc.points
    far = [1000 * np.linalg.norm(gt[t] - gt[0], axis=1).mean() for t in range(pc.T)]   # by hand, every frame
    on = tr.onset_frame(pc)
    assert far[on] > tr.ONSET_MM and max(far[:on]) <= tr.ONSET_MM
    rows = tr.onset_rows(ds, "push_button")
    assert len(rows) and all(on - 1 <= f <= on + 1 for _, f, _ in rows)
    r = report["checkpoints"][0]["scores"]["human"]["push_button"]["onset"]
    assert r["sensitivity"] == pytest.approx(r["swapped_instruction_expected_mm"] / r["model_expected_mm"])
    assert "instruction sensitivity at onset" in (out / "transfer.md").read_text()


def test_onset_share_draws_the_early_samples_that_often(probed):
    """A sampler with ``onset_share`` s draws a sample at or before its episode's motion onset with probability
    s + (1 - s) x (their share), counted over many draws; with s = 0 the draw is the uniform one, unchanged."""
    from minimotovla.datasets.stage1 import EARLY_AFTER, Stage1Sampler, early_samples, onset_frame
    from minimotovla.train.runs import load_run, model_from_run

    home, ckpt, _, _ = probed
    cfg = model_from_run(load_run(ckpt), ckpt)[0].cfg
    ds = tr.probe_data("tiny", VARIANTS["motovla-rh"], "robot", list(TASKS), 1, cfg.vlm.vision.image_size,
                       cfg.predictor.n_points, home)
    split = "train" if len(ds.split_index("train")) else "val"
    uniform = Stage1Sampler([ds], split=split)
    rows = uniform.rows[0]
    early = early_samples(ds, rows)
    for (e, f, _), is_early in zip(rows, early):  # the definition, by hand
        on = onset_frame(ds.clouds[e], truth=False)
        assert is_early == (on is not None and f < on + EARLY_AFTER)
    assert 0 < early.mean() < 0.5
    same = Stage1Sampler([ds], split=split, onset_share=0.0)
    assert uniform.draw_index(50, np.random.default_rng(3)) == same.draw_index(50, np.random.default_rng(3))
    s, n = 0.5, 4000
    drawn = [i for _, i in Stage1Sampler([ds], split=split, onset_share=s).draw_index(n, np.random.default_rng(0))]
    want = s + (1 - s) * early.mean()
    assert abs(early[drawn].mean() - want) < 4 * np.sqrt(want * (1 - want) / n)


def test_swap_task_names_another_object_the_scene_has():
    """``swap_task``: the next task in the table whose objects are all there and whose object is another one."""
    from minimotovla.sim.boxes import swap_task
    from minimotovla.sim.tasks import TASKS as TABLE

    names = list(TABLE)
    assert swap_task("red_cube_on_plate", set(TABLE["green_cube_in_basket"].objects) | {"red_cube", "plate"}) \
        == "green_cube_in_basket"
    assert swap_task("red_cube_on_plate", {"red_cube", "plate", "cup"}) == "red_cube_on_plate"   # the cube again only
    assert swap_task("red_cube_on_plate", {"red_cube", "plate", "button"}) == "push_button"
    every = {o for t in TABLE.values() for o in t.objects}
    for name in names:                                                  # all there: the next with another object
        nxt = swap_task(name, every)
        later = names[names.index(name) + 1:] + names[:names.index(name)]
        assert nxt == next(t for t in later if TABLE[t].obj != TABLE[name].obj)


def test_a_boxes_stage1_is_probed_with_the_boxes_of_a_task_its_scene_allows(probed):
    """A stage 1 that reads box centres: the probe's samples carry g, and the swapped instruction is another task
    whose objects are on the table in that very frame (the rendered segmentation shows them), with its own g."""
    from minimotovla.datasets.boxes import point_pixels
    from minimotovla.datasets.episode import load_episode
    from minimotovla.datasets.stage1 import Stage1Stats, make_batch
    from minimotovla.sim.boxes import BOX_OBJECTS, on_table, swap_task, task_box
    from minimotovla.sim.scene import FLOOR_Z
    from minimotovla.sim.tasks import TASKS as TABLE
    from minimotovla.train.offline import swapped_batch
    from minimotovla.train.runs import load_run, model_from_run, recorded_variant
    from minimotovla.train.stage1 import train_stage1

    home, _, _, _ = probed
    path = train_stage1("tiny", "motovla-r", seed=5, steps=2, root=home, progress=False, stage1_boxes=True)["path"]
    ckpt = load_run(path)
    var = recorded_variant(ckpt)
    assert var.stage1_boxes
    model, _ = model_from_run(ckpt, path)
    ds = tr.probe_data("tiny", var, "robot", list(TASKS), 1, model.cfg.vlm.vision.image_size,
                       model.cfg.predictor.n_points, home)
    assert ds.centres is not None and len(ds.centres) == len(ds.clouds)
    rows = ds.index[:: max(1, len(ds.index) // 6)]
    b = make_batch(ds, rows)
    stats = Stage1Stats.from_dict(ckpt["stats"])
    words, state = swapped_batch(ds, rows, b, stats)
    for (e, f, _b), w, s in zip(rows, words, state):
        ep = load_episode(ds.episode_paths[e])
        there = on_table(ds.centres[e][f])
        parked = {n for n in BOX_OBJECTS if ep.body_pos[f, ep.body_names.index(n), 2] < FLOOR_Z + 0.2}
        assert there == set(BOX_OBJECTS) - parked and set(TABLE[ep.task].objects) <= there
        other = swap_task(ep.task, there)
        assert w == TABLE[other].instruction and set(TABLE[other].objects) <= there
        assert other == ep.task or TABLE[other].obj != TABLE[ep.task].obj
        g, uv = task_box(ds.centres[e][f], other), point_pixels(ds, e, f, _b, model.cfg.predictor.n_points)
        way = (np.concatenate([g[None, :2] - uv, g[None, 2:] - uv], 1) / 0.25)      # (n, 4): towards the other's boxes
        valid = b["valid_prev"][list(map(tuple, rows)).index((e, f, _b))].numpy()
        np.testing.assert_allclose(s[:, 6:].numpy(), way * valid[:, None], atol=1e-5)
    plain = tr.probe_data("tiny", recorded_variant(load_run(probed[1])), "robot", list(TASKS), 1,
                          model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, home)
    assert plain.centres is not None and not plain.box_state and "g" not in make_batch(plain, rows)
    assert swapped_batch(plain, rows, make_batch(plain, rows), stats)[0] == words     # the same swap, words only
    report = tr.probe_checkpoint(path, ("robot",), 1, 4, home, tasks=TASKS)
    assert report["display"].endswith(", boxes")
    assert all("swapped_instruction_expected_mm" in r for r in report["scores"]["robot"].values())
