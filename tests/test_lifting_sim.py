"""Lifting on real simulator episodes (the tiny preset), checked against the simulator's own truth."""
import numpy as np
import pytest

from minimotovla.datasets.episode import load_episode, read_manifest
from minimotovla.geometry import unproject
from minimotovla.lifting.cli import lift_dataset
from minimotovla.lifting.metrics import ground_truth, lift_with_truth, summarize
from minimotovla.lifting.pipeline import LiftConfig, sample_pixels, table_reference


def _episode(root, dataset):
    return load_episode(root / dataset / read_manifest(root / dataset)[0]["file"])


@pytest.fixture(scope="module")
def episodes(tiny_datasets):
    return {"robot": _episode(tiny_datasets, "labeled"), "human": _episode(tiny_datasets, "human")}


@pytest.mark.parametrize("emb", ["robot", "human"])
def test_ground_truth_follows_the_bodies(episodes, emb):
    """A body-fixed point, moved with its body's recorded pose, lands on that body in the
    other frames' segmentation (an independent check of poses, K and T_world_cam)."""
    ep = episodes[emb]
    t = int(np.argmax(ep.mask.sum((1, 2))))
    uv = sample_pixels(ep.mask[t], 50, np.random.default_rng(0))
    tracks, points, visible = ground_truth(ep, uv, t)
    np.testing.assert_allclose(tracks[t], uv, atol=1e-3)
    assert visible[t].all()
    body = ep.seg_body[t, uv[:, 1].astype(int), uv[:, 0].astype(int)]
    hits = []
    for k in range(ep.T):
        u, v = np.rint(tracks[k, visible[k]]).astype(int).T
        hits.append(ep.seg_body[k, v, u] == body[visible[k]])
    assert np.mean(np.concatenate(hits)) > 0.9


def test_table_pixels_lie_on_the_table_plane(episodes):
    ep = episodes["robot"]
    uv, normal, offset = table_reference(ep, 0)
    X = unproject(uv.astype(float), ep.depth[0, uv[:, 1], uv[:, 0]].astype(float), ep.K)  # (k, 3) camera frame
    assert len(uv) > 100 and np.median(np.abs(X @ normal - offset)) < 0.002


@pytest.mark.parametrize("emb", ["robot", "human"])
def test_lift_real_episode(episodes, emb):
    ep = episodes[emb]
    pc = lift_with_truth(ep, LiftConfig(n_points=100))
    t = pc.query_frame
    assert pc.points.shape == (ep.T, 100, 3) and pc.valid[t].all() and pc.embodiment == emb
    np.testing.assert_allclose(pc.points[t], pc.points_gt[t], atol=1e-5)  # metric depth: exact at t
    # the colour detector finds skin, forearm included, while the human mask is the hand only (palm and
    # fingers, about half the skin pixels): its IoU against the hand mask is lower for the human
    assert summarize([pc])["valid_fraction"] > 0 and (0.3 if emb == "robot" else 0.2) < pc.extra["mask_iou_mean"] <= 1
    for align in ("points", "table"):
        mono = lift_with_truth(ep, LiftConfig(n_points=100, depth_source="mono", align=align))
        np.testing.assert_allclose(mono.extra["align_a"], mono.extra["exact_a"], rtol=0.05)
        err = 1000 * np.linalg.norm(mono.points[t] - mono.points_gt[t], axis=-1)
        assert np.median(err) < 30  # 1 % depth noise at about 1 m, plus the alignment error


def test_lift_dataset_on_tiny(tiny_datasets, tmp_path):
    report = lift_dataset(tiny_datasets / "labeled", tmp_path / "out", LiftConfig(), progress=False)
    assert report["kept"] + report["dropped_count"] == report["episodes"] == len(read_manifest(tiny_datasets / "labeled"))
    assert report["kept"] >= 1 and report["metrics"]["err_3d_mm"]["median"] is not None
