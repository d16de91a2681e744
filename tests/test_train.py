"""Stages 1 and 2 (train/stage1.py, stage2.py, loop.py, runs.py) on the tiny preset.

References: a loss that falls on a repeated batch, weights compared bit for bit with the
checkpoint they came from, a resumed run against one that never stopped, two DDP processes
against one process with the same global batch.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from minimotovla.train import stage1 as s1
from minimotovla.train import stage2 as s2
from minimotovla.train.variants import VARIANTS, stage1_variant
from minimotovla.utils import BadInput

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def home(tiny_datasets):
    """The tiny datasets' outputs root, with a tiny stage-0 VLM trained in it."""
    from minimotovla.train.stage0 import train_stage0

    root = Path(tiny_datasets).parents[1]
    torch.set_num_threads(1)
    train_stage0("tiny", root=root, progress=False)
    return root


def _fresh_home(home: Path, dest: Path) -> Path:
    """A new outputs root with the tiny datasets and stage-0 VLM of ``home`` and no runs."""
    import shutil

    shutil.copytree(home / "datasets", dest / "datasets")
    (dest / "checkpoints" / "tiny").mkdir(parents=True)
    shutil.copy(home / "checkpoints" / "tiny" / "stage0.pt", dest / "checkpoints" / "tiny" / "stage0.pt")
    return dest


def _fixed_batch_loss_falls(model, batch, loss_fn, steps=25):
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3, weight_decay=0.0)
    losses = []
    for _ in range(steps):
        loss = loss_fn(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses


@pytest.mark.parametrize("name", [v for v in VARIANTS if VARIANTS[v].has_stage1])
def test_stage1_loss_falls_on_a_fixed_batch(home, name):
    var = VARIANTS[name]
    model, tok = s1.build_stage1_model(var, preset="tiny", root=home)
    data = s1.load_video_data("tiny", var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, home)
    stats = s1.stage1_stats(data)
    sampler = s1.Stage1Sampler(data, var.weights, "train")
    batch = s1.points_batch(sampler, tok, stats, 0, range(4), 0, s1.AugmentConfig(), "cpu")
    losses = _fixed_batch_loss_falls(model, batch, lambda m, b: s1.masked_points_loss(m, b, var.io))
    assert min(losses[-5:]) < 0.5 * losses[0], losses


# what stage 1 of each variant predicts (train/variants.py): points per cloud n, coordinates D, point sampling
STAGE1_TARGET = {"motovla-r": (16, 3, "mask"), "motovla-rh": (16, 3, "mask"), "tracks-2d": (16, 2, "mask"),
                 "points-32": (32, 3, "mask"), "grid": (16, 3, "grid"), "cotrain": (16, 3, "mask"),
                 "separate": (16, 3, "mask"),
                 "motovla-rh-lto": (16, 3, "mask")}  # tiny: n = 16 (model/config.py: _tiny) unless the variant sets it


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_trains_both_stages_on_its_own_targets(home, name):
    from minimotovla.lifting.pipeline import grid_pixels
    from minimotovla.sim.generate import config_for

    var = VARIANTS[name]
    if var.has_stage1:
        out1 = s1.train_stage1("tiny", name, root=home, progress=False)
        n, D, sampling = STAGE1_TARGET[name]
        b = s1.points_batch(s1.Stage1Sampler(out1["data"], stage1_variant(var).weights, "train"), out1["tokenizer"],
                            out1["stats"], 0, range(2), 0, s1.AugmentConfig(), "cpu")
        assert b["x"].shape == (2, out1["model"].cfg.predictor.chunk, n, D) and b["state"].shape == (2, n, 2 * D)
        assert out1["model"].cfg.predictor.n_points == n and set(out1["model"].predictor.io) == {var.io}
        for ds in out1["data"]:
            for pc in ds.clouds:
                assert pc.sampling == sampling and pc.task not in var.leave_out
                if sampling == "grid":                                       # the query pixels lie on the grid
                    H, W = config_for("tiny").image_size
                    np.testing.assert_array_equal(pc.tracks_2d[pc.query_frame, :n], grid_pixels(H, W, n))
    out = s2.train_stage2("tiny", name, root=home, progress=False)
    assert out["path"].exists() and out["path"].with_name("stage2_loss.png").stat().st_size > 1000
    h = out["state"].history
    assert len(h["loss"]) == s2.STAGE2["tiny"].loop.steps and np.isfinite(h["loss"]).all()
    assert "actions" in out["model"].predictor.io and (var.io in out["model"].predictor.io) == var.cotrain


def test_the_command_line_and_the_python_api_train_the_same_weights(home, tmp_path, monkeypatch):
    """The same runs through ``python -m minimotovla train`` (in this process) and through ``train_stage1``,
    ``train_stage2`` with a settings object: the checkpoints agree bit for bit (stage 1 from a prefix cache;
    stage 2 with boxes, a frozen VLM, a prefix cache and half the labeled demos)."""
    from minimotovla.__main__ import main

    cli_home, api_home = _fresh_home(home, tmp_path / "cli"), _fresh_home(home, tmp_path / "api")
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(cli_home))
    for line in (["--stage", "1", "--cache-copies", "2"],
                 ["--stage", "2", "--boxes", "--freeze-vlm", "--cache-copies", "2", "--labeled-fraction", "0.5"]):
        assert main(["train", "--preset", "tiny", "--variant", "motovla-rh", "--steps", "2", "--no-progress",
                     *line]) == 0
    s1.train_stage1("tiny", "motovla-rh", steps=2, root=api_home, progress=False,
                    settings=s1.stage1_settings("tiny", "motovla-rh", cache_copies=2))
    s2.train_stage2("tiny", "motovla-rh", steps=2, root=api_home, progress=False,
                    settings=s2.stage2_settings("tiny", boxes=True, freeze_vlm=True, cache_copies=2, labeled_fraction=0.5))
    for rel in ("stage1.pt", "stage2_labeled0.5_boxes.pt"):
        a, b = (torch.load(h / "checkpoints/tiny/motovla-rh/seed0" / rel, weights_only=True) for h in (cli_home, api_home))
        assert a["settings"] == b["settings"] and a["history"]["loss"] == b["history"]["loss"]
        assert a["model"].keys() == b["model"].keys() and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_stage2_action_loss_falls_on_a_fixed_batch(home):
    s1.train_stage1("tiny", "motovla-rh", root=home, progress=False)
    var = VARIANTS["motovla-rh"]
    ck = s2.load_run(s1.run_dir("tiny", var.name, 0, home) / "stage1.pt", 1, var.name)
    model, tok = s2.build_stage2_model(var, ck, preset="tiny", root=home)
    ds = s2.load_labeled("tiny", model.cfg.vlm.vision.image_size, 0.1, home)
    stats = s2.stage2_stats(ds)
    rows = ds.split_index("train")[:4]
    batch = s2.action_batch(ds, tok, stats, rows, range(4), 0, 0, s2.AugmentConfig(), "cpu")
    losses = _fixed_batch_loss_falls(model, batch, s2.action_loss)
    assert min(losses[-5:]) < 0.5 * losses[0], losses


@pytest.mark.parametrize("name", ["motovla-rh", "separate", "cotrain"])
def test_stage2_keeps_stage1_transformer_bit_exactly_and_resets_io(home, name):
    var = VARIANTS[name]
    s1.train_stage1("tiny", name, root=home, progress=False)
    own = stage1_variant(var).name                                      # co-training: (R + H)'s run
    ck = s2.load_run(s1.run_dir("tiny", own, 0, home) / "stage1.pt", 1, own)
    model, _ = s2.build_stage2_model(var, ck, preset="tiny", root=home)
    best = ck["best"]
    vlm = {k: v for k, v in model.state_dict().items() if k.startswith("vlm.")}
    assert all(torch.equal(v, best[k]) for k, v in vlm.items())          # the whole VLM, bit for bit
    tower = {k: v for k, v in model.state_dict().items() if k.startswith("predictor.") and ".io." not in k}
    same = [torch.equal(v, best[k]) for k, v in tower.items()]
    assert all(same) if not var.separate else not any(same[:-1])      # separate: a fresh tower
    assert "predictor.io.actions.out.weight" not in best                # the action io set is new
    if var.cotrain:                                                     # cotrain keeps the point io set
        assert torch.equal(model.state_dict()["predictor.io.points.out.weight"], best["predictor.io.points.out.weight"])


def test_cotraining_trains_and_starts_from_the_rh_stage1_run(home, tmp_path):
    """Co-training changes stage 2 only: its stage 1 is MotoVLA (R + H)'s, one run on disk, and stage 2 loads it."""
    other = _fresh_home(home, tmp_path / "home")
    out = s1.train_stage1("tiny", "cotrain", root=other, progress=False)
    assert out["path"] == s1.stage1_path("tiny", "motovla-rh", 0, other)
    assert not s1.run_dir("tiny", "cotrain", 0, other).exists()
    assert s2.load_run(out["path"])["variant"] == "motovla-rh"
    after = s2.train_stage2("tiny", "cotrain", root=other, progress=False)
    assert after["path"].parent == s1.run_dir("tiny", "cotrain", 0, other)
    assert s2.load_run(after["path"])["data"]["unlabeled"] == s2.load_run(out["path"])["data"]["unlabeled"]
    assert stage1_variant(VARIANTS["motovla-r"]) is VARIANTS["motovla-r"]   # the others keep their own


def test_stage1_frozen_vision_is_unchanged_after_steps(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")                 # no earlier run whose loss this one must beat
    out = s1.train_stage1("tiny", "motovla-r", root=other, progress=False, freeze_vlm=False)   # the paper's choice
    s0 = torch.load(home / "checkpoints" / "tiny" / "stage0.pt", weights_only=True)["model"]
    after = out["model"].vlm.state_dict()
    assert all(torch.equal(after[k], s0[k]) for k in s0 if k.startswith("vision."))
    assert not all(torch.equal(after[k], s0[k]) for k in s0 if k.startswith("blocks."))  # the decoder trains


def test_stage1_with_a_frozen_vlm_keeps_all_of_stage0_and_trains_the_predictor(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")
    out = s1.train_stage1("tiny", "motovla-r", root=other, progress=False, freeze_vlm=True)
    s0 = torch.load(home / "checkpoints" / "tiny" / "stage0.pt", weights_only=True)["model"]
    after = out["model"].vlm.state_dict()
    assert all(torch.equal(after[k], s0[k]) for k in s0)                     # every VLM weight, bit for bit
    from minimotovla.train.runs import load_run
    from minimotovla.utils import set_seed

    set_seed(0)                                                              # the initialisation train_stage1 drew
    untrained = s1.build_stage1_model(VARIANTS["motovla-r"], None, "tiny", other)[0].predictor.state_dict()
    moved = out["model"].predictor.state_dict()
    assert any(not torch.equal(moved[k], untrained[k]) for k in untrained if k.startswith("blocks."))
    assert out["settings"].freeze_vlm and load_run(out["path"])["settings"]["freeze_vlm"] is True


def test_resume_gives_the_weights_of_a_run_that_never_stopped(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")
    straight = s2.train_stage2("tiny", "pi0", root=other, steps=4, progress=False)["model"].state_dict()
    s2.train_stage2("tiny", "pi0", root=other, steps=2, seed=0, force=True, progress=False)   # cut at step 2
    resumed = s2.train_stage2("tiny", "pi0", root=other, steps=4, resume=True, progress=False)["model"].state_dict()
    assert all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_a_stage1_run_resumes_to_the_weights_of_one_that_never_stopped(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")
    straight = s1.train_stage1("tiny", "motovla-r", root=other, steps=4, progress=False)["model"].state_dict()
    s1.train_stage1("tiny", "motovla-r", root=other, steps=2, force=True, progress=False)   # cut at step 2
    out = s1.train_stage1("tiny", "motovla-r", root=other, steps=4, resume=True, progress=False)
    resumed = out["model"].state_dict()
    assert out["state"].step == 4 and all(torch.equal(straight[k], resumed[k]) for k in straight)


def test_stage2_with_the_vlm_frozen_reads_the_cache_and_trains_only_the_predictor(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")
    var = VARIANTS["pi0"]
    model, tok = s2.build_stage2_model(var, None, preset="tiny", root=other)
    ds = s2.load_labeled("tiny", model.cfg.vlm.vision.image_size, 0.1, other)
    b = s2.action_batch(ds, tok, s2.stage2_stats(ds), ds.split_index("train")[:4], range(4), 0, 0,
                        s2.AugmentConfig(), "cpu")
    model.eval()
    with torch.no_grad():
        assert float(s2.action_loss(model, b, True)) == pytest.approx(float(s2.action_loss(model, b)), rel=1e-5,
                                                                      abs=1e-6)
    start = {k: v.clone() for k, v in model.state_dict().items()}
    out = s2.train_stage2("tiny", "pi0", root=other, steps=3, freeze_vlm=True, shift=0, progress=False)
    after = out["model"].state_dict()
    assert all(torch.equal(after[k], start[k]) for k in start if k.startswith("vlm."))      # the VLM as it started
    assert any(not torch.equal(after[k], start[k]) for k in start if k.startswith("predictor.blocks."))
    saved = s2.load_run(out["path"])["settings"]
    assert saved["freeze_vlm"] is True and saved["augment"]["shift"] == 0
    resumed = dict(saved)
    del resumed["freeze_vlm"]                                          # a run saved before the setting existed
    from minimotovla.train.runs import LATER_SETTINGS

    assert {**LATER_SETTINGS, **resumed}["freeze_vlm"] is False


def test_stage2_mlp_head_has_its_own_file_its_policy_acts_and_resume_checks_settings(home, tmp_path):
    from minimotovla.train.policy import load_policy
    from minimotovla.utils import BadInput

    other = _fresh_home(home, tmp_path / "home")
    out = s2.train_stage2("tiny", "pi0", root=other, steps=2, head="mlp", progress=False)
    ckpt = s2.load_run(out["path"])
    assert ckpt["settings"]["head"] == "mlp" and out["model"].predictor.io["actions"].head is not None
    assert out["path"].name == "stage2_mlp.pt" == s2.stage2_file(1.0, False, "mlp")      # never the paper run's file
    assert s2.stage2_file(0.5, True) == "stage2_labeled0.5_boxes.pt" and s2.stage2_file() == "stage2.pt"
    policy = load_policy(out["path"])
    assert policy.model.cfg.predictor.action_head == "mlp"
    assert torch.equal(policy.model.predictor.io["actions"].head[0].weight,
                       out["model"].predictor.io["actions"].head[0].weight)
    with pytest.raises(BadInput, match="no checkpoint"):                 # the paper's head: its own file, not there
        s2.train_stage2("tiny", "pi0", root=other, steps=3, resume=True, progress=False)
    with pytest.raises(BadInput, match="other settings"):
        s2.train_stage2("tiny", "pi0", root=other, steps=3, resume=True, head="mlp", freeze_vlm=True, progress=False)
    assert s2.stage2_settings("classroom").head == "linear"
    assert s2.stage2_settings("classroom", box_labels="detector").box_labels == "detector"
    with pytest.raises(BadInput, match="box_labels must be one of"):
        s2.stage2_settings("classroom", box_labels="oracle")


def test_shift_and_freeze_flags_reach_the_settings_and_bad_ones_are_refused(home):
    from minimotovla.__main__ import main

    st = s2.stage2_settings("classroom", shift=0, freeze_vlm=False, cache_copies=0)
    assert st.augment.shift == 0 and not st.freeze_vlm and st.augment.jitter == s2.STAGE2["classroom"].augment.jitter
    assert s2.stage2_settings("classroom").augment.shift == 4 and s2.stage2_settings("classroom").freeze_vlm
    for line in (["--stage", "2", "--shift", "-1"], ["--stage", "2", "--shift", "99"], ["--stage", "1", "--shift", "0"],
                 ["--stage", "0", "--shift", "0"], ["--stage", "0", "--freeze-vlm"]):
        with pytest.raises(SystemExit) as e:
            sys.exit(main(["train", "--preset", "tiny", *line]))
        assert e.value.code == 2, line


def test_cosine_decay_runs_from_the_peak_to_a_tenth_and_the_history_records_it(home, tmp_path):
    import math

    from minimotovla.train.loop import lr_at

    assert lr_at(9, 1e-3, 10, 110, "cosine") == pytest.approx(1e-3)               # end of warm-up: the peak
    assert lr_at(60, 1e-3, 10, 111, "cosine") == pytest.approx(1e-3 * 0.55)       # half way: the mean of both
    assert lr_at(110, 1e-3, 10, 111, "cosine") == pytest.approx(1e-4)             # the last step: 10 %
    assert lr_at(35, 1e-3, 10, 111, "cosine") == pytest.approx(1e-3 * (0.1 + 0.45 * (1 + math.cos(math.pi / 4))))
    assert lr_at(500, 1e-3, 10, 111) == 1e-3                                       # constant: the paper's
    other = _fresh_home(home, tmp_path / "home")
    h = s2.train_stage2("tiny", "pi0", root=other, steps=6, decay="cosine", progress=False)["state"].history
    assert h["lr"] == pytest.approx([lr_at(k, 1e-3, 2, 6, "cosine") for k in range(6)])
    assert h["lr"][-1] == pytest.approx(1e-4)


def test_runs_record_their_backbone_and_one_on_another_backbone_is_trained_again(home, tmp_path, capsys):
    from minimotovla.evaluate.experiment import ensure_stage
    from minimotovla.train.checkpoint import backbone_id
    from minimotovla.train.runs import load_run
    from minimotovla.train.stage0 import train_stage0
    from minimotovla.utils import BadInput

    other = _fresh_home(home, tmp_path / "home")
    backbone = other / "checkpoints" / "tiny" / "stage0.pt"
    path = ensure_stage(2, "tiny", "pi0", 0, other, progress=False, steps=2)
    first = backbone_id(backbone)
    assert load_run(path)["backbone"] == first and len(first["sha256"]) == 16
    stamp = path.stat().st_mtime_ns
    assert ensure_stage(2, "tiny", "pi0", 0, other, progress=False, steps=2) == path
    assert path.stat().st_mtime_ns == stamp                                   # same backbone: reused
    train_stage0("tiny", root=other, seed=1, progress=False, evaluate=False)  # a new backbone in its place
    assert backbone_id(backbone) != first
    with pytest.raises(BadInput, match="stage-0 backbone"):
        s2.train_stage2("tiny", "pi0", root=other, steps=3, resume=True, progress=False)
    ensure_stage(2, "tiny", "pi0", 0, other, progress=False, steps=2)
    assert "training it again" in capsys.readouterr().out
    assert load_run(path)["backbone"] == backbone_id(backbone)


def test_resume_refuses_other_settings_and_bad_checkpoints(home, tmp_path):
    from minimotovla.utils import BadInput

    s2.train_stage2("tiny", "pi0", root=home, progress=False)
    with pytest.raises(BadInput, match="other settings"):
        s2.train_stage2("tiny", "pi0", root=home, lr=5e-4, resume=True, progress=False)
    with pytest.raises(BadInput, match="from stage 2, expected stage 1"):
        s2.load_run(s1.run_dir("tiny", "pi0", 0, home) / "stage2.pt", stage=1)
    bad = tmp_path / "stage2.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInput, match="corrupt"):
        s2.load_run(bad)


def test_a_paced_stage1_is_its_own_run_reads_the_human_videos_paced_and_stage2_starts_from_it(home, tmp_path,
                                                                                                monkeypatch):
    """``--human-pace 1.5``: the run folder ``motovla-rh_pace1.5`` (the 1:1 run untouched), the human dataset cut
    with pace 1.5 and the robot one with 1, the setting recorded; stage 2 (and co-training) of that pace finds it."""
    other = _fresh_home(home, tmp_path / "home")
    paces, load = [], s1.load_stage1
    monkeypatch.setattr(s1, "load_stage1", lambda *a, name=None: paces.append((name, a[2].pace)) or load(*a, name=name))
    out = s1.train_stage1("tiny", "motovla-rh", root=other, progress=False, human_pace=1.5)
    assert out["path"] == s1.stage1_path("tiny", "motovla-rh_pace1.5", 0, other)
    assert not s1.stage1_path("tiny", "motovla-rh", 0, other).exists()
    assert paces == [("unlabeled", 1.0), ("human", 1.5)]
    assert s2.load_run(out["path"])["settings"]["human_pace"] == 1.5
    after = s2.train_stage2("tiny", "cotrain", root=other, progress=False, human_pace=1.5)
    assert after["path"].parent == s1.run_dir("tiny", "cotrain_pace1.5", 0, other)
    assert paces[-2:] == [("unlabeled", 1.0), ("human", 1.5)]               # co-training reads them paced too
    with pytest.raises(BadInput, match="starts from stage 1"):
        s2.train_stage2("tiny", "motovla-rh", root=other, progress=False, human_pace=2.0)


def test_an_onset_stage1_is_its_own_run_and_stage2_starts_from_it(home, tmp_path):
    """``--onset-share 0.5``: the run folder ``motovla-r_onset0.5`` (the uniform run untouched), the share
    recorded; stage 2 of that share finds it, and of another share refuses to start."""
    other = _fresh_home(home, tmp_path / "home")
    out = s1.train_stage1("tiny", "motovla-r", root=other, progress=False, onset_share=0.5)
    assert out["path"] == s1.stage1_path("tiny", "motovla-r_onset0.5", 0, other)
    assert not s1.stage1_path("tiny", "motovla-r", 0, other).exists()
    assert s2.load_run(out["path"])["settings"]["onset_share"] == 0.5
    after = s2.train_stage2("tiny", "motovla-r", root=other, progress=False, onset_share=0.5)
    assert after["path"].parent == s1.run_dir("tiny", "motovla-r_onset0.5", 0, other)
    with pytest.raises(BadInput, match="starts from stage 1"):
        s2.train_stage2("tiny", "motovla-r", root=other, progress=False, onset_share=0.25)


def test_a_boxes_stage1_reads_the_named_objects_centres_beside_every_point(home, tmp_path):
    """``--stage1-boxes``: the run folder ``motovla-r_s1boxes``, the Predictor's point state 6 + 4 wide, the g of
    a batch the simulator's projection of the instruction's object and target (``sim/boxes.py``) at the sample's
    frame, in every point's state; stage 2 with boxes starts from it, without boxes it refuses."""
    from minimotovla.datasets.episode import load_episode
    from minimotovla.datasets.stage1 import make_batch, point_state
    from minimotovla.train import grounding

    other = _fresh_home(home, tmp_path / "home")
    out = s1.train_stage1("tiny", "motovla-r", root=other, progress=False, stage1_boxes=True)
    assert out["path"] == s1.stage1_path("tiny", "motovla-r_s1boxes", 0, other)
    assert not s1.stage1_path("tiny", "motovla-r", 0, other).exists()
    ckpt = s2.load_run(out["path"])
    assert ckpt["settings"]["boxes"] and ckpt["config"]["predictor"]["point_extra"] == grounding.N_BOX
    ds = out["data"][0]
    rows = ds.split_index("train")[:5]
    b = make_batch(ds, rows)
    for (e, f, _), g in zip(rows, b["g"].numpy()):
        truth = grounding.projected_centres(load_episode(ds.episode_paths[e]))[f]     # a second computation
        np.testing.assert_allclose(g, truth, atol=1e-6)
    state = point_state(out["stats"], b)
    n = out["model"].cfg.predictor.n_points
    assert state.shape == (len(rows), n, 6 + grounding.N_BOX)
    for k, (e, f, _) in enumerate(rows):                   # each point's pixel: its lifted 3D point projected
        pc, (H, W) = ds.clouds[e], ds.image_sizes[e]
        p, v = b["p_prev"][k].numpy().astype(np.float64), b["valid_prev"][k].numpy()
        uvw = p @ pc.K.T                                                              # (n, 3)
        yx = np.stack([(uvw[:, 1] / uvw[:, 2] + 0.5) / H, (uvw[:, 0] / uvw[:, 2] + 0.5) / W], -1)
        np.testing.assert_allclose(b["uv"][k].numpy()[v], yx[v], atol=2e-3)
        g = b["g"][k].numpy()
        way = np.concatenate([g[None, :2] - yx, g[None, 2:] - yx], 1) / 0.25 * v[:, None]  # (n, 4)
        np.testing.assert_allclose(state[k, :, 6:].numpy(), way, atol=1e-2)
    with torch.no_grad():                                  # the Predictor reads it: other boxes, other velocity
        h = out["model"].encode_prefix(b["image"][:1], *s1.tokens_for(out["tokenizer"], b["instruction"][:1]))
        x, tau = torch.zeros(1, 4, n, 3), torch.full((1,), 0.5)
        moved = state[:1].clone()
        moved[..., 6:] += 1.0
        assert not torch.allclose(out["model"].velocity(h, state[:1], x, tau, "points"),
                                  out["model"].velocity(h, moved, x, tau, "points"))
    with pytest.raises(BadInput, match="needs boxes"):
        s2.train_stage2("tiny", "motovla-r", root=other, progress=False, stage1_boxes=True, boxes=False)
    after = s2.train_stage2("tiny", "motovla-r", root=other, progress=False, stage1_boxes=True, boxes=True)
    assert after["path"] == s1.run_dir("tiny", "motovla-r_s1boxes", 0, other) / "stage2_boxes.pt"


def test_cli_errors_are_one_line(home, tmp_path, monkeypatch, cli_here):
    """Each bad option is one ``error:`` line and exit 2: the first two as real processes, the rest through the same
    entry point in this process (``cli_here``; a process each would start torch 32 times)."""
    env = {**os.environ, "MINIMOTOVLA_HOME": str(home), "PYTHONPATH": str(ROOT)}
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(home))
    for k, (args, needle) in enumerate([(["--stage", "2", "--variant", "nope"], "unknown variant"),
                         (["--stage", "1", "--weights", "1,x"], "--weights"),
                         (["--stage", "1", "--weights", "1"], "--weights needs 2"),
                         (["--stage", "2", "--variant", "grid", "--seed", "7"], "starts from stage 1"),
                         (["--stage", "2", "--labeled-fraction", "0"], "--labeled-fraction"),
                         (["--stage", "0", "--decay", "cosine"], "--decay applies to stages 1 and 2"),
                         (["--stage", "1", "--boxes"], "--boxes applies to stage 2 only"),
                         (["--stage", "1", "--head", "mlp"], "--head applies to stage 2 only"),
                         (["--stage", "2", "--box-labels", "detector"], "--box-labels needs --boxes"),
                         (["--stage", "2", "--cache-copies", "2"], "--cache-copies needs --freeze-vlm"),
                         (["--stage", "2", "--cache-copies", "-1", "--freeze-vlm"], "--cache-copies"),
                         (["--stage", "1", "--cache-copies", "2", "--no-freeze-vlm"], "--cache-copies needs --freeze-vlm"),
                         (["--stage", "0", "--cache-copies", "2"], "apply to stages 1, 2 only"),
                         (["--stage", "0", "--box-labels", "detector"], "apply to stages 1, 2 only"),
                         (["--stage", "1", "--freeze-vision"], "--freeze-vision applies to stage 2 only"),
                         (["--stage", "0", "--freeze-vlm"], "apply to stages 1, 2 only"),
                         (["--stage", "0", "--freeze-vision"], "apply to stages 1, 2 only"),
                         (["--stage", "1", "--ref-weight", "1"], "--ref-weight applies to stage 0 only"),
                         (["--stage", "2", "--variant", "pi0", "--pack"], "--pack applies to stage 0 only"),
                         (["--stage", "1", "--human-pace", "nan"], "--human-pace must be"),
                         (["--stage", "1", "--variant", "motovla-r", "--human-pace", "1.5"], "no human videos"),
                         (["--stage", "0", "--human-pace", "1.5"], "apply to stages 1, 2 only"),
                         (["--stage", "1", "--onset-share", "1.5"], "--onset-share must be"),
                         (["--stage", "2", "--variant", "pi0", "--onset-share", "0.5"], "has no stage 1"),
                         (["--stage", "0", "--onset-share", "0.5"], "apply to stages 1, 2 only"),
                         (["--stage", "2", "--variant", "pi0", "--stage1-boxes"], "has no stage 1"),
                         (["--stage", "2", "--variant", "cotrain", "--stage1-boxes"], "co-training"),
                         (["--stage", "2", "--stage1-boxes", "--no-boxes"], "needs --boxes"),
                         (["--stage", "0", "--stage1-boxes"], "apply to stages 1, 2 only"),
                         (["--stage", "0", "--ground", "2"], "--ground must be"),
                         (["--stage", "1", "--ground", "0.5"], "--ground applies to stage 0 only"),
                         (["--stage", "0", "--init", "nope.pt"], "--init: stage-0 checkpoint nope.pt not found")]):
        if k < 2:
            r = subprocess.run([sys.executable, "-m", "minimotovla", "train", "--preset", "tiny", *args],
                               capture_output=True, text=True, env=env, timeout=120)
            code, err = r.returncode, r.stderr
        else:
            code, err = cli_here("train", "--preset", "tiny", *args)
        assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, (args, err)


def test_ddp_two_processes_match_one_with_the_same_global_batch(home, tmp_path):
    """torchrun --nproc_per_node 2 (gloo) against one process: same weights up to float summation order."""
    torchrun = Path(sys.executable).with_name("torchrun")
    homes = {}
    for name, launcher in (("one", [sys.executable, "-m", "minimotovla"]),
                           ("two", [str(torchrun), "--nproc_per_node", "2", "--master_port", "29517",
                                    "-m", "minimotovla"])):
        h = _fresh_home(home, tmp_path / name)
        env = {**os.environ, "MINIMOTOVLA_HOME": str(h), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        r = subprocess.run([*launcher, "train", "--stage", "2", "--variant", "pi0", "--preset", "tiny",
                            "--steps", "3", "--batch", "4", "--no-progress", "--threads", "1"],
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        homes[name] = torch.load(h / "checkpoints/tiny/pi0/seed0/stage2.pt", weights_only=True)
    start = torch.load(home / "checkpoints/tiny/stage0.pt", weights_only=True)["model"]
    a, b = homes["one"]["model"], homes["two"]["model"]
    moved = sum(float(((a["vlm." + k] - v) ** 2).sum()) for k, v in start.items() if v.is_floating_point()) ** 0.5
    diff = sum(float(((a[k] - b[k]) ** 2).sum()) for k in a) ** 0.5
    # tolerance: the two runs' weights differ by < 0.1 % of how far training moved them (measured: 0.02 %;
    # float summation order differs, and Adam's first steps magnify it where a gradient is almost zero)
    assert moved > 0.05 and diff < 1e-3 * moved, (moved, diff)
    assert np.allclose(homes["one"]["history"]["loss"], homes["two"]["history"]["loss"], rtol=1e-4)  # global loss


def test_procs_two_with_a_shared_prefix_cache_match_one_process(home, tmp_path):
    """train --procs 2 (two spawned processes, the KV cache built half by each in shared memory) against one
    process of the same global batch: the same losses and weights up to float summation order."""
    runs = {}
    for procs in ("1", "2"):
        h = _fresh_home(home, tmp_path / procs)
        env = {**os.environ, "MINIMOTOVLA_HOME": str(h), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        r = subprocess.run([sys.executable, "-m", "minimotovla", "train", "--stage", "2", "--variant", "pi0",
                            "--preset", "tiny", "--steps", "3", "--batch", "4", "--no-progress", "--freeze-vlm",
                            "--cache-copies", "2", "--procs", procs] + (["--threads", "1"] if procs == "1" else []),
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[procs] = torch.load(h / "checkpoints/tiny/pi0/seed0/stage2.pt", weights_only=True)
        assert not list(Path("/dev/shm").glob("minimotovla-*"))                 # the shared files are gone
    a, b = runs["1"]["model"], runs["2"]["model"]
    assert sum(float(((a[k] - b[k]) ** 2).sum()) for k in a) ** 0.5 < 1e-4
    assert np.allclose(runs["1"]["history"]["loss"], runs["2"]["history"]["loss"], rtol=1e-4)


def test_stage1_with_procs_two_draws_the_global_batch_of_one_process(home, tmp_path):
    """Stage 1 (a robot + human mixture, its cache built half by each process) under --procs 2 against one
    process: every process draws the step's whole batch and keeps its share, so the losses are the same."""
    runs = {}
    for procs in ("1", "2"):
        h = _fresh_home(home, tmp_path / procs)
        env = {**os.environ, "MINIMOTOVLA_HOME": str(h), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
        r = subprocess.run([sys.executable, "-m", "minimotovla", "train", "--stage", "1", "--variant", "motovla-rh",
                            "--preset", "tiny", "--steps", "3", "--batch", "4", "--no-progress", "--cache-copies", "2",
                            "--procs", procs] + (["--threads", "1"] if procs == "1" else []),
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        runs[procs] = torch.load(h / "checkpoints/tiny/motovla-rh/seed0/stage1.pt", weights_only=True)
    assert np.allclose(runs["1"]["history"]["loss"], runs["2"]["history"]["loss"], rtol=1e-4)
    assert np.allclose(runs["1"]["history"]["val_loss"], runs["2"]["history"]["val_loss"], rtol=1e-4)


def test_bf16_mixed_precision_keeps_float32_weights_and_follows_the_float32_run(home, tmp_path):
    """precision="bf16" (autocast) on the cached path: the cache is kept in bfloat16, the weights and the
    optimiser stay float32, and the losses follow the float32 run's to bfloat16's precision."""
    other = _fresh_home(home, tmp_path / "home")
    runs = {p: s2.train_stage2("tiny", "pi0", root=other, steps=4, freeze_vlm=True, cache_copies=2, precision=p,
                               progress=False) for p in ("fp32", "bf16")}
    assert all(t.dtype == torch.float32 for t in runs["bf16"]["model"].state_dict().values() if t.is_floating_point())
    a, b = (np.asarray(runs[p]["state"].history["loss"]) for p in ("fp32", "bf16"))
    assert np.isclose(a[0], b[0], rtol=0.01) and not np.array_equal(a, b)        # same weights: bf16 rounding only
    assert np.allclose(a, b, rtol=0.05)                                          # then the weights drift apart a little
    assert s2.load_run(runs["bf16"]["path"])["settings"]["loop"]["precision"] == "bf16"


def test_an_untrained_policy_fails_where_the_expert_succeeds_and_a_points_checkpoint_is_refused(home):
    """A stage-2 checkpoint after one step and the scripted expert, through the same evaluator on the same
    seeds: the expert solves every episode in the step limit (about 22-29 of 40 steps), the untrained
    policy grasps nothing; the stage-1 checkpoint is not a policy."""
    from minimotovla.evaluate.policy import PolicySpec
    from minimotovla.evaluate.runner import evaluate
    from minimotovla.utils import BadInput

    out = s2.train_stage2("tiny", "pi0", seed=5, steps=1, root=home, progress=False)
    run = dict(tasks=["red_cube_on_plate", "stack_red_on_yellow"], episodes=2, workers=1, record_videos=0,
               progress=False, max_steps=40)
    expert, untrained = (evaluate(spec, **run)["means"]["all"]
                         for spec in (PolicySpec("expert"), PolicySpec("checkpoint", str(out["path"]))))
    assert expert["n"] == untrained["n"] == 4
    assert expert["success"] == 1.0 and untrained["success"] == 0.0 and untrained["grasped"] == 0.0
    s1.train_stage1("tiny", "motovla-rh", root=home, progress=False)
    with pytest.raises(BadInput, match="not a policy"):
        PolicySpec("checkpoint", str(s1.run_dir("tiny", "motovla-rh", 0, home) / "stage1.pt")).build()


def test_the_expected_act_policy_executes_the_mean_clean_estimate(home):
    """act="expected": the chunk is the mean over EXPECTED_NOISES noises of the clean estimate at tau = 0,
    computed here a second way from the velocity; a bad act is refused."""
    import torch

    from minimotovla import flow
    from minimotovla.sim import build_world
    from minimotovla.train.policy import EXPECTED_NOISES, load_policy
    from minimotovla.utils import BadInput

    out = s2.train_stage2("tiny", "pi0", seed=6, steps=1, root=home, progress=False)
    pol = load_policy(out["path"], act="expected")
    world = build_world(2_000_001, "red_cube_on_plate")
    pol.reset(world, 2_000_001)
    obs = {"image": world.render()["rgb"], "q": world.ee_pose(), "instruction": world.task.instruction}
    chunk = pol.act(obs)                                                     # (c, 7)
    m, st = pol.model, pol.stats
    g = torch.Generator().manual_seed(2_000_001)
    noise = torch.randn(EXPECTED_NOISES, m.cfg.predictor.chunk, m.cfg.predictor.action_dim, generator=g)
    image = torch.as_tensor(np.asarray(obs["image"]), dtype=torch.float32).permute(2, 0, 1)[None] / 255
    tokens, valid = pol._tokens(obs["instruction"])
    q = st.q.normalize(torch.as_tensor(np.asarray(obs["q"], np.float32))[None])
    with torch.no_grad():
        h = m.encode_prefix(image.expand(EXPECTED_NOISES, -1, -1, -1), tokens.expand(EXPECTED_NOISES, -1),
                            valid.expand(EXPECTED_NOISES, -1))
        v = m.velocity(h, q.expand(EXPECTED_NOISES, -1), noise, torch.zeros(EXPECTED_NOISES), "actions")
    want = st.decode_actions((v + (1 - flow.SIGMA_MIN) * noise).mean(0).double()).numpy()
    np.testing.assert_allclose(chunk, want, atol=1e-5)
    with pytest.raises(BadInput, match="act must be one of"):
        load_policy(out["path"], act="greedy")


def test_training_refuses_an_all_filtered_dataset_with_the_counts(home, monkeypatch):
    """Every sample filtered (min_valid = 1.01: no cloud is that complete): one clear error naming the counts."""
    import functools

    from minimotovla.datasets.stage1 import Stage1Config
    from minimotovla.utils import BadInput

    monkeypatch.setattr("minimotovla.datasets.stage1.Stage1Config.validate", lambda self: self)  # allow > 1
    monkeypatch.setattr(s1, "Stage1Config", functools.partial(Stage1Config, min_valid=1.01))
    with pytest.raises(BadInput, match=r"has no training samples: \d+ lifted episodes, 0 samples"):
        s1.train_stage1("tiny", "motovla-r", seed=3, root=home, progress=False)


def test_offline_checks_report_expected_samples_baselines_and_the_sampler_path(home):
    """Stage-1 checks on tiny validation videos: every number finite; the constant-velocity baseline equals
    (k + 1) times the last change computed from the cloud arrays; on the sampler's path and on the true
    x_tau the first estimate is the same (both start from the same noise); stage 2 adds the expected chunk."""
    from minimotovla.datasets.stage1 import blocks
    from minimotovla.train.offline import offline_checks, velocity_baseline

    out1 = s1.train_stage1("tiny", "motovla-r", seed=4, steps=2, root=home, progress=False)
    r = offline_checks(out1["path"], 8, root=home)
    assert r["stage"] == 1 and r["datasets"], r
    for name, d in r["datasets"].items():
        for k in ("model_expected_mm", "model_mm", "model_mean_of_4_mm", "constant_position_mm",
                  "constant_velocity_mm", "swapped_instruction_expected_mm"):
            assert np.isfinite(d[k]) and d[k] >= 0, (name, k, d[k])
        sp = d["sampler_path"]
        assert len(sp["on_path"]) == len(sp["on_true_x_tau"]) == 10 and sp["on_path"][0] == sp["on_true_x_tau"][0]
        assert d["beats_both_baselines"] == (d["model_expected_mm"] < min(d["constant_position_mm"],
                                                                          d["constant_velocity_mm"]))
    ds = out1["data"][0]
    e, f, b = next(row for row in ds.index if row[1] > 0)
    pc = ds.clouds[e]
    _, n = blocks(pc)                                                                      # points per query block
    p, v = pc.points[:, b * n:(b + 1) * n], pc.valid[:, b * n:(b + 1) * n]
    last = (p[f] - p[f - 1]) * (v[f] & v[f - 1])[:, None]                                   # (n, 3) by hand
    np.testing.assert_allclose(velocity_baseline(ds, e, f, b), np.arange(1, 5)[:, None, None] * last[None], atol=1e-6)
    out2 = s2.train_stage2("tiny", "pi0", seed=4, steps=1, root=home, progress=False)
    r2 = offline_checks(out2["path"], 8, root=home)
    assert np.isfinite(r2["model_expected"]["mean_position_mm"]) and 0 <= r2["model_expected"]["gripper_accuracy"] <= 1


def test_offline_checks_of_a_run_with_boxes_read_the_validation_frames_true_box_centres(home):
    """A stage-2 run with boxes in its state (the classroom recipe's): the offline checks run, and the boxes they
    give the model are the simulator's centres of each validation frame, computed again from the episode file."""
    from minimotovla.datasets.episode import load_episode
    from minimotovla.train import grounding
    from minimotovla.train.offline import _val_boxes, offline_checks

    out = s2.train_stage2("tiny", "pi0", seed=5, steps=1, root=home, progress=False, boxes=True)
    r = offline_checks(out["path"], 8, root=home)
    assert np.isfinite(r["model"]["mean_position_mm"]) and np.isfinite(r["swapped_instruction"]["mean_position_mm"])
    ckpt = torch.load(out["path"], weights_only=False)
    ds = s2.load_labeled("tiny", out["model"].cfg.vlm.vision.image_size, 0.1, home)
    rows = ds.split_index("val")[:3]
    assert len(rows)
    want = np.stack([grounding.projected_centres(load_episode(ds.paths[e]))[f] for e, f in rows[:, :2]])
    torch.testing.assert_close(_val_boxes(ckpt, ds, rows, "tiny", home), grounding.normalise(want))


def test_fill_untracked_sets_each_lost_point_step_to_the_mean_of_the_tracked_ones():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 5, 3, generator=g)                                    # (B, c, n, D)
    mask = torch.rand(2, 3, 5, generator=g) > 0.4
    mask[1, 2] = False                                                          # a step with nothing tracked
    out = s1.fill_untracked(x, mask)
    for bi in range(2):
        for k in range(3):
            m = mask[bi, k]
            want = x[bi, k][m].mean(0) if m.any() else torch.zeros(3)
            torch.testing.assert_close(out[bi, k][m], x[bi, k][m])              # tracked entries untouched
            for i in torch.nonzero(~m).flatten():
                torch.testing.assert_close(out[bi, k, i], want)


def test_prefix_cache_gives_the_loss_of_the_frozen_pass_and_its_copies_are_augmented_draws(home, tmp_path):
    from minimotovla.train.augment import augment
    from minimotovla.train.prefix_cache import AUG_STREAM, PrefixCache, stage2_frames

    other = _fresh_home(home, tmp_path / "home")
    model, tok = s2.build_stage2_model(VARIANTS["pi0"], None, preset="tiny", root=other)
    ds = s2.load_labeled("tiny", model.cfg.vlm.vision.image_size, 0.1, other)
    rows, off = ds.split_index("train")[:6], s2.AugmentConfig(enabled=False)
    b = s2.action_batch(ds, tok, s2.stage2_stats(ds), rows, range(6), 0, 0, off, "cpu")
    model.eval()
    cache = PrefixCache(model, tok, 6, stage2_frames(ds, rows), ds.instructions, 1, off, seed=0, batch=4)  # 2 batches
    with torch.no_grad():
        joint = float(s2.action_loss(model, b))
        cached = float(s2.action_loss(model, {**b, "h": cache.get(np.arange(6), np.zeros(6, int))}, True))
    assert cached == pytest.approx(joint, rel=1e-5, abs=1e-6)
    aug = s2.AugmentConfig(shift=3)
    two = PrefixCache(model, tok, 6, stage2_frames(ds, rows), ds.instructions, 2, aug, seed=5)
    j, k = 4, 1                                                                  # copy k of sample j, by hand
    image = augment(b["image"][j:j + 1], [np.random.default_rng([5, k, j, AUG_STREAM])], aug)
    tokens, valid = s2.tokens_for(tok, [b["instruction"][j]])
    with torch.no_grad():
        h = model.encode_prefix(image, tokens, valid)
    got = two.get(np.array([j]), np.array([k]))
    n = h.kv[0][0].shape[2]                    # image + its own prompt; the cache pads prompts to a common width
    assert all(torch.allclose(g[..., :n, :], r, atol=1e-5) for gl, hl in zip(got.kv, h.kv) for g, r in zip(gl, hl))
    assert not torch.allclose(two.get(np.array([j]), np.array([0])).kv[0][0][..., :n, :], got.kv[0][0][..., :n, :])


def test_stage2_with_a_prefix_cache_trains_only_the_predictor_and_needs_a_frozen_vlm(home, tmp_path):
    from minimotovla.utils import BadInput

    other = _fresh_home(home, tmp_path / "home")
    out = s2.train_stage2("tiny", "pi0", root=other, steps=3, freeze_vlm=True, cache_copies=2, progress=False)
    start = s2.build_stage2_model(VARIANTS["pi0"], None, preset="tiny", root=other)[0].vlm.state_dict()
    after = out["model"].vlm.state_dict()
    assert all(torch.equal(after[k], start[k]) for k in start)
    assert s2.load_run(out["path"])["settings"]["cache_copies"] == 2
    with pytest.raises(BadInput, match="needs freeze_vlm"):
        s2.train_stage2("tiny", "pi0", root=other, steps=3, cache_copies=2, progress=False)
    with pytest.raises(BadInput, match="other settings"):           # a cached run is not resumed as an uncached one
        s2.train_stage2("tiny", "pi0", root=other, steps=4, freeze_vlm=True, resume=True, progress=False)


def test_cotraining_with_a_prefix_cache_takes_the_video_h_from_a_cache_too(home, tmp_path, monkeypatch):
    """A frozen VLM and cache_copies: the point loss's batches carry cached h (no image), the VLM stays put."""
    other = _fresh_home(home, tmp_path / "home")
    s1.train_stage1("tiny", "cotrain", root=other, progress=False)
    seen, real = [], s1.points_batch
    monkeypatch.setattr(s1, "points_batch", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1])
    out = s2.train_stage2("tiny", "cotrain", root=other, steps=3, freeze_vlm=True, cache_copies=2, progress=False)
    assert len(seen) == 3 and all("h" in b and "image" not in b for b in seen)
    start = s2.load_run(s1.stage1_path("tiny", "motovla-rh", 0, other))["best"]
    after = out["model"].state_dict()
    assert all(torch.equal(after[k], start[k]) for k in start if k.startswith("vlm."))
    assert np.isfinite(out["state"].history["loss"]).all()


def test_stage1_prefix_cache_gives_the_loss_of_the_joint_pass_for_a_two_dataset_mixture(home):
    from minimotovla.train.prefix_cache import PrefixCache

    var = VARIANTS["motovla-rh"]                                     # robot + human video: the cache spans both
    model, tok = s1.build_stage1_model(var, preset="tiny", root=home)
    data = s1.load_video_data("tiny", var, model.cfg.vlm.vision.image_size, model.cfg.predictor.n_points, home)
    stats, sampler = s1.stage1_stats(data), s1.Stage1Sampler(data, var.weights, "train")
    off = s1.AugmentConfig(enabled=False)
    n, frames, instructions = s1.video_frames(sampler)
    assert n == sum(len(r) for r in sampler.rows) and list(sampler.offsets()) == [0, len(sampler.rows[0]), n]
    model.eval()
    cache = PrefixCache(model, tok, n, frames, instructions, 1, off, seed=0, batch=3)
    for step in range(3):                                            # several draws: both datasets appear
        joint = s1.points_batch(sampler, tok, stats, step, range(6), 0, off, "cpu")
        cached = s1.points_batch(sampler, tok, stats, step, range(6), 0, off, "cpu", cache=cache)
        assert "image" not in cached and torch.equal(cached["x"], joint["x"])
        with torch.no_grad():
            want, got = float(s1.masked_points_loss(model, joint)), float(s1.masked_points_loss(model, cached))
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6)
    rng, got = s1.step_rng(0, 5), sampler.draw(6, s1.step_rng(0, 5))   # the draw as it was before draw_index
    want = [(int(d), sampler.rows[d][rng.integers(len(sampler.rows[d]))]) for d in rng.choice(2, size=6, p=sampler.p)]
    assert all(d == e and np.array_equal(r, q) for (d, r), (e, q) in zip(got, want))


def test_stage1_with_a_prefix_cache_trains_only_the_predictor_and_records_it(home, tmp_path):
    from minimotovla.train.runs import load_run
    from minimotovla.utils import BadInput

    other = _fresh_home(home, tmp_path / "home")
    out = s1.train_stage1("tiny", "motovla-rh", root=other, steps=3, cache_copies=2, progress=False)
    s0 = torch.load(home / "checkpoints" / "tiny" / "stage0.pt", weights_only=True)["model"]
    after = out["model"].vlm.state_dict()
    assert all(torch.equal(after[k], s0[k]) for k in s0)
    assert load_run(out["path"])["settings"]["cache_copies"] == 2 and out["state"].step == 3
    with pytest.raises(BadInput, match="needs freeze_vlm"):
        s1.train_stage1("tiny", "motovla-rh", root=other, steps=3, cache_copies=2, freeze_vlm=False, progress=False)
    with pytest.raises(BadInput, match="other settings"):           # a cached run is not resumed as an uncached one
        s1.train_stage1("tiny", "motovla-rh", root=other, steps=4, resume=True, progress=False)


@pytest.mark.parametrize("keep", ["best", "final"])
def test_fit_keeps_the_lowest_validation_loss_or_the_last_weights(keep):
    from minimotovla.train.loop import LoopSettings, fit
    from minimotovla.utils import BadInput

    torch.manual_seed(0)
    net, x = torch.nn.Linear(2, 1), torch.randn(16, 2)
    y, y_val = x @ torch.tensor([[1.0], [-2.0]]), x @ torch.tensor([[0.5], [-1.0]])  # validation wants half way
    st = LoopSettings(steps=60, batch=16, lr=0.05, warmup=1, val_every=5, val_samples=16)
    state = fit(net, lambda step, ids: None, lambda m, b: ((m(x) - y) ** 2).mean(),
                lambda m: ((m(x) - y_val) ** 2).mean(), st, 0, lambda m, o, s: None, progress=False, keep=keep)
    h = state.history
    assert h["val_loss"][-1] > min(h["val_loss"])                     # training went past the validation optimum
    if keep == "best":
        assert state.best_val == min(h["val_loss"]) and state.best_step < st.steps
    else:
        assert state.best_step == st.steps and state.best_val == h["val_loss"][-1]
        assert all(torch.equal(v, net.state_dict()[k]) for k, v in state.best.items())
    with pytest.raises(BadInput, match="keep must be one of"):
        fit(net, None, None, None, st, 0, None, keep="last")


def test_a_diverged_or_worse_run_keeps_the_checkpoint_it_would_replace(home, tmp_path, monkeypatch):
    """Never worse (train/never_worse.py): the earlier files come back byte for byte, the new run lies beside
    them as ``*.rejected.*``; ``force`` replaces them with a worse run but never with a diverged one."""
    from minimotovla.train.never_worse import companions, tagged
    from minimotovla.utils import read_json

    other = _fresh_home(home, tmp_path / "home")
    path = s1.train_stage1("tiny", "motovla-r", root=other, steps=6, progress=False)["path"]
    before = {p: p.read_bytes() for p in companions(path)}
    with pytest.raises(BadInput, match="worse than .* the earlier checkpoint .* was kept.*--force"):
        s1.train_stage1("tiny", "motovla-r", root=other, steps=1, progress=False)
    assert all(p.read_bytes() == b for p, b in before.items())
    assert read_json(tagged(path.with_suffix(".json"), "rejected"))["step"] == 1
    assert not any(tagged(p, "previous").exists() for p in companions(path))

    real = s1.masked_points_loss
    monkeypatch.setattr(s1, "masked_points_loss", lambda *a, **k: real(*a, **k) * float("nan"))
    with pytest.raises(BadInput, match="diverged"):
        s1.train_stage1("tiny", "motovla-r", root=other, steps=6, force=True, progress=False)
    assert all(p.read_bytes() == b for p, b in before.items())
    monkeypatch.setattr(s1, "masked_points_loss", real)

    s1.train_stage1("tiny", "motovla-r", root=other, steps=1, force=True, progress=False)
    assert load_run_step(path) == 1 and not tagged(path, "previous").exists()

    def cut_off(*a, **k):                       # a run stopped before its first save: the checkpoint stays in place
        raise KeyboardInterrupt
    monkeypatch.setattr(s1, "fit", cut_off)
    kept = path.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        s1.train_stage1("tiny", "motovla-r", root=other, steps=6, progress=False)
    assert path.read_bytes() == kept == tagged(path, "previous").read_bytes()


def test_a_resumed_run_is_not_compared_with_its_own_cut_off_checkpoint(home, tmp_path, monkeypatch):
    """The checkpoint a cut-off run saved is that run, not an earlier one: resumed, it finishes and is saved even
    where its last validation loss is above the one it was cut off at (``keep="final"`` runs do that)."""
    from minimotovla.train.never_worse import companions, tagged

    other = _fresh_home(home, tmp_path / "home")
    path = s2.train_stage2("tiny", "pi0", root=other, steps=2, keep="final", progress=False)["path"]  # none earlier
    real = s2.action_loss
    monkeypatch.setattr(s2, "action_loss", lambda *a, **k: real(*a, **k) * 10)            # validation gets worse
    s2.train_stage2("tiny", "pi0", root=other, steps=4, keep="final", resume=True, progress=False)
    assert load_run_step(path) == 4 and not any(tagged(p, "rejected").exists() for p in companions(path))


def load_run_step(path) -> int:
    from minimotovla.train.runs import load_run

    return load_run(path)["step"]


def test_the_never_worse_verdict():
    from minimotovla.train.never_worse import verdict

    assert verdict(1.0, 1.2, None) is None and verdict(1.0, 1.0, 1.01) is None
    assert verdict(1.01, 1.01, 1.0) is None                                   # within the tolerance: a rerun
    assert "worse" in verdict(1.5, 1.5, 1.0) and verdict(1.5, 1.5, 1.0, force=True) is None
    assert "diverged" in verdict(float("nan"), 1.0, None, force=True)
    assert "diverged" in verdict(1.0, float("inf"), 2.0)


def test_resume_refuses_a_checkpoint_of_the_wrong_structure(home, tmp_path):
    other = _fresh_home(home, tmp_path / "home")
    path = s2.train_stage2("tiny", "pi0", root=other, steps=2, progress=False)["path"]
    ckpt = torch.load(path, weights_only=True)
    ckpt["settings"] = [1]
    torch.save(ckpt, path)
    with pytest.raises(BadInput, match="field 'settings' must be a JSON object, got \\[1\\]"):
        s2.train_stage2("tiny", "pi0", root=other, steps=4, resume=True, progress=False)
