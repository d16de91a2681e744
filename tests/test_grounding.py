"""Boxes in the state (train/grounding.py): the detector's answers, filling, and a run that uses them."""
from pathlib import Path

import numpy as np
import pytest
import torch

from minimotovla.train import grounding
from minimotovla.utils import BadInput


def _fake_answers(tok, boxes):
    """greedy_answers stand-in: answer prompt k with the location tokens of ``boxes[k]`` (bins) or nothing."""
    def answers(vlm, tok_, images, prompts, max_new, batch=64):
        assert max_new == 4 and len(images) == len(prompts)
        return [[] if boxes[k] is None else [tok.loc0 + b for b in boxes[k]] for k in range(len(prompts))]
    return answers


def test_centres_are_the_answered_boxes_and_missing_or_absent_ones_are_marked(tok, monkeypatch):
    n = tok.n_loc
    boxes = [(0, 0, n - 1, n - 1), (10, 20, 30, 40), None]     # plate task: cube, plate; then a can with no box
    monkeypatch.setattr(grounding, "greedy_answers", _fake_answers(tok, boxes))
    g = grounding.detect_centres(None, tok, torch.zeros(2, 3, 8, 8),
                                 ["put the red cube on the plate", "knock over the can"])
    np.testing.assert_allclose(g[0], [0.5, 0.5, (10 + 30 + 1) / 2 / n, (20 + 40 + 1) / 2 / n])
    assert np.isnan(g[1, :2]).all() and (g[1, 2:] == 0.5).all()          # not found; the can task has no target
    with pytest.raises(BadInput):
        grounding.detect_centres(None, tok, torch.zeros(1, 3, 8, 8), ["fly to the moon"])


def test_fill_keeps_the_last_centre_found():
    nan = np.nan
    g = np.array([[nan, nan, 0.2, 0.3], [0.1, 0.1, nan, nan], [nan, nan, nan, nan]])
    np.testing.assert_allclose(grounding.fill_missing(g), [[0.5, 0.5, 0.2, 0.3], [0.1, 0.1, 0.2, 0.3],
                                                           [0.1, 0.1, 0.2, 0.3]])
    np.testing.assert_allclose(grounding.fill_missing(g[2:], last=[0.9, 0.8, 0.7, 0.6]), [[0.9, 0.8, 0.7, 0.6]])
    np.testing.assert_allclose(grounding.normalise([[0.5, 0.75, 0.25, 1.0]]).numpy(), [[0, 1, -1, 2]])


def test_a_boxes_run_keeps_its_detector_and_its_policy_puts_the_centres_in_the_state(tiny_datasets, tmp_path,
                                                                                   monkeypatch):
    import shutil

    from minimotovla.datasets.episode import load_episode
    from minimotovla.evaluate.rollout import rollout_episode
    from minimotovla.train import stage2 as s2
    from minimotovla.train.policy import load_policy
    from minimotovla.train.runs import load_run
    from minimotovla.train.stage0 import train_stage0

    home = tmp_path / "home"
    shutil.copytree(tiny_datasets, home / "datasets" / "tiny")
    torch.set_num_threads(1)
    vlm = train_stage0("tiny", root=home, progress=False, evaluate=False)
    out = s2.train_stage2("tiny", "pi0", root=home, steps=2, boxes=True, progress=False)
    ckpt = load_run(out["path"])
    assert ckpt["settings"]["boxes"] and ckpt["config"]["predictor"]["proprio_dim"] == 7 + grounding.N_BOX
    assert ckpt["settings"]["box_labels"] == "simulator"                 # the default: true centres in training
    ds = out["data"]
    assert all(np.array_equal(g, grounding.projected_centres(load_episode(p))) for g, p in zip(ds.boxes, ds.paths))
    stage0 = torch.load(home / "checkpoints" / "tiny" / "stage0.pt", map_location="cpu", weights_only=True)
    assert all(torch.equal(ckpt["detector"][k], v) for k, v in stage0["model"].items())   # the stage-0 VLM itself
    assert vlm is not None
    seen = []
    real = grounding.detect_centres
    monkeypatch.setattr(grounding, "detect_centres", lambda *a: seen.append(a[3]) or real(*a))
    pol = load_policy(out["path"])
    r = rollout_episode(pol, "red_cube_on_plate", 1_000_000, max_steps=8)
    assert r.steps == 8 and seen and seen[0] == ["put the red cube on the plate"] and pol.last_boxes.shape == (4,)
    calls, states = len(seen), []
    true = load_policy(out["path"], boxes_from="simulator")             # the ceiling: no detector, the true centres
    monkeypatch.setattr(true.model, "sample", lambda *a, **k: states.append(a[3]) or torch.zeros(1, 4, 7))
    rollout_episode(true, "red_cube_on_plate", 1_000_000, max_steps=4)
    assert len(seen) == calls and len(states) == 1 and states[0].shape == (1, 7 + grounding.N_BOX)
    with pytest.raises(BadInput, match="boxes_from"):
        load_policy(out["path"], boxes_from="oracle")
    broken = dict(ckpt)
    del broken["detector"]
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(BadInput, match="detector"):
        load_policy(Path(tmp_path / "broken.pt"))


def test_a_live_worlds_centres_are_its_recorded_episodes_first_labels(tiny_datasets):
    """world_centres (rollouts) against projected_centres (training labels) of the same scene at its start."""
    from minimotovla.datasets.episode import load_episode, read_manifest
    from minimotovla.sim.world import build_world

    folder = Path(tiny_datasets) / "labeled"
    for row in read_manifest(folder)[:3]:
        ep = load_episode(folder / row["file"])
        H, W = ep.rgb.shape[1:3]
        world = build_world(row["seed"], ep.task, image_size=(H, W))
        np.testing.assert_allclose(grounding.world_centres(world, H, W)[0], grounding.projected_centres(ep)[0],
                                   atol=1e-6)


def test_true_centres_are_the_cameras_projection_inside_each_visible_cube(tiny_datasets):
    """The simulator's g_t against a second computation: the rendered segmentation's box of each task object."""
    from minimotovla.datasets.episode import load_episode, read_manifest
    from minimotovla.sim import TASKS

    folder = Path(tiny_datasets) / "labeled"
    checked = 0
    for row in read_manifest(folder):
        ep = load_episode(folder / row["file"])
        g, task = grounding.projected_centres(ep), TASKS[ep.task]
        assert g.shape == (len(ep.q), grounding.N_BOX) and np.isfinite(g).all()
        if task.target is None:
            assert (g[:, 2:] == grounding.CENTRE).all()
        H, W = ep.rgb.shape[1:3]
        for k, name in enumerate((task.obj, task.target)):
            if name is None or "cube" not in name:
                continue
            ys, xs = np.nonzero(ep.seg_body[0] == ep.body_names.index(name))
            if len(ys) >= 20:                                            # a clearly visible cube at the start
                cy, cx = g[0, 2 * k:2 * k + 2]
                assert ys.min() / H - 1 / H <= cy <= (ys.max() + 1) / H + 1 / H, (row["file"], name)
                assert xs.min() / W - 1 / W <= cx <= (xs.max() + 1) / W + 1 / W, (row["file"], name)
                checked += 1
    assert checked >= 2


def test_names_read_from_the_words_choose_the_questions_and_an_unread_object_is_not_found(tok, monkeypatch):
    """``detect_centres(..., names)`` asks for the objects given, not the task table's; ``ground_names`` parses the
    VLM's answer to ``ground <instruction>`` back to body names."""
    asked = []

    def answers(vlm, tok_, images, prompts, max_new, batch=64):
        asked.extend(prompts)
        return [[tok.loc0 + b for b in (8, 8, 24, 24)] for _ in prompts]
    monkeypatch.setattr(grounding, "greedy_answers", answers)
    g = grounding.detect_centres(None, tok, torch.zeros(2, 3, 8, 8), ["set the green cube down in the basket", "x"],
                                 names=[("green_cube", "basket"), (None, None)])
    assert asked == ["detect green cube", "detect basket"]                  # no table look-up of either string
    assert np.isfinite(g[0]).all() and np.isnan(g[1, :2]).all() and (g[1, 2:] == 0.5).all()
    said = {"ground tip over the can": "can", "ground drop the red cube in the cup": "red cube ; cup",
            "ground fly away": "towel twice"}
    monkeypatch.setattr(grounding, "greedy_cached", lambda vlm, tok_, images, index, prompts, max_new: [
        tok.encode(said[p]) for p in prompts])
    assert grounding.ground_names(None, tok, torch.zeros(3, 3, 8, 8), [p[7:] for p in said]) == [
        ("can", None), ("red_cube", "cup"), (None, None)]


def test_a_words_grounded_policy_reads_a_paraphrase_once_per_episode_and_the_plan_gives_each_episode_one(
        tiny_datasets, tmp_path, monkeypatch):
    import shutil

    from minimotovla.evaluate.policy import PolicySpec
    from minimotovla.evaluate.rollout import LiveEpisode
    from minimotovla.evaluate.runner import instruction_of, prepare
    from minimotovla.train import stage2 as s2
    from minimotovla.train.paraphrase import paraphrase, paraphrases
    from minimotovla.train.policy import load_policy
    from minimotovla.train.stage0 import train_stage0

    home = tmp_path / "home"
    shutil.copytree(tiny_datasets, home / "datasets" / "tiny")
    torch.set_num_threads(1)
    train_stage0("tiny", root=home, progress=False, evaluate=False)
    out = s2.train_stage2("tiny", "pi0", root=home, steps=2, boxes=True, progress=False)
    read, seen = [], []
    monkeypatch.setattr(grounding, "ground_names", lambda vlm, tok, images, instr: read.append(list(instr)) or [
        ("red_cube", "plate")] * len(instr))
    real = grounding.detect_centres
    monkeypatch.setattr(grounding, "detect_centres", lambda *a: seen.append(a[5]) or real(*a))
    pol = load_policy(out["path"], grounding_from="words")
    words = paraphrases("red_cube_on_plate", "heldout")[0]
    ep = LiveEpisode("red_cube_on_plate", 1_000_000, max_steps=8, instruction=words)
    pol.reset(ep.world, ep.seed)
    while ep.running:
        ep.take(pol.act(ep.observe()))
    assert read == [[words]] and len(seen) >= 2 and all(n == [("red_cube", "plate")] for n in seen)
    with pytest.raises(BadInput, match="grounding"):
        load_policy(out["path"], grounding_from="oracle")
    plan = prepare(PolicySpec("random"), ["red_cube_on_plate", "push_button"], 3, "val", phrasing="heldout")
    for task, seeds in plan.seeds.items():
        assert [instruction_of(plan, task, s) for s in seeds] == [paraphrase(task, "heldout", s) for s in seeds]
    with pytest.raises(BadInput, match="--instructions"):
        prepare(PolicySpec("random"), ["push_button"], 1, "val", phrasing="poetry")
