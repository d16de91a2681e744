"""``python -m minimotovla export --format lerobot``: a LeRobotDataset v3.0 folder, read back with pyarrow
and OpenCV alone (no LeRobot, no minimotovla reader): every frame's state and action exactly (float32), every
image within the video codec's loss, the totals, index ranges and tasks of the metadata; and bad input."""
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from minimotovla.__main__ import main
from minimotovla.datasets.episode import Episode, save_episode, write_manifest

H, W = 48, 64
RED, GREEN = "put the red cube on the plate", "put the green cube in the basket"
# The MP4 (MPEG-4 part 2 at the quantizer OpenCV sets, yuv420p) is lossy. The bound asserted is an episode's PSNR
# (measured: 31.8 to 38.0 dB on these episodes, 33.4 to 34.9 dB on the smoke preset's labeled demos); its mean
# absolute error is checked loosely (measured: 2.5 to 3.2 grey levels here, 3.0 to 3.25 on the demos; a third
# of it is the colour subsampling at sharp edges).
MIN_PSNR_DB = 30.0
MAX_MAE = 4.0


def episode(T: int, kind: str = "labeled", instruction: str = RED, seed: int = 0) -> Episode:
    """A small episode: a red block sliding over a smooth colour gradient; random q and actions."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    rgb = np.empty((T, H, W, 3), np.uint8)
    for t in range(T):
        img = np.stack([u * 200 / W + 30, v * 200 / H + 30, np.full(u.shape, 90.0)], -1)
        x0 = 8 + 4 * t + seed
        img[16:32, x0:x0 + 14] = (210, 50, 40)
        rgb[t] = img
    zeros = np.zeros((T, H, W))
    return Episode(
        rgb=rgb, depth=zeros.astype(np.float32) + 1, mask=zeros > 0, seg_body=zeros.astype(np.int16) - 1,
        K=np.eye(3), T_world_cam=np.eye(4), T_world_base=np.eye(4), body_names=["world"],
        body_pos=np.zeros((T, 1, 3)), body_quat=np.tile([1.0, 0, 0, 0], (T, 1, 1)), geom_body=np.zeros(1, np.int32),
        geom_type=["box"], geom_size=np.ones((1, 3)), geom_pos=np.zeros((1, 3)), geom_quat=np.array([[1.0, 0, 0, 0]]),
        geom_rgba=np.ones((1, 4)), instruction=instruction, task="synthetic", seed=seed, success=True,
        embodiment="human" if kind == "human" else "robot",
        q=None if kind == "human" else rng.normal(0, 0.3, (T, 7)),
        actions=rng.normal(0, 0.01, (T - 1, 7)) if kind == "labeled" else None).validate()


def dataset(folder: Path, kinds, lengths=(6, 8, 5), tasks=(RED, GREEN, RED)) -> tuple[Path, list]:
    folder.mkdir(parents=True)
    eps = [episode(T, kind, task, seed=i) for i, (T, kind, task) in enumerate(zip(lengths, kinds, tasks))]
    for i, ep in enumerate(eps):
        save_episode(ep, folder / f"ep_{i:05d}.npz")
    write_manifest(folder, [{"file": f"ep_{i:05d}.npz", "T": ep.T} for i, ep in enumerate(eps)])
    return folder, eps


def export(capsys, *args) -> tuple[int, str]:
    rc = main(["export", "--format", "lerobot", *map(str, args)])
    return rc, capsys.readouterr().err


def read_video(path: Path) -> np.ndarray:
    capture, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    return np.stack(frames)


def read_folder(out: Path) -> dict:
    """Every file of the export, with pyarrow and json."""
    info = json.loads((out / "meta/info.json").read_text())
    data = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    stats = json.loads((out / "meta/stats.json").read_text())
    return {"info": info, "data": data, "episodes": episodes, "tasks": tasks, "stats": stats}


def psnr_mae(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = a.astype(np.float64) - b
    return 10 * np.log10(255**2 / max((d**2).mean(), 1e-12)), float(np.abs(d).mean())


# ------------------------------------------------------------------ a labeled export, read back
def test_a_labeled_export_reads_back_frame_by_frame(tmp_path, capsys):
    src, eps = dataset(tmp_path / "src", ["labeled"] * 3)
    out = tmp_path / "out" / "lerobot"
    rc, err = export(capsys, src, out)
    assert rc == 0, err
    f = read_folder(out)
    info, data, rows = f["info"], f["data"], f["episodes"]
    lengths = [ep.T - 1 for ep in eps]  # the last frame has no action: T - 1 frames each
    assert info["codebase_version"] == "v3.0" and info["fps"] == 5 and info["robot_type"] == "widowx"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(lengths), 2)
    assert info["splits"] == {"train": "0:3"} and len(data["index"]) == sum(lengths)
    assert list(info["features"]) == ["observation.images.front", "observation.state", "action", "timestamp",
                                      "frame_index", "episode_index", "index", "task_index"]
    assert set(data) == set(info["features"]) - {"observation.images.front"}
    video = info["features"]["observation.images.front"]
    assert video["shape"] == [H, W, 3] and video["info"]["video.codec"] == "mpeg4"
    assert video["info"]["video.pix_fmt"] == "yuv420p" and video["info"]["video.fps"] == 5
    assert data["index"] == list(range(sum(lengths)))
    assert f["tasks"] == {"task_index": [0, 1], "task": [RED, GREEN]}
    start = 0
    for e, (ep, row, n) in enumerate(zip(eps, rows, lengths)):
        assert row["episode_index"] == e and row["length"] == n and row["tasks"] == [ep.instruction]
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + n)  # contiguous
        rng = slice(start, start + n)
        np.testing.assert_array_equal(np.array(data["observation.state"][rng], np.float32), ep.q[:n].astype(np.float32))
        np.testing.assert_array_equal(np.array(data["action"][rng], np.float32), ep.actions.astype(np.float32))
        assert data["frame_index"][rng] == list(range(n)) and set(data["episode_index"][rng]) == {e}
        np.testing.assert_allclose(data["timestamp"][rng], np.arange(n) / 5, atol=1e-6)
        assert {f["tasks"]["task"][t] for t in data["task_index"][rng]} == {ep.instruction}
        key = "videos/observation.images.front"
        assert (row[f"{key}/chunk_index"], row[f"{key}/file_index"], row[f"{key}/from_timestamp"]) == (0, e, 0.0)
        assert row[f"{key}/to_timestamp"] == pytest.approx(n / 5)
        path = out / info["video_path"].format(video_key="observation.images.front", chunk_index=0, file_index=e)
        frames = read_video(path)
        assert frames.shape == (n, H, W, 3)
        psnr, mae = psnr_mae(frames, ep.rgb[:n])
        assert psnr > MIN_PSNR_DB and mae < MAX_MAE, (e, psnr, mae)
        start += n


def test_the_statistics_cover_every_feature(tmp_path, capsys):
    src, eps = dataset(tmp_path / "src", ["labeled"] * 3)
    assert export(capsys, src, tmp_path / "out")[0] == 0
    f = read_folder(tmp_path / "out")
    stats, actions = f["stats"], np.concatenate([ep.actions for ep in eps]).astype(np.float32)
    assert set(stats) == set(f["info"]["features"])
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert stats["action"]["count"] == [len(actions)]
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(stats["action"]["max"], actions.max(0))
    image = np.array(stats["observation.images.front"]["mean"])
    assert image.shape == (3, 1, 1) and 0 < image.min() and image.max() < 1
    row = f["episodes"][1]
    assert row["stats/action/count"] == [eps[1].T - 1]
    np.testing.assert_allclose(row["stats/action/min"], eps[1].actions.astype(np.float32).min(0))


def test_episodes_limits_the_export(tmp_path, capsys):
    src, _ = dataset(tmp_path / "src", ["labeled"] * 3)
    assert export(capsys, src, tmp_path / "out", "--episodes", 2)[0] == 0
    f = read_folder(tmp_path / "out")
    assert f["info"]["total_episodes"] == 2 and len(f["episodes"]) == 2
    assert len(list((tmp_path / "out/videos/observation.images.front/chunk-000").iterdir())) == 2


def test_unlabeled_has_no_action_and_human_no_state(tmp_path, capsys):
    """Robot videos with q but no actions (generation keeps neither: then it is the human case) and human videos."""
    for kind, robot, keys in (("unlabeled", "widowx", {"observation.state"}), ("human", "human", set())):
        src, eps = dataset(tmp_path / kind, [kind] * 3)
        out = tmp_path / f"out_{kind}"
        assert export(capsys, src, out)[0] == 0
        f = read_folder(out)
        assert f["info"]["robot_type"] == robot
        assert set(f["info"]["features"]) - {"timestamp", "frame_index", "episode_index", "index", "task_index"} \
            == {"observation.images.front", *keys}
        assert "action" not in f["data"] and ("observation.state" in f["data"]) == bool(keys)
        assert f["info"]["total_frames"] == sum(ep.T for ep in eps)  # no action: every frame
        assert read_video(out / "videos/observation.images.front/chunk-000/file-002.mp4").shape[0] == eps[2].T


def test_a_dataset_name_is_the_presets_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path / "home"))
    dataset(tmp_path / "home/datasets/smoke/human", ["human"] * 3)
    assert export(capsys, "human", tmp_path / "out", "--preset", "smoke", "--episodes", 1)[0] == 0
    assert read_folder(tmp_path / "out")["info"]["total_episodes"] == 1


def test_the_camera_is_the_simulators():
    from minimotovla.datasets import lerobot_format
    from minimotovla.sim import scene

    assert lerobot_format.CAMERA == scene.CAMERA_NAME


# ------------------------------------------------------------------ bad input: one line, exit 2, nothing left
def listing(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None for p in sorted(folder.rglob("*"))}


def refused(capsys, tmp_path, *args, expect: str) -> None:
    before = listing(tmp_path)
    rc, err = export(capsys, *args)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], err
    assert listing(tmp_path) == before  # nothing written, nothing changed, no temporary folder left


def test_a_missing_dataset_is_refused(tmp_path, capsys):
    refused(capsys, tmp_path, tmp_path / "nowhere", tmp_path / "out", expect="neither a dataset name")
    refused(capsys, tmp_path, "labeled", tmp_path / "out", "--preset", "nope", expect="unknown preset")


def test_a_non_empty_out_is_left_untouched(tmp_path, capsys):
    src, _ = dataset(tmp_path / "src", ["labeled"] * 3)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    refused(capsys, tmp_path, src, tmp_path / "out", expect="is not empty")
    refused(capsys, tmp_path, src, src / "inside", expect="nested")


def test_actions_required_but_missing_is_refused(tmp_path, capsys):
    src, _ = dataset(tmp_path / "src", ["unlabeled"] * 3)
    refused(capsys, tmp_path, src, tmp_path / "new/out", "--require-actions", expect="has no actions")


def test_a_failure_half_way_leaves_nothing(tmp_path, capsys):
    src, _ = dataset(tmp_path / "src", ["labeled", "labeled", "unlabeled"])  # the third has no actions
    refused(capsys, tmp_path, src, tmp_path / "new/out", expect="same features in every episode")
    (src / "ep_00001.npz").write_bytes(b"not an episode")
    refused(capsys, tmp_path, src, tmp_path / "out", expect="ep_00001.npz")
