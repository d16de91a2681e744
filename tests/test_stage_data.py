"""Stage-1 and stage-2 samples (datasets/stage1.py, stage2.py, split.py), the hand-only mask,
several query frames in lifting, and the data-report command."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from minimotovla.datasets.episode import write_manifest
from minimotovla.datasets.pointcloud import DynamicPointCloud, save_pointcloud
from minimotovla.datasets.split import episode_split, split_key
from minimotovla.datasets.stage1 import (
    Stage1Config,
    Stage1Dataset,
    Stage1Sampler,
    load_stage1,
    make_batch,
    point_state,
    sample_arrays,
    stage1_stats,
)
from minimotovla.datasets.stage2 import GRIPPER, load_stage2, stage2_stats
from minimotovla.datasets.stage2 import make_batch as make_batch2
from minimotovla.lifting.cli import lift_dataset
from minimotovla.lifting.config import LiftConfig


def _synthetic(folder, name, n_eps=4, T=12, n=6, seed0=0, task="red_cube_on_plate", rng=None):
    """A lifted folder and an episode folder (manifest only) of random clouds with random validity."""
    rng = rng or np.random.default_rng(seed0)
    lifted, episodes = folder / name / "variant", folder / f"{name}_episodes"
    lifted.mkdir(parents=True)
    episodes.mkdir(parents=True)
    rows = []
    for e in range(n_eps):
        pts = rng.normal(size=(T, n, 3)).astype(np.float32)
        valid = rng.random((T, n)) < 0.7
        pc = DynamicPointCloud(points=pts, valid=valid, tracks_2d=(pts[..., :2] * 10).astype(np.float32),
                               query_frame=T // 2, K=np.eye(3), T_world_cam=np.eye(4), episode=f"ep_{e}.npz",
                               task=task, instruction="put the red cube on the plate", embodiment="robot",
                               seed=seed0 + e)
        save_pointcloud(pc, lifted / f"ep_{e}.npz")
        rows.append({"file": f"ep_{e}.npz"})
    write_manifest(lifted, rows)
    write_manifest(episodes, rows)
    return lifted, episodes


def test_stage1_targets_and_mask_match_the_cloud_arrays(tmp_path):
    lifted, episodes = _synthetic(tmp_path, "unlabeled")
    ds = load_stage1(lifted, episodes, Stage1Config(c=3, min_valid=0.5, val_fraction=0.25))
    assert len(ds.index) > 0
    for e, pc in enumerate(ds.clouds):                       # the index: every frame with c future frames
        for f in range(pc.T - 3):                            # ... whose current cloud is valid enough
            assert ([e, f, 0] in ds.index.tolist()) == (pc.valid[f].sum() >= 0.5 * pc.n)
    for e, f, b in ds.index:
        s, pc = sample_arrays(ds, e, f, b), ds.clouds[e]
        for k in range(3):                                   # a second way: loops over points
            for i in range(pc.n):
                ok = bool(pc.valid[f, i] and pc.valid[f + 1 + k, i])
                assert s["mask"][k, i] == ok
                want = pc.points[f + 1 + k, i] - pc.points[f, i] if ok else np.zeros(3)
                np.testing.assert_allclose(s["target"][k, i], want, atol=1e-6)
        np.testing.assert_array_equal(s["p_prev"], pc.points[f])
        for i in range(pc.n):                                # the last change: frame f minus f-1 where both tracked
            ok = bool(f > 0 and pc.valid[f, i] and pc.valid[f - 1, i])
            assert s["valid_dp"][i] == ok
            want = pc.points[f, i] - pc.points[f - 1, i] if ok else np.zeros(3)
            np.testing.assert_allclose(s["dp_prev"][i], want, atol=1e-6)


def test_a_pace_of_two_is_the_video_at_every_second_frame_and_a_half_step_interpolates(tmp_path):
    """``pace = 2`` gives the samples of the same clouds subsampled at stride 2 (a second way: slicing); a
    fractional pace interpolates linearly, so on a cloud that moves at constant velocity the changes are
    exactly pace x the per-frame velocity, valid only where both frames around a time are."""
    lifted, episodes = _synthetic(tmp_path, "human", n_eps=2, T=15)
    paced = load_stage1(lifted, episodes, Stage1Config(c=3, min_valid=0.5, val_fraction=0, pace=2.0))
    compared = 0
    for e, pc in enumerate(paced.clouds):
        f0 = [f for f in range(pc.T - 6) if f % 2 == 0]      # frames f with f + 2 c < T, on the even grid
        sub = load_stage1(lifted, episodes, Stage1Config(c=3, min_valid=0.5, val_fraction=0))
        sub.clouds[e].points, sub.clouds[e].valid = pc.points[::2].copy(), pc.valid[::2].copy()
        sub.clouds[e].tracks_2d = pc.tracks_2d[::2].copy()
        for f in f0:
            if [e, f, 0] not in paced.index.tolist():
                continue
            a, b = sample_arrays(paced, e, f, 0), sample_arrays(sub, e, f // 2, 0)
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{k} at frame {f}")
            compared += 1
        assert max(paced.index[paced.index[:, 0] == e][:, 1]) <= pc.T - 1 - 6   # every future time exists
    assert compared >= 4
    pc = paced.clouds[0]
    vel = np.arange(1, 4, dtype=np.float32) * 0.01            # (3,) metres per frame
    pc.points = (pc.points[:1] + np.arange(pc.T, dtype=np.float32)[:, None, None] * vel).astype(np.float32)
    pc.valid = np.ones_like(pc.valid)
    pc.valid[7, 0] = False                                    # point 0 lost at frame 7 alone
    half = Stage1Dataset("h", Stage1Config(c=3, pace=1.5), [pc], [None], np.zeros(1, bool), np.zeros((0, 3), int))
    s = sample_arrays(half, 0, 3, 0)                          # times 4.5, 6, 7.5 and 1.5 (the last change)
    for k in range(3):
        np.testing.assert_allclose(s["target"][k, 1:], np.broadcast_to(1.5 * (k + 1) * vel, (pc.n - 1, 3)),
                                   atol=1e-6)
    assert s["mask"][:, 0].tolist() == [True, True, False]   # 7.5 lies between frames 7 and 8
    np.testing.assert_allclose(s["dp_prev"], np.broadcast_to(1.5 * vel, (pc.n, 3)), atol=1e-6)
    assert sample_arrays(half, 0, 1, 0)["valid_dp"].sum() == 0   # 1 - 1.5 < 0: no last change yet


def test_point_state_is_the_normalised_cloud_and_last_change_with_lost_points_at_zero(tmp_path):
    lifted, episodes = _synthetic(tmp_path, "unlabeled")
    ds = load_stage1(lifted, episodes, Stage1Config(c=3, min_valid=0.5, val_fraction=0.25))
    import torch

    samples = [sample_arrays(ds, e, f, b) for e, f, b in ds.index[:5]]
    st, b = stage1_stats(ds), {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}
    state = point_state(st, b).numpy()                       # (B, n, 6)
    assert state.shape == (len(samples), ds.clouds[0].n, 6)
    p, dp = b["p_prev"].numpy(), b["dp_prev"].numpy()
    vp, vd = b["valid_prev"].numpy(), b["valid_dp"].numpy()
    np.testing.assert_allclose(state[vp][:, :3], ((p - st.p_prev.mean) / st.p_prev.std)[vp], atol=1e-5)
    np.testing.assert_allclose(state[vd][:, 3:], ((dp - st.dp_prev.mean) / st.dp_prev.std)[vd], atol=1e-5)
    assert not state[~vp][:, :3].any() and not state[~vd][:, 3:].any()
    assert vd.any() and (~vd).any()


def test_stage1_stats_equal_numpy_on_the_training_split(tmp_path):
    lifted, episodes = _synthetic(tmp_path, "unlabeled", n_eps=6)
    ds = load_stage1(lifted, episodes, Stage1Config(c=4, val_fraction=0.34))
    st = stage1_stats(ds)
    train = [e for e in range(len(ds.clouds)) if not ds.val_episode[e]]
    changes, prev, last = [], [], []
    for e in train:
        pc = ds.clouds[e]
        for f in ds.index[ds.index[:, 0] == e][:, 1]:
            prev.append(pc.points[f][pc.valid[f]])
            if f > 0:
                last.append((pc.points[f] - pc.points[f - 1])[pc.valid[f] & pc.valid[f - 1]])
            for k in range(4):
                m = pc.valid[f] & pc.valid[f + 1 + k]
                changes.append((pc.points[f + 1 + k] - pc.points[f])[m])
    changes, prev, last = np.concatenate(changes), np.concatenate(prev), np.concatenate(last)
    np.testing.assert_allclose(st.changes.mean, changes.mean(0), atol=1e-6)
    np.testing.assert_allclose(st.changes.std, changes.std(0), atol=1e-6)
    np.testing.assert_allclose(st.p_prev.mean, prev.mean(0), atol=1e-6)
    np.testing.assert_allclose(st.p_prev.std, prev.std(0), atol=1e-6)
    np.testing.assert_allclose(st.dp_prev.mean, last.mean(0), atol=1e-6)
    np.testing.assert_allclose(st.dp_prev.std, last.std(0), atol=1e-6)
    assert type(st).from_dict(st.to_dict()).to_dict() == st.to_dict()


def test_split_is_by_episode_disjoint_and_stable():
    seeds, tasks = list(range(100, 140)), ["a"] * 20 + ["b"] * 20
    val = episode_split(seeds, tasks, 0.1, split_seed=3)
    assert val.sum() == 4 and val[:20].sum() == 2 and val[20:].sum() == 2   # 10 % of each task
    assert set(np.flatnonzero(val)).isdisjoint(np.flatnonzero(~val))
    again = episode_split(seeds[5:], tasks[5:], 0.1, split_seed=3)          # one episode fewer: same keys
    assert split_key(117, 3) == split_key(117, 3) and val[5:].sum() >= again.sum() - 1
    assert episode_split([1, 2], ["a", "a"], 0.1).sum() == 1                # tiny sets still get one


def test_sampler_draws_datasets_by_weight(tmp_path):
    a = load_stage1(*_synthetic(tmp_path, "unlabeled", seed0=0), Stage1Config(val_fraction=0))
    b = load_stage1(*_synthetic(tmp_path, "human", seed0=50), Stage1Config(val_fraction=0))
    rng = np.random.default_rng(0)
    draws = np.array([d for d, _ in Stage1Sampler([a, b], weights=[3, 1]).draw(4000, rng)])
    assert abs((draws == 0).mean() - 0.75) < 0.03
    assert abs((np.array([d for d, _ in Stage1Sampler([a, b]).draw(4000, rng)]) == 0).mean() - 0.5) < 0.03
    assert not np.any(np.array([d for d, _ in Stage1Sampler([a, b], weights=[0, 1]).draw(500, rng)]) == 0)
    with pytest.raises(ValueError, match="weights"):
        Stage1Sampler([a, b], weights=[1, -1])


@pytest.fixture(scope="module")
def lifted_tiny(tiny_datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("lifted")
    for name in ("labeled", "human"):
        lift_dataset(tiny_datasets / name, out / name / "v", LiftConfig(n_queries=2), progress=False)
    return out


def test_stage1_batch_from_lifted_tiny_data(tiny_datasets, lifted_tiny):
    for io, D in (("points", 3), ("tracks2d", 2)):
        ds = load_stage1(lifted_tiny / "labeled" / "v", tiny_datasets / "labeled", Stage1Config(io=io, val_fraction=0))
        assert len(ds.index) > 0 and set(ds.index[:, 2]) <= {0, 1}
        batch = make_batch(ds, ds.index[:3])
        B = len(ds.index[:3])
        assert batch["image"].shape[:2] == (B, 3) and 0 <= batch["image"].min() and batch["image"].max() <= 1
        assert batch["p_prev"].shape == (B, 200, D) and batch["target"].shape == (B, 4, 200, D)
        assert batch["mask"].shape == (B, 4, 200) and str(batch["mask"].dtype) == "torch.bool"
        assert len(batch["instruction"]) == B
        pc = ds.clouds[ds.index[0, 0]]
        qf = pc.extra["query_frames"]                         # the block read is the nearest query frame
        f, b = ds.index[0, 1:]
        assert abs(qf[b] - (f + 2)) <= abs(qf[1 - b] - (f + 2))


def test_several_query_frames_one_per_slice(tiny_datasets, lifted_tiny):
    from minimotovla.datasets.pointcloud import load_pointcloud

    pc = load_pointcloud(next((lifted_tiny / "labeled" / "v").glob("ep_*.npz")))
    t0, t1 = pc.extra["query_frames"]
    assert pc.n == 400 and 0 <= t0 < pc.T / 2 + 1 and pc.T / 2 - 1 <= t1 < pc.T and pc.query_frame == t0
    assert np.all(pc.valid[t0, :200]) and np.all(pc.valid[t1, 200:])   # each block valid at its own frame
    assert "n_queries_2" in LiftConfig(n_queries=2).variant() and "n_queries" not in LiftConfig().variant()
    from minimotovla.lifting.config import preset_config
    assert preset_config("tiny").n_queries == 1 and preset_config("classroom").n_queries == 4


def test_stage2_actions_reproduce_q_through_the_simulator(tiny_datasets):
    from minimotovla.datasets.episode import load_episode
    from minimotovla.sim import build_world

    ds = load_stage2(tiny_datasets / "labeled")
    ep = load_episode(ds.paths[0])
    world = build_world(ep.seed, ep.task, embodiment="robot", image_size=ep.image_size)
    np.testing.assert_allclose(world.ee_pose(), ep.q[0], atol=1e-9)
    for f in range(ep.T - 1):                                # actions[f] takes q[f] to q[f+1]
        world.step(ep.actions[f])
        np.testing.assert_allclose(world.ee_pose(), ep.q[f + 1], atol=1e-9)
    s = make_batch2(ds, [[0, 2]])
    np.testing.assert_allclose(s["q_prev"][0].numpy(), ep.q[2], atol=1e-6)
    np.testing.assert_allclose(s["actions"][0].numpy(), ep.actions[2:6], atol=1e-6)


def test_stage2_batch_without_images_reads_no_frame_and_equals_the_full_one(tiny_datasets):
    """``images=False`` (a cached h): the same states and actions, and not a frame read."""
    ds = load_stage2(tiny_datasets / "labeled")
    rows = [[0, 2], [1, 0], [0, 5]]
    full = make_batch2(ds, rows)
    assert full["image"].shape[:2] == (3, 3)

    class NoFrames:
        def get(self, *a):
            raise AssertionError("a frame was read")

    ds.frames = NoFrames()
    lean = make_batch2(ds, rows, images=False)
    assert "image" not in lean and lean["instruction"] == full["instruction"]
    for k in ("q_prev", "actions"):
        assert torch.equal(lean[k], full[k]), k


def test_stage2_stats_equal_numpy_and_gripper_is_fixed(tiny_datasets):
    ds = load_stage2(tiny_datasets / "labeled")
    st = stage2_stats(ds)
    rows = ds.split_index("train")
    q = np.stack([ds.q[e][f] for e, f in rows])
    a = np.concatenate([ds.actions[e][f:f + 4] for e, f in rows])
    np.testing.assert_allclose(st.q.mean[:6], q.mean(0)[:6], atol=1e-5)
    np.testing.assert_allclose(st.actions.std[:6], a.std(0)[:6], rtol=1e-4)
    assert st.q.mean[GRIPPER] == st.actions.std[GRIPPER] == 0.5
    assert set(ds.split_index("train")[:, 0]).isdisjoint(ds.split_index("val")[:, 0])
    z = st.actions.normalize(a)
    assert z[:, GRIPPER].min() >= -1 and z[:, GRIPPER].max() <= 1
    np.testing.assert_allclose(st.decode_actions(z), a, atol=1e-5)


def test_hand_mask_is_palm_and_fingers_only(tiny_datasets):
    from minimotovla.datasets.episode import load_episode, read_manifest

    folder = tiny_datasets / "human"
    for row in read_manifest(folder):
        ep = load_episode(folder / row["file"])
        arm = [ep.body_names.index(b) for b in ("hand_wrist_link", "hand_forearm")]
        hand = [ep.body_names.index(b) for b in ep.embodiment_bodies]
        assert not set(ep.embodiment_bodies) & {"hand_wrist_link", "hand_forearm"} and "hand_index_2" in ep.embodiment_bodies
        assert np.isin(ep.seg_body, arm).any()                # the forearm is in the picture ...
        assert not (ep.mask & np.isin(ep.seg_body, arm)).any()  # ... but never in the mask
        np.testing.assert_array_equal(ep.mask, np.isin(ep.seg_body, hand))


@pytest.mark.parametrize("argv", [["data-report", "--n-queries", "0"], ["data-report", "--min-valid", "nan"],
                                  ["data-report", "--preset", "huge"], ["lift", "--n-queries", "99"]])
def test_bad_settings_one_error_line(argv, tmp_path):
    env = {**os.environ, "MINIMOTOVLA_HOME": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "minimotovla", *argv], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and r.stderr.count("error:") == 1 and len(r.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())                        # nothing written


def test_the_control_reads_as_many_videos_in_all_when_a_task_has_fewer():
    """``total``: every task an equal share; a task short of it gives all it has and the others make up the rest,
    never more than they hold (the counts of the transfer preset's lifted human videos, red cube 313 of 320)."""
    from minimotovla.datasets.stage1 import select_episodes, spread
    from minimotovla.utils import BadInput

    have = {"red_cube_on_plate": 313, "green_cube_in_basket": 322, "blue_cube_on_towel": 328,
            "stack_red_on_yellow": 323, "push_button": 330}
    take = spread(1600, have)
    assert sum(take.values()) == 1600 and all(take[t] <= have[t] for t in have)
    others = [v for t, v in take.items() if t != "red_cube_on_plate"]
    assert take["red_cube_on_plate"] == 313 and max(others) - min(others) <= 1
    assert spread(10, {"a": 5, "b": 5}) == {"a": 5, "b": 5} and sum(spread(9, {"a": 5, "b": 5}).values()) == 9
    rows = [{"task": t, "seed": k} for t in ("a", "b") for k in range(5)] + [{"task": "c", "seed": 9}]
    picked = select_episodes(rows, leave_out=("c",), total=7)
    assert len(picked) == 7 and {r["task"] for r in picked} == {"a", "b"}
    assert [r["seed"] for r in picked if r["task"] == "a"] == sorted(r["seed"] for r in picked if r["task"] == "a")[:4]
    with pytest.raises(BadInput, match="11 episodes in all"):
        select_episodes(rows, leave_out=("c",), total=11)
