"""The stage-0 backbone shipped in data/ (the stand-in for the downloaded PaliGemma weights):
it loads, it reproduces the held-out numbers recorded when it was trained, and the command
that regenerates it still runs (smoke preset)."""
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
RATES = ("exists_acc", "list_f1", "list_exact", "detect_iou50")                   # fractions
PIXELS = ("detect_centre_err_px", "detect_centre_err_median_px")                  # pixels of the 96-px input


def test_the_backbone_ships_and_is_found():
    assert SHIPPED.is_file(), "data/stage0_classroom.pt is missing (see data/README.md to regenerate it)"
    assert shipped_stage0_path("classroom") == SHIPPED
    assert SHIPPED.stat().st_size < 10e6                                             # a few MB


def test_shipped_backbone_reproduces_its_recorded_held_out_numbers():
    torch.set_num_threads(2)
    vlm, tok, cfg, ckpt = load_stage0(SHIPPED, preset="classroom")
    recorded = ckpt["metrics"]
    want = stage0_settings("classroom")                         # today's recipe, so the README's command regenerates it
    assert ckpt["settings"]["manip"] == want["manip"] and ckpt["settings"]["steps"] == want["steps"]
    assert ckpt["settings"]["train_seeds"][1] - ckpt["settings"]["train_seeds"][0] == want["n_train"]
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
