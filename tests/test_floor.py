"""The floor check of the video-only tasks: its rule by hand, and a small run end to end."""
import json
import subprocess
import sys

import pytest

from minimotovla.evaluate.floor import ROWS, markdown, run_floor, verdict, video_only_tasks
from minimotovla.evaluate.policy import PolicySpec
from minimotovla.sim import tasks_for


def test_video_only_tasks_are_those_no_labeled_demo_shows():
    tasks = video_only_tasks()
    assert not set(tasks) & set(tasks_for("labeled"))
    assert {"knock_over_can", "push_button", "red_cube_in_cup", "slide_red_cube_away", "wipe_towel"} <= set(tasks)


def test_verdict_by_hand():
    good = {"expert": 1.0, "random": 0.02, "pi0": 0.08, "privileged": 0.1}
    assert verdict(good, 0.98) == (True, "discriminates")
    ok, why = verdict({**good, "pi0": 0.46}, None)
    assert not ok and "pi0 is 44 points above random" in why
    ok, why = verdict({**good, "expert": 0.9}, 0.5)
    assert not ok and "expert succeeds in 90 %" in why and "hand succeeds in 50 %" in why


def test_a_small_floor_run(tmp_path):
    """Every row is the expert or random here (no training): the table, the JSON, the folders."""
    specs = {"expert": PolicySpec("expert"), "random": PolicySpec("random"), "pi0": PolicySpec("random"),
             "privileged": PolicySpec("random")}
    rep = run_floor("tiny", ["press_button_twice", "wipe_towel"], 2, 0, tmp_path, workers=1, progress=False,
                    specs=specs)
    for t in ("press_button_twice", "wipe_towel"):
        r = rep["tasks"][t]
        assert r["expert"]["success"] == 1.0 and r["random"]["n"] == 2
        assert r["passes"] == (r["human"] in (None, 1.0) and r["pi0"]["success"] - r["random"]["success"] <= 0.1
                               and r["privileged"]["success"] - r["random"]["success"] <= 0.1)
    assert rep["tasks"]["press_button_twice"]["human"] == 1.0 and rep["tasks"]["wipe_towel"]["human"] is None
    assert all((tmp_path / row / "summary.json").exists() for row in ROWS)
    assert "| `wipe_towel` | unlabeled |" in markdown(rep)
    json.dumps(rep)


@pytest.mark.parametrize("args,msg", [(["--tasks", "juggle"], "--tasks must be distinct task names"),
                                      (["--episodes", "0"], "--episodes")])
def test_bad_input(args, msg, tmp_path):
    p = subprocess.run([sys.executable, "-m", "minimotovla", "floor", *args, "--out", str(tmp_path / "f")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and msg in p.stderr and p.stderr.startswith("error:")
    assert not (tmp_path / "f").exists()
