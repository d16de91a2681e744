"""The stage-0 backbones shipped in data/ (the stand-in for the downloaded PaliGemma weights):
they load, they reproduce the held-out numbers recorded when they were trained, and the command
that regenerates them still runs (smoke preset). ``stage0_transfer.pt`` is the classroom's backbone
continued with the grounding question (train/paraphrase.py); it must also still read every task's
object and target from the held-out paraphrases as it did."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from minimotovla.train.checkpoint import load_stage0, shipped_stage0_path
from minimotovla.train.stage0_data import load_scenes, stage0_settings
from minimotovla.train.stage0_eval import evaluate

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "data" / "stage0_classroom.pt"
GROUNDED = ROOT / "data" / "stage0_transfer.pt"
RATES = ("exists_acc", "list_f1", "list_exact", "detect_iou50")                   # fractions
PIXELS = ("detect_centre_err_px", "detect_centre_err_median_px")                  # pixels of the 96-px input


def test_the_backbones_ship_and_are_found():
    for path in (SHIPPED, GROUNDED):
        assert path.is_file(), f"{path} is missing (see data/README.md to regenerate it)"
        assert path.stat().st_size < 10e6                                            # a few MB
    assert shipped_stage0_path("classroom") == shipped_stage0_path("frozen") == SHIPPED
    assert shipped_stage0_path("transfer") == GROUNDED


@pytest.mark.parametrize("path", [SHIPPED, GROUNDED], ids=["classroom", "transfer"])
def test_shipped_backbone_reproduces_its_recorded_held_out_numbers(path):
    torch.set_num_threads(2)
    vlm, tok, cfg, ckpt = load_stage0(path, preset="classroom")
    recorded = ckpt["metrics"]
    want = stage0_settings("classroom")                         # today's recipe, so the README's command regenerates it
    base = ckpt["settings"].get("init_settings", ckpt["settings"])       # a continued backbone: the one it continued
    assert base["manip"] == want["manip"] and base["steps"] == want["steps"]
    assert base["train_seeds"][1] - base["train_seeds"][0] == want["n_train"]
    if path == GROUNDED:
        from minimotovla.train.stage0_eval import ground_metrics

        assert ckpt["settings"]["ground"] > 0 and ckpt["settings"]["init"] == "data/stage0_classroom.pt"
        held = load_scenes("heldout", "classroom", cfg.vlm.vision.image_size, progress=False)
        got = ground_metrics(vlm, tok, held)
        assert got["heldout_exact"] == pytest.approx(recorded["ground"]["heldout_exact"], abs=0.05)
        assert got["train_exact"] == pytest.approx(recorded["ground"]["train_exact"], abs=0.05)
    held = load_scenes("heldout", "classroom", cfg.vlm.vision.image_size, progress=False)  # rendered once, cached
    assert len(held["seeds"]) == recorded["n_scenes"]
    got = evaluate(vlm, tok, held)
    for k in RATES:   # greedy answers can flip where two logits tie to float precision (other thread counts)
        assert got[k] == pytest.approx(recorded[k], abs=0.01), k
    for k in PIXELS:
        assert got[k] == pytest.approx(recorded[k], abs=0.1), k
    assert got["exists_acc"] > 0.9 and got["detect_centre_err_median_px"] < 5   # it sees (blind: 0.56, 15 px)


def test_the_regenerating_command_runs_in_the_smoke_preset(tmp_path):
    env = {**os.environ, "MINIMOTOVLA_HOME": str(tmp_path), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "minimotovla", "train", "--stage", "0", "--preset", "smoke", "--threads", "1",
           "--no-progress"]
    res = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    vlm, tok, cfg, ckpt = load_stage0(tmp_path / "checkpoints" / "smoke" / "stage0.pt", preset="smoke")
    assert ckpt["settings"]["preset"] == "smoke" and ckpt["settings"]["aux_weight"] > 0
