"""The trained policies shipped in data/ (train/shipped.py): each loads as its variant, holds the detector
it needs (once, shared with its frozen VLM), refuses a file that does not fit (another config, variant,
preset or backbone), and rolls out its recorded validation episodes with the recorded outcomes."""
from pathlib import Path

import pytest
import torch

from minimotovla.train import shipped
from minimotovla.train.policy import load_policy
from minimotovla.train.runs import load_run
from minimotovla.utils import BadInput

ROOT = Path(__file__).resolve().parents[1]


def _edited(src: Path, dst: Path, edit) -> Path:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    edit(ckpt)
    torch.save(ckpt, dst)
    return dst


@pytest.mark.parametrize("variant", shipped.VARIANTS)
def test_each_policy_ships_small_and_loads_as_its_variant(variant):
    path = shipped.shipped_policy_path(variant)
    assert path == ROOT / "data" / f"policy_transfer_{variant}.pt" and path.is_file()
    assert path.stat().st_size < 10e6                                                     # a few MB
    policy = shipped.load_shipped(variant)
    assert policy.variant == variant and policy.detector is not None                      # a boxes policy
    ckpt = load_run(path, stage=2, variant=variant)
    assert "optimizer" not in ckpt and ckpt["best"] is None and ckpt["settings"]["preset"] == "transfer"
    vlm = {k[4:]: v for k, v in ckpt["model"].items() if k.startswith("vlm.")}
    assert all(torch.equal(vlm[k], v) for k, v in ckpt["detector"].items())               # the frozen VLM finds boxes
    rec = ckpt["shipped"]["check"]
    assert rec["split"] == "val" and len(rec["outcomes"]) == len(rec["tasks"]) * rec["episodes_per_task"]


def test_a_file_that_does_not_fit_is_refused(tmp_path, monkeypatch):
    src = shipped.shipped_policy_path("motovla-rh")
    wide = _edited(src, tmp_path / "wide.pt",
                   lambda c: c["config"]["predictor"].update(width=2 * c["config"]["predictor"]["width"]))
    with pytest.raises(BadInput, match="does not match|shape|config"):
        load_policy(wide)
    with pytest.raises(BadInput, match="variant"):
        load_run(src, stage=2, variant="pi0")
    with pytest.raises(BadInput, match="no shipped policy"):
        shipped.shipped_policy_path("tracks-2d")
    other = _edited(src, tmp_path / "other.pt", lambda c: c["settings"].update(preset="classroom"))
    monkeypatch.setattr(shipped, "shipped_policy_path", lambda v: other)
    with pytest.raises(BadInput, match="preset 'classroom'"):
        shipped.load_shipped("motovla-rh")
    alien = _edited(src, tmp_path / "alien.pt", lambda c: c["backbone"].update(sha256="0123456789abcdef"))
    monkeypatch.setattr(shipped, "shipped_policy_path", lambda v: alien)
    with pytest.raises(BadInput, match="backbone stage0_transfer.pt 0123456789abcdef, not stage0_transfer.pt"):
        shipped.load_shipped("motovla-rh")


@pytest.mark.parametrize("variant", shipped.VARIANTS)
def test_each_policy_reproduces_its_recorded_validation_episodes(variant):
    torch.set_num_threads(2)
    path = shipped.shipped_policy_path(variant)
    rec = load_run(path)["shipped"]["check"]
    got = shipped.check_episodes(path, rec["tasks"], rec["episodes_per_task"])
    want = rec["outcomes"]
    assert [(o["task"], o["seed"]) for o in got] == [(o["task"], o["seed"]) for o in want]
    # a rollout is a deterministic function of (file, task, seed); another BLAS may flip one borderline episode
    differ = [o["seed"] for o, w in zip(got, want) if o["success"] != w["success"]]
    assert len(differ) <= 1, f"{variant}: outcomes differ on seeds {differ}"
    assert sum(o["steps"] == w["steps"] for o, w in zip(got, want)) >= len(want) - 1


def test_pack_trims_a_run_and_refuses_to_replace_it(tmp_path):
    src = shipped.shipped_policy_path("pi0")                 # itself a stage-2 transfer run with boxes
    with pytest.raises(BadInput, match="replace the run"):
        shipped.pack(src, src)
    ckpt = load_run(src)
    fat = _edited(src, tmp_path / "run.pt", lambda c: c.update(optimizer={"state": {}}, best=c["model"], model={
        k: torch.zeros_like(v) for k, v in c["model"].items()}))          # final weights differ from the best
    rec = shipped.pack(fat, tmp_path / "packed.pt", tasks=("red_cube_on_plate",), episodes=1, workers=1)
    out = load_run(tmp_path / "packed.pt")
    assert "optimizer" not in out and out["best"] is None
    assert all(torch.equal(out["model"][k], v) for k, v in ckpt["model"].items())          # the best weights kept
    assert rec["check"]["outcomes"][0]["task"] == "red_cube_on_plate"
    assert (tmp_path / "packed.pt").stat().st_size <= 1.01 * src.stat().st_size
    bad = _edited(src, tmp_path / "classroom.pt", lambda c: c["settings"].update(preset="classroom"))
    with pytest.raises(BadInput, match="transfer-preset run with boxes"):
        shipped.pack(bad, tmp_path / "never.pt")
    assert not (tmp_path / "never.pt").exists()
