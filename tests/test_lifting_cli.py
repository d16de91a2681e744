"""The dataset loop and the `lift` command: caching, drops, report, atomic files."""
import json

import numpy as np
from test_lifting import synthetic_episode

from minimotovla.datasets.episode import save_episode, write_manifest
from minimotovla.datasets.pointcloud import load_pointcloud
from minimotovla.lifting.cli import lift_dataset
from minimotovla.lifting.pipeline import LiftConfig


def _dataset(folder):
    rows = []
    for i, step in enumerate([(1.0, 0.5), (-0.8, 0.7), (0.5, 0.5)]):
        ep = synthetic_episode(T=8, step=step, seed=i)
        if i == 2:
            ep.mask[:] = False  # nothing detected: this episode must be dropped, with its reason
        save_episode(ep, folder / f"ep_{i:05d}.npz")
        rows.append({"file": f"ep_{i:05d}.npz", "T": ep.T})
    write_manifest(folder, rows)
    return folder


def test_lift_dataset_keeps_drops_and_caches(tmp_path):
    src, out = _dataset(tmp_path / "src"), tmp_path / "out"
    cfg = LiftConfig(n_points=40)
    report = lift_dataset(src, out, cfg, progress=False)
    assert report["kept"] == 2 and report["dropped_count"] == 1
    assert "mask is empty" in report["dropped"][0]["reason"]
    assert report["metrics"]["err_3d_mm"]["median"] < 1.0 and report["throughput"]["lifted_frames"] == 24
    pc = load_pointcloud(out / "ep_00000.npz")
    assert pc.points.shape == (8, 40, 3) and pc.points_gt.shape == (8, 40, 3) and pc.episode == "ep_00000.npz"
    rows = json.loads((out / "manifest.json").read_text())["episodes"]
    assert [r["file"] for r in rows] == ["ep_00000.npz", "ep_00001.npz"]
    assert json.loads((out / "report.json").read_text())["kept"] == 2
    assert not list(out.glob(".*tmp*"))
    again = lift_dataset(src, out, cfg, progress=False)          # cached: nothing is lifted again
    assert again["throughput"] == {**report["throughput"], "cached": True} and again["metrics"] == report["metrics"]
    other = lift_dataset(src, out, LiftConfig(n_points=20), progress=False)  # other settings: lifted again
    assert other["throughput"]["lifted_frames"] == 24 and load_pointcloud(out / "ep_00000.npz").n == 20


def test_min_valid_fraction_drops_episodes(tmp_path):
    src = _dataset(tmp_path / "src")
    report = lift_dataset(src, tmp_path / "out", LiftConfig(n_points=40, min_valid_fraction=1.01), progress=False)
    assert report["kept"] == 0 and report["dropped_count"] == 3
    assert not (tmp_path / "out" / "ep_00000.npz").exists()


def test_cli_lifts_a_folder(tmp_path, capsys):
    from minimotovla.__main__ import main

    src = _dataset(tmp_path / "src")
    assert main(["lift", "--src", str(src), "--out", str(tmp_path / "o"), "--n-points", "16",
                 "--depth-source", "mono", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "3D med" in text and "mask-render-mono_points-n16" in text and "1 dropped" in text
    pc = load_pointcloud(tmp_path / "o" / "ep_00001.npz")
    assert pc.depth_source == "mono" and pc.n == 16 and np.isfinite(pc.extra["mono_scale"])


def test_cli_lifts_the_video_folders_of_a_preset_of_more_videos(tmp_path, monkeypatch, capsys):
    """``lift --preset transfer --dataset human`` lifts the transfer preset's ``human_<n>`` folder (the one its
    stage 1 reads, ``sim/generate.py: video_dir``) into the lifted folder of that name, as ``ensure_lifted`` does."""
    from minimotovla.__main__ import main
    from minimotovla.lifting import cli
    from minimotovla.sim import generate

    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path))
    monkeypatch.setattr(generate, "ensure_datasets", lambda **k: None)
    src = generate.video_dir("transfer", "human", tmp_path)
    _dataset(src)
    lifted = []
    monkeypatch.setattr(cli, "lift_dataset", lambda s, o, *a, **k: lifted.append((s, o)) or
                        {"kept": 1, "n_episodes": 1, "dropped_count": 0})
    monkeypatch.setattr(cli, "format_report", lambda name, report: name)
    assert main(["lift", "--preset", "transfer", "--dataset", "human", "--no-progress"]) == 0
    assert src.name == f"human_{generate.VIDEOS['transfer']['human']}"
    assert lifted == [(src, tmp_path / "lifted" / "classroom" / src.name / LiftConfig(n_queries=4).variant())]


def test_changed_or_corrupt_sources_are_not_served_from_the_cache(tmp_path):
    src, out = _dataset(tmp_path / "src"), tmp_path / "out"
    cfg = LiftConfig(n_points=40)
    lift_dataset(src, out, cfg, progress=False)
    save_episode(synthetic_episode(T=6, step=(0.3, 0.3), seed=7), src / "ep_00000.npz")  # regenerated
    data = (src / "ep_00001.npz").read_bytes()
    (src / "ep_00001.npz").write_bytes(data[: len(data) // 3])                        # truncated
    report = lift_dataset(src, out, cfg, progress=False)
    assert report["throughput"]["lifted_frames"] == 6 and load_pointcloud(out / "ep_00000.npz").T == 6
    reasons = {d["file"]: d["reason"] for d in report["dropped"]}
    assert "corrupt or truncated" in reasons["ep_00001.npz"] and not (out / "ep_00001.npz").exists()


def test_cli_bad_input_gives_a_clear_message(tmp_path, capsys):
    from minimotovla.__main__ import main

    assert main(["lift", "--src", str(tmp_path / "s"), "--out", str(tmp_path / "o"), "--n-points", "0"]) == 2
    assert "--n-points must be an integer in 1..10,000" in capsys.readouterr().err
    assert main(["lift", "--src", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "dataset directory not found" in capsys.readouterr().err


def test_a_finished_lift_is_known_without_reading_its_clouds(tmp_path, monkeypatch):
    """``up_to_date``: true after a lift (one episode dropped, two kept), false once a source episode or a cloud
    file changed, or the settings differ, or the report says interrupted (``ensure_lifted`` lifts again then)."""
    import os

    from minimotovla.lifting import cli

    src, out, cfg = _dataset(tmp_path / "src"), tmp_path / "out", LiftConfig(n_points=16)
    assert not cli.up_to_date(src, out, cfg)
    lift_dataset(src, out, cfg, progress=False)
    assert cli.up_to_date(src, out, cfg) and not cli.up_to_date(src, out, LiftConfig(n_points=32))
    monkeypatch.setattr(cli, "load_pointcloud", lambda *a: (_ for _ in ()).throw(AssertionError("read a cloud")))
    assert cli.up_to_date(src, out, cfg)                                   # no cloud read
    monkeypatch.undo()
    os.utime(src / "ep_00001.npz", ns=(1, 1))                              # a regenerated source episode
    assert not cli.up_to_date(src, out, cfg)
    lift_dataset(src, out, cfg, progress=False)
    assert cli.up_to_date(src, out, cfg)
    os.utime(out / "ep_00000.npz", ns=(1, 1))                              # a cloud file replaced
    assert not cli.up_to_date(src, out, cfg)
    lift_dataset(src, out, cfg, progress=False)
    report = json.loads((out / "report.json").read_text())
    (out / "report.json").write_text(json.dumps({**report, "interrupted": True}))
    assert not cli.up_to_date(src, out, cfg)
