"""The stage-1 prediction view (viewer/stage1.py): its "true future" is the lifted cloud itself, c frames on,
its errors are those recomputed from the lifted cloud, its chunks tile the video, and it exports to a page."""
import numpy as np
import pytest
import torch

from minimotovla.geometry import transform_points
from minimotovla.utils import BadInput
from minimotovla.viewer import stage1 as view
from minimotovla.viewer.recording import Recording


@pytest.fixture(scope="module")
def run(tiny_datasets, tmp_path_factory):
    """A 3-step stage-1 run of MotoVLA (R + H) in a home of its own (the tiny datasets copied, a tiny stage 0):
    the shared home's runs belong to other tests, and never-worse would keep a longer one there."""
    import shutil
    from pathlib import Path

    from minimotovla.train.stage0 import train_stage0
    from minimotovla.train.stage1 import train_stage1

    root = tmp_path_factory.mktemp("stage1_view_home")
    shutil.copytree(Path(tiny_datasets), root / "datasets" / "tiny")
    torch.set_num_threads(1)
    train_stage0("tiny", root=root, progress=False)
    return root, train_stage1("tiny", "motovla-rh", root=root, steps=3, progress=False)


@pytest.mark.parametrize("dataset", ["human", "unlabeled"])
def test_the_view_shows_the_lifted_future_beside_the_prediction(run, dataset):
    from minimotovla.datasets.stage1 import blocks
    from minimotovla.viewer.export import export_html

    root, out = run
    rec, s = view.stage1_view(out["path"], dataset, root=root, split="train")   # tiny holds out no video
    ds = next(d for d in out["data"] if d.name == dataset)
    e, b, frames = view.pick_episode(ds, None, "train")
    c = out["model"].cfg.predictor.chunk
    assert s["frames"] == [int(f) for f in view.spaced(frames, c)] and np.all(np.diff(s["frames"]) >= c)
    pc = ds.clouds[e]
    n = blocks(pc)[1]
    pts, ok = pc.points[:, b * n:(b + 1) * n].astype(np.float64), pc.valid[:, b * n:(b + 1) * n]   # (T, n, 3)
    true = rec.layers["true future"]
    assert true.kind == "chunk" and list(true.steps) == s["frames"]
    still = []
    for i, f in enumerate(s["frames"]):
        for k in range(c):
            m = ok[f] & ok[f + k + 1]                                  # tracked now and k + 1 frames on
            world = transform_points(pc.T_world_cam, pts[f + k + 1][m])
            assert np.allclose(true.data[i, k][m], world, atol=1e-5)
            still += list(np.linalg.norm(pts[f][m] - pts[f + k + 1][m], axis=-1))
    assert s["nothing_moves_mm"] == pytest.approx(1000 * np.mean(still), rel=1e-4)
    assert s["point_steps"] == len(still) and np.isfinite(s["predicted_mm"])
    assert rec.layers["predicted future"].data.shape == true.data.shape
    page = export_html(rec)
    assert "predicted future" in page and f"{s['predicted_mm']:.1f} mm" in page


def test_the_view_refuses_what_it_cannot_show(run):
    root, out = run
    with pytest.raises(BadInput, match="no validation samples"):         # tiny: no held-out video
        view.stage1_view(out["path"], "human", root=root)
    with pytest.raises(BadInput, match="not 'labeled'"):
        view.stage1_view(out["path"], "labeled", root=root, split="train")
    with pytest.raises(BadInput, match="split must be"):
        view.stage1_view(out["path"], "human", root=root, split="test")


def test_a_chunk_with_untracked_points_hides_them_under_tracked_ones():
    rec = Recording.camera_only(T=5, K=np.eye(3), T_world_cam=np.eye(4), image_size=(8, 8))
    p = np.random.default_rng(0).normal(size=(2, 3, 4, 3))                # (S, c, n, 3)
    valid = np.ones((2, 3, 4), bool)
    valid[0, 1, :2] = False
    valid[1, 2] = False                                                   # a whole chunk element lost
    layer = rec.add_points("true future", p, steps=[0, 3], valid=valid, frame="world")
    assert np.array_equal(layer.data[valid], p[valid])                    # the tracked ones untouched
    assert np.allclose(layer.data[0, 1, :2], p[0, 1, 2])                  # on the element's first tracked point
    assert np.allclose(layer.data[1, 2], p[1, 0, 0])                      # on the sample's first tracked point
    with pytest.raises(Exception, match="valid has shape"):
        rec.add_points("bad", p, steps=[0, 3], valid=valid[:, :2], frame="world")


def test_a_chunk_holds_its_frames_and_a_still_keeps_the_chunk_in_force():
    rec = Recording.camera_only(T=10, K=np.eye(3), T_world_cam=np.eye(4), image_size=(8, 8))
    rec.add_points("cloud", np.zeros((10, 2, 3)), frame="world")
    p = np.arange(3 * 4 * 2 * 3, dtype=float).reshape(3, 4, 2, 3)           # (S, c, n, 3): chunks at 0, 4, 6
    held = rec.add_points("held", p, steps=[0, 4, 6], frame="world", hold=4)
    kept = rec.add_points("kept", p, steps=[0, 4, 6], frame="world")
    assert [held.index_at(t) for t in range(10)] == [0, 0, 0, 0, 1, 1, 2, 2, 2, 2]
    assert held.index_at(9) == 2 and kept.index_at(9) == 2
    rec2 = Recording.camera_only(T=12, K=np.eye(3), T_world_cam=np.eye(4), image_size=(8, 8))
    late = rec2.add_points("late", p[:1], steps=[2], frame="world", hold=4)
    assert [late.index_at(t) for t in (1, 2, 5, 6, 11)] == [-1, 0, 0, -1, -1]   # gone once its c frames passed
    still = rec.frames(5, 6)
    assert still.T == 1 and still.layers["cloud"].data.shape == (1, 2, 3)
    assert np.array_equal(still.layers["held"].data, p[1:2]) and list(still.layers["held"].steps) == [0]
    assert np.array_equal(rec.frames(3, 7).layers["kept"].data, p) and list(rec.frames(3, 7).layers["kept"].steps) == [0, 1, 3]
    with pytest.raises(Exception, match="frames must satisfy"):
        rec.frames(4, 4)
