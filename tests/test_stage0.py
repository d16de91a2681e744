"""Stage 0: scenes against the simulator, questions, answer parsing, metrics, settings, training, checkpoints."""
from dataclasses import FrozenInstanceError, fields

import numpy as np
import pytest
import torch

from minimotovla.train import stage0_data as s0
from minimotovla.train import stage0_eval as ev
from minimotovla.train.checkpoint import checkpoint_path, load_checkpoint, load_stage0, motovla_from_stage0
from minimotovla.train.stage0 import stage0_loss, train_stage0

torch.set_num_threads(1)  # tiny models: threads only add contention on a shared CPU


def test_boxes_contain_the_projected_object_centres(scenes):
    names = s0.object_names()
    checked = 0
    for i in range(len(scenes["seeds"])):
        for j, name in enumerate(names):
            if "cube" in name and scenes["pixels"][i, j] >= 30:       # a clearly visible cube
                (y0, x0, y1, x1), (cy, cx) = scenes["boxes"][i, j], scenes["centres"][i, j]
                margin = 2 / 192
                assert y0 - margin <= cy <= y1 + margin and x0 - margin <= cx <= x1 + margin, (i, name)
                checked += 1
            if not scenes["on_table"][i, j]:
                assert scenes["pixels"][i, j] == 0, f"{name} is parked yet visible"
    assert checked >= 2
    assert scenes["rgb"].shape == (4, 32, 32, 3) and scenes["rgb"].dtype == np.uint8


def test_manipulation_scenes_move_the_arm_by_the_expert_and_no_manip_is_the_plain_world():
    """manip 0: the plain build_world scene; manip 1: the expert has worked (the arm moved, a task's
    objects are on the table), the same every time; the boxes still come from the renderer."""
    from minimotovla.sim import build_world

    moved = 0
    for seed in range(s0.TRAIN_SEED_START, s0.TRAIN_SEED_START + 4):
        plain, posed = s0.posed_world(seed, (32, 32), 0.0), s0.posed_world(seed, (32, 32), 1.0)
        ref = build_world(seed, image_size=(32, 32))
        assert np.array_equal(plain.ee_pose(), ref.ee_pose()) and plain.task is None
        assert posed.task is not None and posed.task.name in s0.tasks_for_manip()
        again = s0.posed_world(seed, (32, 32), 1.0)
        assert np.array_equal(posed.ee_pose(), again.ee_pose())                # deterministic per seed
        start = build_world(seed, posed.task.name, image_size=(32, 32)).ee_pose()
        moved += np.linalg.norm(posed.ee_pose()[:3] - start[:3]) > 0.01
        for w in (plain, posed, ref, again):
            w.close()
    assert moved >= 2                                                           # most draws take steps
    sc = s0.render_scene(s0.TRAIN_SEED_START, (32, 32), 1.0)
    assert sc["boxes"].shape == (len(s0.object_names()), 4) and sc["labels"].max() > 0


def test_questions_follow_the_scene_and_use_known_words(scenes, tok):
    names = s0.object_names()
    assert {"cup", "button"} <= set(names)
    for i in range(len(scenes["seeds"])):
        qs = s0.questions(scenes, i, tok.n_loc)
        visible = scenes["pixels"][i] >= s0.MIN_PIXELS
        for kind, prompt, answer, j in qs:
            assert tok.unk_id not in tok.encode(prompt) + tok.encode(answer)
            if kind == "exists":
                assert answer == ("yes" if visible[j] else "no")
            if kind == "detect":
                assert visible[j] and answer.endswith(s0.words(names[j]))
            if kind == "list":
                assert answer == " ; ".join(s0.words(names[k]) for k in np.nonzero(visible)[0])
        asked = {q[1] for q in qs if q[0] == "exists"}
        assert any("cup" in p for p in asked) or scenes["on_table"][i, names.index("cup")]


def test_box_answers_parse_back_within_half_a_bin(tok):
    box = np.array([0.10, 0.52, 0.31, 0.77])
    ids = tok.encode(s0.box_to_answer(box, tok.n_loc) + " red cube")
    back = ev.parse_box(ids, tok)
    assert np.all(np.abs(back - box) <= 0.5 / tok.n_loc + 1e-9)
    assert ev.parse_box(tok.encode("red cube"), tok) is None
    assert ev.box_iou(box, box) == pytest.approx(1.0)
    assert ev.box_iou([0, 0, 0.5, 0.5], [0, 0.25, 0.5, 0.75]) == pytest.approx(1 / 3)


def test_mirrored_questions_mirror_the_boxes(scenes, tok):
    plain = {q[3]: q[2] for q in s0.questions(scenes, 0, tok.n_loc) if q[0] == "detect"}
    flipped = {q[3]: q[2] for q in s0.questions(scenes, 0, tok.n_loc, flip=True) if q[0] == "detect"}
    assert plain.keys() == flipped.keys() and plain
    for j in plain:
        a, b = ev.parse_box(tok.encode(plain[j]), tok), ev.parse_box(tok.encode(flipped[j]), tok)
        assert np.allclose([a[0], a[2]], [b[0], b[2]]) and abs(a[1] - (1 - b[3])) <= 1.01 / tok.n_loc
    images = s0.sample_batch(scenes, tok, 6, np.random.default_rng(1))[0]
    assert images.shape == (6, 3, 32, 32) and 0 <= images.min() and images.max() <= 1


def test_detection_metric_measures_a_known_shift(tok):
    scenes = {"rgb": np.zeros((1, 64, 64, 3), np.uint8), "render_size": np.array([192, 192]),
              "boxes": np.array([[[8.5, 8.5, 16.5, 16.5]]]) / 64}
    # predicted box: bins 8..16 -> centres (b + 0.5) / 64; shift it by 3 bins in x
    ids = [tok.loc_id(b) for b in (8, 8 + 3, 16, 16 + 3)]
    m = ev._detect_metrics([(0, "detect", "", "", 0)], [ids], tok, scenes)
    assert m["detect_centre_err_px"] == pytest.approx(3.0)       # 3 bins of 1/64 at a 64-px input
    assert m["detect_centre_err_render_px"] == pytest.approx(9.0)
    assert m["detect_no_box"] == 0


def test_exists_and_list_metrics(tok):
    sub = [(0, "exists", "", "yes", 0), (0, "exists", "", "no", 1)]
    assert ev._exists_metrics(sub, [tok.encode("yes"), tok.encode("yes")], tok)["exists_acc"] == 0.5
    lsub = [(0, "list", "", "red cube ; plate", -1)]
    m = ev._list_metrics(lsub, [tok.encode("plate ; red cube")], tok)
    assert m["list_exact"] == 1.0 and m["list_f1"] == 1.0
    assert ev._list_metrics(lsub, [tok.encode("plate")], tok)["list_f1"] == pytest.approx(2 / 3)


def test_the_vlm_can_fit_a_stage0_batch(scenes, tok):
    from minimotovla.model import VLM, model_config

    torch.manual_seed(0)
    vlm = VLM(model_config("tiny", len(tok)).vlm)
    batch = s0.sample_batch(scenes, tok, 8, np.random.default_rng(0))
    opt = torch.optim.AdamW(vlm.parameters(), lr=3e-3)
    first = stage0_loss(vlm, *batch).item()
    for _ in range(40):
        loss = stage0_loss(vlm, *batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first, (first, loss.item())


def test_train_stage0_writes_a_checkpoint_later_stages_can_load(tmp_path, tok):
    out = train_stage0("tiny", steps=2, seed=0, progress=False, root=tmp_path)
    path = checkpoint_path("tiny", 0, tmp_path)
    assert out["path"] == path and path.exists() and path.with_suffix(".json").exists()
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["stage"] == 0 and ckpt["tokenizer"]["vocab"] == tok.vocab
    for key in ("detect_centre_err_px", "exists_acc", "list_f1"):
        assert key in ckpt["metrics"]
    vlm, tok2, cfg, _ = load_stage0(path, preset="tiny")     # the preset's config + stage 0's segmentation head
    assert tok2.vocab == tok.vocab and cfg.vlm.vocab_size == len(tok)
    assert cfg.vlm.vision.aux_classes == s0.aux_classes() and vlm.vision.aux_head is not None
    assert {"aux_weight", "pack", "loc_init", "loc_sigma"} <= set(ckpt["settings"])
    assert set(ckpt["metrics"]["per_object"]) == set(s0.object_names())
    model, _ = motovla_from_stage0(path, io=("actions",))
    for k, v in vlm.state_dict().items():
        assert torch.equal(model.vlm.state_dict()[k], v)
    assert (tmp_path / "stage0" / "tiny" / "heldout_32px.npz").exists()   # scenes cached for reruns


def test_stage0_settings_are_one_dataclass_per_preset():
    names = {f.name for f in fields(s0.Stage0Settings)}
    assert {"aux_weight", "pack", "loc_init", "loc_sigma", "ref_weight"} <= names
    for preset in ("tiny", "smoke", "classroom"):
        st = s0.stage0_settings(preset)
        assert set(st) == names and st["steps"] >= 1 and st["aux_weight"] > 0 and st["ref_weight"] > 0 and not st["pack"]
        st["steps"] = -1                                      # a copy: the table is untouched
        assert s0.stage0_settings(preset)["steps"] >= 1
    with pytest.raises(FrozenInstanceError):
        s0.STAGE0["tiny"].steps = 5                           # frozen


@pytest.mark.parametrize("flags, message", [
    (["--loc-sigma", "-1"], "--loc-sigma must be a finite number in [0, 64]"),
    (["--loc-sigma", "nan"], "--loc-sigma"),
    (["--aux-weight", "-0.5"], "--aux-weight must be"),
    (["--pack"], "--pack needs --aux-weight 0"),
    (["--pack", "--aux-weight", "0"], "--pack needs --ref-weight 0"),
    (["--ref-weight", "nan"], "--ref-weight must be a finite number"),
])
def test_cli_refuses_bad_stage0_options(flags, message, capsys, monkeypatch, tmp_path):
    from minimotovla.__main__ import main

    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path))
    assert main(["train", "--stage", "0", "--preset", "tiny", *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not any(tmp_path.iterdir())                        # refused before any work


def test_missing_and_corrupt_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(bad)


def test_cli_refuses_a_stage_the_variant_lacks(capsys):
    from minimotovla.__main__ import main

    assert main(["train", "--stage", "1", "--preset", "tiny", "--variant", "pi0"]) == 2
    assert "has no stage 1" in capsys.readouterr().err
