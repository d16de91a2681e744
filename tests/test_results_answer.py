"""What the transfer experiment answers (evaluate/results_answer.py), on made-up inputs whose answer is known."""
import json

import pytest

from minimotovla.evaluate import results_answer as ra

NAMES = {"pi0": "pi0 (B)", "motovla-r": "MotoVLA (R)", "motovla-rh": "MotoVLA (R + H)", "motovla-rh-lto": "control"}


def _contrast(name, row, tasks, diffs):
    return {"name": name, "row": row, "tasks": tasks, "mean": 0.2, "ci": [0.1, 0.3],
            "differences": [{"against": a, "diff": d, "ci": [d - 0.05, d + 0.05]} for a, d in diffs],
            "answer": "yes" if all(d - 0.05 > 0 for _, d in diffs) else "no"}


def test_an_answer_is_yes_only_when_every_contrast_of_the_question_is():
    r = {"contrasts": {"seeds": [0, 1], "episodes_per_task": 50, "primary": [
        _contrast("human-video transfer", "motovla-rh", ["slide_red_cube_away"], [("pi0", 0.2), ("motovla-rh-lto", 0.1)]),
        _contrast("robot-video transfer, MotoVLA (R)", "motovla-r", ["wipe_towel"], [("pi0", 0.2), ("motovla-rh-lto", 0.2)]),
        _contrast("robot-video transfer, MotoVLA (R + H)", "motovla-rh", ["wipe_towel"],
                  [("pi0", 0.2), ("motovla-rh-lto", 0.0)])]}}
    text = "\n".join(ra.answer_lines(r, NAMES))
    assert "**Human-video transfer: yes.**" in text and "**Robot-video transfer: no.**" in text
    assert "+20.0 points [15.0, 25.0] against pi0 (B)" in text and "+10.0 points [5.0, 15.0] against control" in text
    assert "Training seeds 0, 1, 50 episodes per task and seed" in text


def _cell(model, position, velocity, onset=None):
    cell = {"model_expected_mm": model, "constant_position_mm": position, "constant_velocity_mm": velocity}
    return {**cell, "onset": {"sensitivity": onset} if onset else None}


def _report(variant_cells):
    """A probe report: variant -> list over seeds of {task: cell} (robot demonstrations only)."""
    return {"checkpoints": [{"variant": v, "display": v, "seed": s, "scores": {"robot": cells}}
                            for v, seeds in variant_cells.items() for s, cells in enumerate(seeds)]}


def test_probe_cells_are_the_ratio_to_the_better_baseline_and_the_mean_sensitivity():
    rep = _report({"motovla-rh": [{"slide_red_cube_away": _cell(6.0, 12.0, 8.0, onset=1.5),
                                   "wipe_towel": _cell(9.0, 10.0, 30.0, onset=2.5)},
                                  {"slide_red_cube_away": _cell(4.0, 8.0, 16.0),          # no onset samples
                                   "wipe_towel": _cell(3.0, 6.0, 6.0, onset=1.0)}]})
    cells = ra.probe_cells(rep)["motovla-rh"]
    assert cells["robot"]["slide_red_cube_away"] == [pytest.approx(0.75), pytest.approx(0.5)]
    assert cells["robot"]["wipe_towel"] == [pytest.approx(0.9), pytest.approx(0.5)]
    assert cells["onset"]["robot"] == [pytest.approx(2.0), pytest.approx(1.0)]   # per seed: over its onset tasks


def test_the_chain_says_learned_then_erased_when_the_ratios_say_so(tmp_path):
    """Stage 1 below 1 on every new motion, above 1 after stage 2: learned, does not survive; no file: no lines."""
    tasks = ("slide_red_cube_away", "press_button_twice", "turn_blue_cube", "wipe_towel", "knock_over_can")
    folder = tmp_path / ra.FINAL / "probe"
    assert ra.probe_lines(tmp_path, NAMES) == []
    for stage, model in (("stage1", 6.0), ("after_stage2", 15.0)):
        (folder / stage).mkdir(parents=True)
        rep = _report({"motovla-rh": [{t: _cell(model, 10.0, 12.0, onset=1.4) for t in tasks}] * 2})
        for c in rep["checkpoints"]:
            c["scores"]["human"] = {t: _cell(8.0, 10.0, 12.0, onset=1.2) for t in tasks[:3]}
        (folder / stage / "transfer.json").write_text(json.dumps(rep))
    text = "\n".join(ra.probe_lines(tmp_path, NAMES))
    assert "**Stage 1 learns the new motions**" in text and "is 0.60-0.60." in text
    assert "0.80-0.80 on the hand's own demonstrations, 0.60-0.60 on the gripper's: crossed inside stage 1" in text
    assert "**The motion does not survive stage 2**: after stage 2 the same weights are at 1.50-1.50, worse" in text
    assert "**The instruction is read at onset** (stage 1): 1.40 (robot) / 1.20 (human)" in text
    assert "| MotoVLA (R + H) | stage 1 | 0.600 ± 0.000 |" in text
