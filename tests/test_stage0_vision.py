"""Stage 0 that sees: segmentation cell labels, the aux loss, unpacked prefix-LM rows, the
residual stem, the blind baseline, the frozen-feature probe, ``vlm-report``, the two
location-token options (smooth init, soft targets) and the damaged scene cache."""
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from minimotovla.model import VLM, VisionConfig, VisionEncoder
from minimotovla.train import stage0_data as s0
from minimotovla.train import stage0_eval as ev
from minimotovla.train.checkpoint import checkpoint_path
from minimotovla.train.stage0 import (
    answer_loss,
    init_location_embeddings,
    soft_location_targets,
    stage0_losses,
    stage0_model,
    train_stage0,
)

torch.set_num_threads(1)


def test_segmentation_labels_match_the_object_pixels(scenes):
    for j in range(len(s0.object_names())):
        assert np.array_equal((scenes["labels"] == j + 1).sum((1, 2)), scenes["pixels"][:, j])


@pytest.mark.parametrize("grid", [8, 24])
def test_aux_labels_agree_with_downsampled_masks(scenes, grid):
    labels = s0.aux_labels(scenes["labels"], grid)                          # (N, G, G) by counting
    K = s0.aux_classes()
    onehot = F.one_hot(torch.from_numpy(scenes["labels"]).long(), K).permute(0, 3, 1, 2).float()  # (N, K, H, W)
    pooled = F.adaptive_avg_pool2d(onehot, grid)                            # (N, K, G, G) fraction per class
    assert np.array_equal(labels, pooled.argmax(1).numpy())                 # first maximum on ties, as argmax
    assert labels.shape == (4, grid, grid) and (labels > 0).any()
    with pytest.raises(ValueError, match="multiple"):
        s0.aux_labels(scenes["labels"], 7)


def _tiny_vlm(tok):
    torch.manual_seed(0)
    return VLM(stage0_model("tiny", tok).vlm)


def test_aux_loss_off_and_on(scenes, tok):
    vlm = _tiny_vlm(tok)
    aux = s0.aux_labels(scenes["labels"], s0.aux_grid(vlm.cfg.vision))
    batch = s0.sample_rows(scenes, tok, 3, 2, np.random.default_rng(0), aux=aux)
    off, on = stage0_losses(vlm, batch, 0.0), stage0_losses(vlm, batch, 1.0)
    assert off["aux"] == 0 and on["aux"] > 0
    assert torch.allclose(off["lm"], on["lm"]) and torch.allclose(on["total"], on["lm"] + on["aux"])
    on["total"].backward()
    assert vlm.vision.aux_head.weight.grad.abs().sum() > 0


def test_referring_targets_and_loss_point_at_the_object_the_prompt_names(scenes, tok):
    import math

    from minimotovla.train.stage0 import referring_loss

    vlm = _tiny_vlm(tok)
    c, G = vlm.cfg.vision.aux_cells, s0.aux_grid(vlm.cfg.vision)
    g = G // c
    batch = s0.sample_rows(scenes, tok, 3, 3, np.random.default_rng(0), aux=s0.aux_labels(scenes["labels"], G))
    r0 = int(torch.nonzero(batch["objects"] >= 0)[0])              # paint a named object over some cells
    batch["aux"][batch["image_index"][r0], :c + 1, :2] = int(batch["objects"][r0]) + 1
    target = s0.referring_targets(batch["aux"][batch["image_index"]], batch["objects"], c)    # (B, P)
    names = s0.object_names()
    for r, j in enumerate(batch["objects"].tolist()):
        prompt = tok.decode(batch["tokens"][r][(batch["ar"][r] == 0) & batch["valid"][r].bool()].tolist())
        assert (s0.words(names[j]) in prompt) if j >= 0 else ("list objects" in prompt), prompt
        cells = batch["aux"][batch["image_index"][r]]                                        # (G, G)
        for p in range(g * g):                                                               # count by hand
            ty, tx = divmod(p, g)
            share = (cells[ty * c:(ty + 1) * c, tx * c:(tx + 1) * c] == j + 1).float().mean() if j >= 0 else 0.0
            assert float(target[r, p]) == pytest.approx(float(share))
    assert (batch["objects"] >= 0).any() and target.sum() > 0
    off, on = stage0_losses(vlm, batch, 1.0, ref_weight=0.0), stage0_losses(vlm, batch, 1.0, ref_weight=2.0)
    assert off["ref"] == 0 and on["ref"] > 0 and torch.allclose(on["total"], on["lm"] + on["aux"] + 2 * on["ref"])
    x = vlm.hidden(batch["images"], batch["tokens"], batch["ar"], batch["valid"], image_index=batch["image_index"])
    P, keep, bce = g * g, batch["objects"] >= 0, []
    for r in torch.nonzero(keep).flatten().tolist():                                         # a second way
        sep = P + int(((batch["ar"][r] == 0) & batch["valid"][r].bool()).sum()) - 1
        s = x[r, :P] @ x[r, sep] / math.sqrt(x.shape[-1])
        bce.append(torch.nn.functional.binary_cross_entropy_with_logits(s, target[r], reduction="none"))
    assert torch.allclose(referring_loss(vlm, x, batch), torch.cat(bce).mean(), atol=1e-6)
    on["total"].backward()
    assert vlm.blocks[0].parameters().__next__().grad.abs().sum() > 0


def test_rows_mirror_images_and_labels_together(scenes, tok):
    aux = s0.aux_labels(scenes["labels"], 12)
    batch = s0.sample_rows(scenes, tok, 8, 3, np.random.default_rng(3), aux=aux)
    assert batch["images"].shape[0] == 8 == batch["aux"].shape[0]
    assert len(batch["image_index"]) == len(batch["tokens"]) and int(batch["image_index"].max()) == 7
    n_flipped = 0
    for b in range(8):
        img = batch["images"][b].permute(1, 2, 0).numpy()
        i = next(i for i in range(4) if np.allclose(img, scenes["rgb"][i] / 255)
                 or np.allclose(img, scenes["rgb"][i, :, ::-1] / 255))
        flipped = not np.allclose(img, scenes["rgb"][i] / 255)
        n_flipped += flipped
        assert np.array_equal(batch["aux"][b].numpy(), aux[i][:, ::-1] if flipped else aux[i])
    assert 0 < n_flipped < 8                                                # both cases were checked


def test_training_rows_see_what_inference_sees(scenes, tok):
    """A row of a training batch gives the same logits as its question alone with the prefix-LM
    (image tokens see the prompt): training and evaluation share the attention pattern."""
    vlm = _tiny_vlm(tok).eval()
    batch = s0.sample_rows(scenes, tok, 2, 3, np.random.default_rng(1))
    with torch.no_grad():
        rows = vlm(batch["images"], batch["tokens"], batch["ar"], batch["valid"], image_index=batch["image_index"])
        for r in range(len(batch["tokens"])):
            n = int(batch["valid"][r].sum())
            alone = vlm(batch["images"][batch["image_index"][r:r + 1]], batch["tokens"][r:r + 1, :n],
                        batch["ar"][r:r + 1, :n])
            assert torch.allclose(rows[r, :n], alone[0], atol=1e-4)
        with pytest.raises(ValueError, match="image_index"):
            vlm(batch["images"], batch["tokens"], image_index=batch["image_index"] + 5)


def test_resnet_stem_keeps_the_grid_and_its_scale():
    torch.manual_seed(0)
    enc = VisionEncoder(VisionConfig(image_size=48, patch_size=12, width=32, depth=1, n_heads=2, mlp_dim=64,
                                     stem="resnet", aux_classes=5, aux_cells=3))
    x = torch.rand(2, 3, 48, 48) * 2 - 1
    stem = enc.patch(x)                                                     # (B, width, 4, 4)
    assert stem.shape == (2, 32, 4, 4) and 0.5 < stem.std() < 2             # not washed out next to pos (0.02)
    assert enc.aux_logits(enc(x)).shape == (2, 12, 12, 5)
    with pytest.raises(ValueError, match="no aux head"):
        VisionEncoder(VisionConfig(image_size=48, patch_size=12, width=32, n_heads=2)).aux_logits(enc(x))


def test_sincos_positions_are_linearly_readable_and_used_by_the_classroom_net():
    from minimotovla.model import model_config
    from minimotovla.model.vlm import initial_positions, sincos_positions
    pos = sincos_positions(8, 64).double()                                  # (64, 64)
    rc = torch.stack(torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="ij"), -1)
    rc = rc.reshape(64, 2).double()                                         # (row, col) of each token
    feats = torch.cat([pos, torch.ones(64, 1, dtype=torch.float64)], 1)
    fit = feats @ (torch.linalg.pinv(feats) @ rc)                           # least-squares read-out
    assert (fit - rc).abs().max() < 1e-6
    assert torch.equal(pos[:8, :32], pos[:1, :32].expand(8, -1))            # first half: the row only
    assert 0.5 < pos.std() < 1                                              # the stem's scale, not 0.02
    cfg = model_config("classroom").vlm.vision
    assert cfg.pos_init == "sincos" and initial_positions(cfg).shape == (1, cfg.n_patches, cfg.width)
    with pytest.raises(ValueError, match="pos_init"):
        initial_positions(VisionConfig(pos_init="nope"))


def test_blind_baseline_is_the_best_constant_list():
    answers = ["plate ; cup", "plate", "plate ; cup ; button"]
    assert ev._best_constant_list(answers) == "plate ; cup"


def test_probe_finds_a_marked_token():
    from minimotovla.train.vlm_report import train_probe

    g, D, M = 4, 8, 64
    torch.manual_seed(0)
    where = torch.randint(0, g * g, (M,))
    feats = torch.randn(M, g * g, D) * 0.1
    feats[torch.arange(M), where, 0] = 3.0                                  # the object's token is marked
    target = torch.stack([(where // g + 0.5) / g, (where % g + 0.5) / g], 1)
    probe = train_probe(feats, target, g, steps=300, lr=3e-2)
    with torch.no_grad():
        assert (probe(feats) - target).norm(dim=-1).median() < 0.5 / g


def test_vlm_report_runs_on_a_tiny_checkpoint(tmp_path, capsys, monkeypatch):
    from minimotovla.__main__ import main

    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path))
    train_stage0("tiny", steps=2, progress=False, root=tmp_path, evaluate=False)
    out = tmp_path / "report.json"
    assert main(["vlm-report", str(checkpoint_path("tiny", 0, tmp_path)), "--json", str(out),
                 "--probe-steps", "20"]) == 0
    r = json.loads(out.read_text())
    assert "targets met" in capsys.readouterr().out
    for key in ("exists_acc", "list_f1", "detect_centre_err_median_px", "detect_iou50", "probe_median_px"):
        assert set(r["table"][key]) == {"model", "blind"}
    assert set(r["per_object"]) == set(s0.object_names()) and "cup" in r["probe"]["per_object"]
    assert r["table"]["exists_acc"]["blind"] > 0                            # the blind baseline answers
    assert main(["vlm-report", str(out), str(out)]) == 0                    # saved reports: their spread
    assert "spread over 2 reports" in capsys.readouterr().out
    (tmp_path / "not_a_report.json").write_text('{"a": 1}')
    assert main(["vlm-report", str(tmp_path / "not_a_report.json")]) == 2
    assert "not a saved vlm-report" in capsys.readouterr().err


def test_aux_weight_flag_and_pack_reach_training(tmp_path):
    out = train_stage0("tiny", steps=2, progress=False, root=tmp_path, evaluate=False, save=False, aux_weight=0)
    assert out["settings"]["aux_weight"] == 0 and max(out["history"]["aux"]) == 0
    with pytest.raises(ValueError, match="aux_weight=0"):
        train_stage0("tiny", steps=1, progress=False, root=tmp_path, save=False, pack=True)
    with pytest.raises(ValueError, match="ref_weight=0"):
        train_stage0("tiny", steps=1, progress=False, root=tmp_path, save=False, pack=True, aux_weight=0)
    out = train_stage0("tiny", steps=2, progress=False, root=tmp_path, evaluate=False, save=False, pack=True,
                       aux_weight=0, ref_weight=0)
    assert out["settings"]["pack"] and max(out["history"]["ref"]) == 0
    out = train_stage0("tiny", steps=2, progress=False, root=tmp_path, evaluate=False, save=False, ref_weight=0.5)
    assert out["settings"]["ref_weight"] == 0.5 and min(out["history"]["ref"]) > 0


def test_report_spread_over_seeds():
    from minimotovla.train.vlm_report import format_spread, spread

    reps = [{"table": {"exists_acc": {"model": a, "blind": 0.5}}} for a in (0.9, 1.0)]
    sp = spread(reps)
    assert sp["exists_acc/model"]["mean"] == pytest.approx(0.95) and sp["exists_acc/model"]["std"] == pytest.approx(0.05)
    assert "exists_acc/blind" in format_spread(sp, 2)


# ------------------------------------------------------------------ the two location-token options
def test_smooth_location_init_makes_neighbouring_bins_alike(tok):
    vlm = _tiny_vlm(tok)
    init_location_embeddings(vlm, tok)
    e = F.normalize(vlm.embed.weight[tok.loc0:tok.loc0 + tok.n_loc].detach(), dim=-1)   # (K, D)
    cos = e @ e.T
    K = tok.n_loc
    near = torch.stack([cos[b, b + 1] for b in range(K - 1)])              # neighbours
    far = torch.stack([cos[b, (b + K // 2) % K] for b in range(K)])          # half the axis away
    assert near.min() > far.max() and near.mean() > 0.9
    w = vlm.embed.weight.detach()
    assert w[tok.loc0:tok.loc0 + K].std() == pytest.approx(w[tok.loc0 + K:].std().item(), rel=0.2)  # same scale


def test_soft_location_targets_are_gaussians_over_the_bins():
    q = soft_location_targets(torch.tensor([0, 10, 63]), 64, sigma=1.5)
    assert torch.allclose(q.sum(1), torch.ones(3)) and (q >= 0).all()
    assert q.argmax(1).tolist() == [0, 10, 63]
    assert q[1, 9] == pytest.approx(q[1, 11].item()) and q[1, 9] < q[1, 10]   # symmetric, peaked at the bin


def test_soft_location_loss_becomes_the_hard_cross_entropy(tok):
    torch.manual_seed(0)
    logits = torch.randn(3, 7, len(tok))
    targets = torch.randint(0, len(tok), (3, 7))
    targets[:, :2] = tok.loc0 + torch.randint(0, tok.n_loc, (3, 2))         # location targets, and others
    targets[0, 5:] = -100                                                    # ignored positions
    hard = F.cross_entropy(logits.reshape(-1, len(tok)), targets.reshape(-1), ignore_index=-100)
    assert torch.equal(answer_loss(logits, targets, tok, 0.0), hard)
    assert answer_loss(logits, targets, tok, 1e-3).item() == pytest.approx(hard.item(), rel=1e-5)
    assert answer_loss(logits, targets, tok, 2.0).item() != pytest.approx(hard.item(), rel=1e-3)


def test_loc_options_reach_training_and_the_checkpoint(tmp_path):
    out = train_stage0("tiny", steps=2, progress=False, root=tmp_path, evaluate=False, save=False,
                       loc_init=False, loc_sigma=0.0)
    assert not out["settings"]["loc_init"] and out["settings"]["loc_sigma"] == 0.0   # the options override
    assert np.isfinite(out["history"]["lm"]).all()
    with pytest.raises(ValueError, match="loc_sigma"):
        train_stage0("tiny", steps=1, progress=False, root=tmp_path, save=False, loc_sigma=-1.0)
    assert s0.stage0_settings("tiny")["loc_sigma"] == 1.0 and s0.stage0_settings("tiny")["loc_init"]  # the recipe's defaults


# ------------------------------------------------------------------ the scene cache
def test_a_damaged_scene_cache_is_rendered_again_with_a_note(tmp_path, capsys):
    first = s0.load_scenes("heldout", "tiny", 32, root=tmp_path, progress=False)
    path = tmp_path / "stage0" / "tiny" / "heldout_32px.npz"
    path.write_bytes(path.read_bytes()[:500])                               # truncated: zipfile.BadZipFile
    again = s0.load_scenes("heldout", "tiny", 32, root=tmp_path, progress=False)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("note: ") and "heldout_32px.npz" in err
    assert np.array_equal(first["rgb"], again["rgb"]) and np.array_equal(first["labels"], again["labels"])
    s0.load_scenes("heldout", "tiny", 32, root=tmp_path, progress=False)   # now intact: read, no note
    assert capsys.readouterr().err == ""


def test_a_scene_cache_of_another_manipulation_share_is_rendered_again(tmp_path, monkeypatch):
    """The cache remembers its manipulation share: a recipe with another share never reads it."""
    plain = s0.load_scenes("heldout", "tiny", 32, root=tmp_path, progress=False)
    assert float(plain["manip"]) == s0.stage0_settings("tiny")["manip"] == 0.0
    monkeypatch.setitem(s0.STAGE0, "tiny", s0.replace(s0.STAGE0["tiny"], manip=1.0))
    posed = s0.load_scenes("heldout", "tiny", 32, root=tmp_path, progress=False)
    assert float(posed["manip"]) == 1.0 and not np.array_equal(plain["rgb"], posed["rgb"])
    fresh = s0.render_scenes(posed["seeds"], 32, progress=False, manip=1.0)
    assert np.array_equal(posed["rgb"], fresh["rgb"]) and np.array_equal(posed["boxes"], fresh["boxes"])
