"""The episode file format round-trips and rejects bad files clearly."""
import numpy as np
import pytest

from minimotovla.datasets.episode import (
    Episode,
    EpisodeError,
    load_episode,
    load_labels,
    load_scene,
    read_manifest,
    save_episode,
    write_manifest,
)


def dummy_episode(T=3, H=8, W=10, robot=True) -> Episode:
    rng = np.random.default_rng(0)
    names = ["world", "base_link", "cube"]
    return Episode(
        rgb=rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 1.5, (T, H, W)).astype(np.float32),
        mask=rng.random((T, H, W)) > 0.5, seg_body=rng.integers(-1, 3, (T, H, W)).astype(np.int16),
        K=np.array([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]]), T_world_cam=np.eye(4), T_world_base=np.eye(4),
        body_names=names, body_pos=rng.normal(size=(T, 3, 3)), body_quat=np.tile([1.0, 0, 0, 0], (T, 3, 1)),
        geom_body=np.array([1, 2], dtype=np.int32), geom_type=["box", "sphere"], geom_size=np.ones((2, 3)),
        geom_pos=np.zeros((2, 3)), geom_quat=np.tile([1.0, 0, 0, 0], (2, 1)), geom_rgba=np.ones((2, 4)),
        instruction="put the red cube on the plate", task="red_cube_on_plate", embodiment="robot" if robot else "human",
        seed=7, success=True, embodiment_bodies=["base_link"],
        q=rng.normal(size=(T, 7)) if robot else None, actions=rng.normal(size=(T - 1, 7)) if robot else None,
        extra={"dataset": "labeled"})


@pytest.mark.parametrize("robot", [True, False])
def test_roundtrip(tmp_path, robot):
    ep = dummy_episode(robot=robot)
    path = save_episode(ep, tmp_path / "ep.npz")
    back = load_episode(path)
    for name in ("rgb", "depth", "mask", "seg_body", "body_pos", "geom_rgba"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ep, name))
    assert back.instruction == ep.instruction and back.seed == 7 and back.extra == {"dataset": "labeled"}
    assert (back.q is None) == (not robot)
    assert not list(tmp_path.glob(".*tmp*")), "temporary file left behind"


def test_the_scene_alone_is_the_episodes_bodies_camera_and_image_size(tmp_path):
    """``load_scene`` against ``load_episode`` of the same file; a wrong seed and a broken file are refused."""
    ep = dummy_episode(T=4)
    path = save_episode(ep, tmp_path / "ep.npz")
    sc, back = load_scene(path, seed=7), load_episode(path)
    for name in ("body_pos", "K", "T_world_cam"):
        np.testing.assert_array_equal(sc[name], getattr(back, name))
    assert sc["body_names"] == back.body_names and sc["image_size"] == back.image_size == (8, 10)
    with pytest.raises(EpisodeError, match="seed"):
        load_scene(path, seed=8)
    (tmp_path / "bad.npz").write_bytes(path.read_bytes()[:200])
    with pytest.raises(EpisodeError):
        load_scene(tmp_path / "bad.npz")


def test_the_labels_alone_are_the_episodes_q_actions_and_metadata(tmp_path):
    """``load_labels`` against ``load_episode`` of the same file; a human video has none; labels whose length
    disagrees with the frames are refused."""
    from minimotovla.datasets.npz import load_npz, save_npz

    ep = dummy_episode(T=4)
    path = save_episode(ep, tmp_path / "ep.npz")
    lab, back = load_labels(path), load_episode(path)
    np.testing.assert_array_equal(lab["q"], back.q)
    np.testing.assert_array_equal(lab["actions"], back.actions)
    assert (lab["seed"], lab["task"], lab["instruction"]) == (back.seed, back.task, back.instruction)
    human = load_labels(save_episode(dummy_episode(robot=False), tmp_path / "human.npz"))
    assert human["q"] is None and human["actions"] is None
    data, meta = load_npz(path, EpisodeError, "episode")
    save_npz(tmp_path / "short.npz", meta, {**data, "actions": data["actions"][:2]})   # 2 actions for 4 frames
    with pytest.raises(EpisodeError, match="actions"):
        load_labels(tmp_path / "short.npz")


def test_bad_shapes_rejected(tmp_path):
    ep = dummy_episode()
    ep.depth = ep.depth[:, :4]
    with pytest.raises(EpisodeError, match="depth"):
        save_episode(ep, tmp_path / "ep.npz")
    assert not (tmp_path / "ep.npz").exists()


def test_nan_and_unknown_embodiment_rejected():
    ep = dummy_episode()
    ep.depth[0, 0, 0] = np.nan
    with pytest.raises(EpisodeError, match="NaN"):
        ep.validate()
    ep = dummy_episode()
    ep.embodiment = "alien"
    with pytest.raises(EpisodeError, match="embodiment"):
        ep.validate()


def test_missing_and_truncated_files(tmp_path):
    with pytest.raises(EpisodeError, match="not found"):
        load_episode(tmp_path / "nope.npz")
    path = save_episode(dummy_episode(), tmp_path / "ep.npz")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeError, match="corrupt or truncated"):
        load_episode(tmp_path / "cut.npz")


def test_manifest(tmp_path):
    with pytest.raises(EpisodeError, match="not found"):
        read_manifest(tmp_path / "missing")
    with pytest.raises(EpisodeError, match="manifest"):
        read_manifest(tmp_path)
    write_manifest(tmp_path, [{"file": "b.npz"}, {"file": "a.npz"}])
    assert [r["file"] for r in read_manifest(tmp_path)] == ["a.npz", "b.npz"]


def test_pointcloud_roundtrip_and_errors(tmp_path):
    from minimotovla.datasets.pointcloud import DynamicPointCloud, PointCloudError, load_pointcloud, save_pointcloud

    rng = np.random.default_rng(1)
    pc = DynamicPointCloud(points=rng.normal(size=(5, 4, 3)).astype(np.float32), valid=np.ones((5, 4), bool),
                           tracks_2d=np.zeros((5, 4, 2), np.float32), query_frame=2, K=np.eye(3),
                           T_world_cam=np.eye(4), task="t", embodiment="human")
    back = load_pointcloud(save_pointcloud(pc, tmp_path / "pc.npz"))
    np.testing.assert_array_equal(back.points, pc.points)
    assert back.query_frame == 2 and back.embodiment == "human" and back.points_gt is None
    pc.query_frame = 9
    with pytest.raises(PointCloudError, match="query_frame"):
        save_pointcloud(pc, tmp_path / "bad.npz")
    with pytest.raises(PointCloudError, match="not found"):
        load_pointcloud(tmp_path / "none.npz")
