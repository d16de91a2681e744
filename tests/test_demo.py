"""`make demo`: every step runs in the tiny preset and writes what it says."""
import json

import pytest

from minimotovla import demo


def test_flow_matching_step_writes_figure_and_metrics(tmp_path):
    written = demo.run(tmp_path, preset="tiny", only=["flow_matching"])
    assert [p.name for p in written] == ["flow_matching.png", "flow_matching.json"]
    assert (tmp_path / "flow_matching.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((tmp_path / "flow_matching.json").read_text())
    assert metrics["preset"] == "tiny" and metrics["seed"] == demo.DEMO_SEED
    assert 0 <= metrics["obstacle_collision_rate_flow"] <= 1 and metrics["obstacle_collision_rate_mse"] > 0.5


def test_unknown_step_is_named():
    with pytest.raises(ValueError, match="unknown demo step"):
        demo.run("/nonexistent", preset="tiny", only=["nope"])


def test_pipeline_steps_on_tiny(tmp_path, tiny_datasets, monkeypatch):
    # tiny_datasets lives in <home>/datasets/tiny: point the outputs root there so the demo reuses it.
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tiny_datasets.parents[1]))
    written = demo.run(tmp_path, preset="tiny", only=["world", "lift", "viewer"])
    names = [p.name for p in written]
    assert names == ["world_episodes.png", "world_datasets.json", "lifting_report.json", "viewer_episode.html"]
    report = json.loads((tmp_path / "lifting_report.json").read_text())
    assert set(report) == {"unlabeled", "human"}
    assert report["unlabeled"]["kept"] > 0 and report["unlabeled"]["metrics"]["err_3d_mm"]["median"] > 0
    assert 0.1e6 < (tmp_path / "viewer_episode.html").stat().st_size < 4e6
    rows = json.loads((tmp_path / "world_datasets.json").read_text())["rows"]
    assert {r["dataset"] for r in rows} == {"labeled", "unlabeled", "human"}


def test_method_steps_on_tiny(tmp_path, tiny_datasets, monkeypatch):
    """train (stage 1 + 2 of MotoVLA (R + H), stage 2 of pi0 (B)) and evaluate (report, videos, 3D replay)."""
    from minimotovla.train.stage0 import train_stage0

    home = tiny_datasets.parents[1]
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(home))
    if not (home / "checkpoints" / "tiny" / "stage0.pt").exists():
        train_stage0("tiny", root=home, progress=False)
    written = demo.run(tmp_path, preset="tiny", only=["train", "evaluate"])
    names = [p.name for p in written]
    assert names[:3] == ["stage1.pt", "stage2.pt", "stage2.pt"] and "viewer_rollout.html" in names
    assert all(p.exists() for p in written)
    table = (tmp_path / "experiment" / "table.md").read_text()
    for row in ("pi0 (B)", "MotoVLA (R + H)", "scripted expert (ceiling)", "random actions (floor)"):
        assert row in table
    for variant in ("pi0", "motovla-rh"):            # a success and a failure of each task, those there are
        run = tmp_path / "experiment" / "runs" / variant / "seed0"
        rows = json.loads((run / "summary.json").read_text())["episodes"]
        want = sum(len({bool(e["success"]) for e in rows if e["task"] == t}) for t in {e["task"] for e in rows})
        assert len(list((run / "examples" / "videos").glob("*.webm"))) == want
    again = demo.run(tmp_path, preset="tiny", only=["train", "evaluate"])      # a second run reuses everything
    from minimotovla.evaluate.experiment_report import run_tag

    assert run_tag(demo.demo_experiment("classroom")) == "_steps400-preset_boxes"   # the folders run_experiment writes
    assert [p.name for p in again] == names


def test_the_showing_steps_on_tiny(tmp_path, tiny_datasets, monkeypatch):
    """stage1_view (two viewer pages of stage 1's predictions) and shipped (the data/ policies on fresh scenes,
    a table, a video of a success and of a failure where the task has them)."""
    import json

    from minimotovla.demo_views import SHIPPED_SEED_START, success_and_failure
    from minimotovla.train.stage0 import train_stage0

    home = tiny_datasets.parents[1]
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(home))
    if not (home / "checkpoints" / "tiny" / "stage0.pt").exists():
        train_stage0("tiny", root=home, progress=False)
    written = demo.run(tmp_path, preset="tiny", only=["stage1_view", "shipped"])
    names = [p.name for p in written]
    assert names[:3] == ["viewer_stage1_human.html", "viewer_stage1_robot.html", "stage1_view.json"]
    assert all(p.exists() for p in written)
    views = json.loads((tmp_path / "stage1_view.json").read_text())
    assert {v["dataset"] for v in views.values()} == {"human", "unlabeled"}
    table = (tmp_path / "shipped" / "table.md").read_text()
    for row in ("pi0 (B)", "MotoVLA (R)", "MotoVLA (R + H)"):
        assert f"| {row} |" in table
    res = json.loads((tmp_path / "shipped" / "results.json").read_text())
    assert res["pi0"]["seeds"] == {"red_cube_on_plate": [SHIPPED_SEED_START]}
    videos = list((tmp_path / "shipped").glob("*/examples/videos/*.webm"))
    assert len(videos) == 3                                   # one episode each: a success or a failure
    eps = [{"task": "t", "seed": 1, "success": False}, {"task": "t", "seed": 2, "success": True},
           {"task": "t", "seed": 3, "success": True}, {"task": "u", "seed": 4, "success": False}]
    assert success_and_failure(eps, "t") == [2, 1] and success_and_failure(eps, "u") == [4]
