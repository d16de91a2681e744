"""Lifting steps against analytic answers on synthetic data (no simulator needed)."""
import cv2
import numpy as np
import pytest

from minimotovla.datasets.episode import Episode
from minimotovla.geometry import project, quat_to_matrix, unproject
from minimotovla.lifting.metrics import ground_truth, lift_with_truth, summarize
from minimotovla.lifting.pipeline import (
    LiftConfig,
    LiftingError,
    align_to_plane,
    align_to_points,
    check_intrinsics,
    fit_affine,
    grid_pixels,
    hold_fill,
    lift_episode,
    lift_tracks,
    mono_depth,
    sample_pixels,
    sample_query_frame,
    to_gray,
    track_points,
    track_step,
)

H, W, F = 96, 112, 110.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def texture(h, w, seed=0):
    """Smooth random speckle (blurred noise at two scales), uint8."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.random((h // 6 + 2, w // 6 + 2)), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.random((h, w)), (0, 0), 1.2)
    img = 0.5 * coarse + 0.5 * (fine - fine.mean()) * 4
    return np.clip(255 * (img - img.min()) / np.ptp(img), 0, 255).astype(np.float32)


def shifted(tex, du, dv):
    """tex translated by (du, dv) pixels, bilinear (cropped to H x W from the centre)."""
    th, tw = tex.shape
    ox, oy = (tw - W) / 2, (th - H) / 2
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(tex, (u + ox - du).astype(np.float32), (v + oy - dv).astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)


def synthetic_episode(T=12, step=(1.3, -0.6), z0=0.8, z1=1.4, side=0.25, theta=0.4, seed=3):
    """A textured square plate (body 1) sliding parallel to the image at depth z0 in
    front of a static textured, slanted wall at depth about z1; the camera is rotated by theta about x."""
    plate_tex, wall_tex = texture(H + 80, W + 80, 1), texture(H + 80, W + 80, 2)
    R_wc = np.array([[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]])
    T_wc = np.eye(4)
    T_wc[:3, :3], T_wc[:3, 3] = R_wc, [0.1, -0.2, 0.5]
    quat = np.array([np.cos(theta / 2), np.sin(theta / 2), 0, 0])  # body axes = camera axes
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rgb, depth, seg, pos = [], [], [], []
    for k in range(T):
        du, dv = step[0] * k, step[1] * k                     # image shift of the plate (pixels)
        x, y = du * z0 / F, dv * z0 / F                        # plate centre in the camera frame
        half = F * side / 2 / z0
        inside = (np.abs(u - K[0, 2] - du) <= half) & (np.abs(v - K[1, 2] - dv) <= half)
        img = np.where(inside, shifted(plate_tex, du, dv), shifted(wall_tex, 0, 0)).astype(np.uint8)
        rgb.append(np.repeat(img[..., None], 3, -1))
        depth.append(np.where(inside, z0, z1 + 0.004 * (v - H / 2)).astype(np.float32))  # slanted wall
        seg.append(np.where(inside, 1, -1).astype(np.int16))
        pos.append([np.zeros(3), T_wc[:3, :3] @ [x, y, z0] + T_wc[:3, 3]])
    seg = np.stack(seg)
    return Episode(
        rgb=np.stack(rgb), depth=np.stack(depth), mask=seg == 1, seg_body=seg, K=K.copy(), T_world_cam=T_wc,
        T_world_base=np.eye(4), body_names=["world", "plate"], body_pos=np.array(pos),
        body_quat=np.tile(quat, (T, 2, 1)), geom_body=np.array([0], np.int32), geom_type=["box"],
        geom_size=np.array([[side / 2, side / 2, 0.001]]), geom_pos=np.zeros((1, 3)),
        geom_quat=np.array([[1.0, 0, 0, 0]]), geom_rgba=np.ones((1, 4)), instruction="slide the plate",
        task="synthetic", embodiment="robot", seed=seed, success=True, embodiment_bodies=["plate"]).validate()


# ------------------------------------------------------------ geometry
def test_unproject_project_roundtrip():
    rng = np.random.default_rng(0)
    Ks = K.copy()
    Ks[0, 1] = 0.7  # a little skew: the inverse must be the full K^-1
    uv = rng.uniform(0, 100, (50, 2))
    z = rng.uniform(0.3, 3.0, 50)
    X = unproject(uv, z, Ks)
    uv2, z2 = project(X, Ks)
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, z, atol=1e-12)
    # the principal point lifts onto the optical axis
    np.testing.assert_allclose(unproject(K[:2, 2][None], np.array([2.0]), K), [[0, 0, 2.0]], atol=1e-12)


def test_quaternion_matches_axis_angle():
    a = 0.3
    R = quat_to_matrix(np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)]))
    np.testing.assert_allclose(R, [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], atol=1e-12)


def test_query_frame_distribution():
    rng = np.random.default_rng(0)
    ts = np.array([sample_query_frame(50, rng) for _ in range(4000)])
    assert ts.min() == 0 and ts.max() == 49
    # N(25, 20) puts P(z < -1.25) = 10.6 % of its mass below 0 and as much above 49: clipped to the ends
    assert 0.08 < np.mean(ts == 0) < 0.13 and 0.08 < np.mean(ts == 49) < 0.13
    assert abs(ts.mean() - 24.75) < 1


# ------------------------------------------------------------ tracking
def test_tracking_recovers_known_shift():
    tex = texture(H + 80, W + 80)
    shifts = np.array([[0.9 * k, -0.5 * k] for k in range(9)])  # (T, 2) sub-pixel translations
    frames = np.stack([shifted(tex, du, dv) for du, dv in shifts]).astype(np.uint8)
    uv = np.stack(np.meshgrid(np.arange(30, 80, 6.0), np.arange(30, 70, 6.0)), -1).reshape(-1, 2)
    t = 4
    tracks, alive, _ = track_points(frames, uv, t)
    expected = uv[None] + shifts[:, None] - shifts[t]
    assert alive.all()
    assert np.abs(tracks - expected).max() < 0.15  # forward and backward from t


def test_forward_backward_check_rejects_corrupted_track():
    tex = texture(H + 80, W + 80)
    f0, f1 = shifted(tex, 0, 0).astype(np.uint8), shifted(tex, 1.0, 0.5).astype(np.uint8)
    f1[:, :50] = texture(H, W, seed=9)[:, :50]  # the left part of frame 1 is replaced by something else
    p = np.array([[30.0, 40.0], [25.0, 60.0], [80.0, 40.0], [90.0, 60.0]], np.float32)
    _, alive, fb = track_step(f0, f1, p, np.ones(4, bool))
    assert list(alive) == [False, False, True, True]
    assert np.all(fb[:2] > 0.5) and np.all(fb[2:] < 0.1)
    _, alive_nocheck, _ = track_step(f0, f1, p, np.ones(4, bool), fb_threshold=np.inf)
    assert alive_nocheck.all()  # without the check nothing is caught, the corrupted points included


def test_points_leaving_the_image_are_flagged():
    tex = texture(H + 200, W + 200)
    frames = np.stack([shifted(tex, 6.0 * k, 0) for k in range(10)]).astype(np.uint8)
    uv = np.array([[W - 12.0, 40.0], [20.0, 40.0]])
    tracks, alive, _ = track_points(frames, uv, 0)
    assert alive[:, 1].all() and not alive[-1, 0]       # the right point leaves, the left one stays
    lost = np.argmin(alive[:, 0])
    assert np.all(~alive[lost:, 0]) and np.all(tracks[lost:, 0] == tracks[lost - 1, 0])  # held, flagged


# ------------------------------------------------------------ depth
def test_mono_alignment_recovers_scale_and_shift():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 1.5, (3, H, W)).astype(np.float32)
    m, s, b = mono_depth(d, rng, noise=0.0)
    assert not np.allclose(m, d)
    a, c = fit_affine(m, d)
    np.testing.assert_allclose([a, c], [1 / s, -b / s], rtol=1e-4, atol=1e-5)
    a, c = align_to_points(m[0], d[0], 5, rng)
    np.testing.assert_allclose(a * m + c, d, atol=1e-4)
    with pytest.raises(LiftingError, match="2 reference pixels"):
        fit_affine(np.ones(5), np.arange(5.0))


def test_plane_alignment_recovers_scale_and_shift():
    rng = np.random.default_rng(1)
    normal, offset = np.array([0.0, -0.8, -0.6]), -0.9  # a table seen from above: normal . X = offset
    uv = rng.uniform(0, [W, H], (40, 2))
    rays = unproject(uv, np.ones(40), K)
    z = offset / (rays @ normal)                          # depth where each ray meets the plane
    s, b = 1.7, -0.12
    a, c = align_to_plane(s * z + b, uv, K, normal, offset)
    np.testing.assert_allclose([a, c], [1 / s, -b / s], rtol=1e-9)


def test_nan_depth_is_flagged_not_kept():
    tracks = np.array([[[10.0, 10.0], [20.0, 20.0]], [[11.0, 10.0], [21.0, 20.0]]], np.float32)  # (T=2, n=2, 2)
    depth = np.ones((2, 30, 30), np.float32)
    depth[1, 20, 21] = np.nan
    points, valid = lift_tracks(tracks, np.ones((2, 2), bool), depth, K)
    assert valid.tolist() == [[True, True], [True, False]]
    assert np.all(np.isfinite(points)) and np.allclose(points[1, 1], points[0, 1])  # held, flagged


def test_hold_fill_takes_the_nearest_valid_frame():
    x = np.arange(6, dtype=float).reshape(6, 1, 1)
    valid = np.array([False, True, False, False, False, True])[:, None]
    assert hold_fill(x, valid).ravel().tolist() == [1, 1, 1, 1, 5, 5]


# ------------------------------------------------------------ bad input
def test_bad_masks_and_frames_give_clear_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(LiftingError, match="empty"):
        sample_pixels(np.zeros((8, 8), bool), 4, rng)
    small = np.zeros((8, 8), bool)
    small[2:4, 2:4] = True
    with pytest.raises(LiftingError, match="4 pixels, fewer than the 10"):
        sample_pixels(small, 10, rng)
    with pytest.raises(LiftingError, match="same size"):
        to_gray([np.zeros((8, 8, 3), np.uint8), np.zeros((9, 8, 3), np.uint8)])
    with pytest.raises(LiftingError, match="uint8"):
        to_gray(np.zeros((2, 8, 8, 3), np.float32))
    assert len(grid_pixels(H, W, 200)) == 200 and len(np.unique(grid_pixels(H, W, 32), axis=0)) == 32


def test_bad_intrinsics_and_episodes_give_clear_errors():
    with pytest.raises(LiftingError, match="missing"):
        check_intrinsics(None)
    with pytest.raises(LiftingError, match=r"\(3, 3\)"):
        check_intrinsics(np.eye(2))
    ep = synthetic_episode(T=4)
    ep.K = None
    with pytest.raises(LiftingError, match="intrinsics K are missing"):
        lift_episode(ep)
    ep = synthetic_episode(T=4)
    ep.depth = ep.depth[:, :-1]
    with pytest.raises(LiftingError, match="depth has shape"):
        lift_episode(ep)
    ep = synthetic_episode(T=4)
    ep.mask[:] = False
    with pytest.raises(LiftingError, match="mask is empty"):
        lift_episode(ep)
    with pytest.raises(LiftingError, match="sampling"):
        LiftConfig(sampling="random").validate()


# ------------------------------------------------------------ whole episode vs ground truth
def test_ground_truth_is_the_analytic_shift():
    ep = synthetic_episode()
    uv = np.array([[K[0, 2] + 1.5, K[1, 2] - 2.5], [3.0, 4.0]])  # one pixel on the plate, one on the wall
    t = 5
    tracks_gt, points_gt, visible = ground_truth(ep, uv, t)
    k = np.arange(ep.T)
    np.testing.assert_allclose(tracks_gt[:, 0], uv[0] + np.outer(k - t, [1.3, -0.6]), atol=1e-4)
    np.testing.assert_allclose(tracks_gt[:, 1], np.tile(uv[1], (ep.T, 1)), atol=1e-4)  # the wall is static
    np.testing.assert_allclose(points_gt[:, 0, 2], 0.8, atol=1e-6)
    assert visible[t].all()


def test_lift_episode_matches_ground_truth_with_metric_depth():
    ep = synthetic_episode()
    pc = lift_with_truth(ep, LiftConfig(n_points=60))
    T, n = ep.T, 60
    assert pc.points.shape == (T, n, 3) and pc.valid.shape == (T, n) and pc.tracks_2d.shape == (T, n, 2)
    assert pc.valid[pc.query_frame].all() and pc.points.dtype == np.float32
    np.testing.assert_allclose(pc.points[pc.query_frame], pc.points_gt[pc.query_frame], atol=1e-6)
    m = summarize([pc])
    assert m["valid_fraction"] > 0.5
    assert m["err_2d_px"]["median"] < 0.2 and m["err_3d_mm"]["median"] < 1.0
    assert pc.extra["valid_but_hidden"] < 0.05  # only silhouette pixels


def test_lift_episode_is_lift_with_truth_without_the_truth():
    ep = synthetic_episode()
    plain, scored = lift_episode(ep, LiftConfig(n_points=40)), lift_with_truth(ep, LiftConfig(n_points=40))
    assert plain.points_gt is None and plain.tracks_gt is None and "visible_gt_fraction" not in plain.extra
    np.testing.assert_array_equal(plain.points, scored.points)
    np.testing.assert_array_equal(plain.valid, scored.valid)
    assert scored.points_gt.shape == plain.points.shape


def test_mono_depth_without_alignment_is_wrong_and_alignment_fixes_it():
    ep = synthetic_episode()
    errs = {}
    for align in ("none", "points"):
        pc = lift_with_truth(ep, LiftConfig(n_points=60, depth_source="mono", align=align, mono_noise=0.0))
        errs[align] = summarize([pc])["err_3d_mm"]["median"]
        assert pc.depth_source == "mono" and pc.extra["mono_scale"] > 0
    assert errs["none"] > 50 and errs["points"] < 1.0


def test_grid_sampling_covers_the_image():
    ep = synthetic_episode()
    pc = lift_with_truth(ep, LiftConfig(n_points=32, sampling="grid"))
    q = pc.tracks_2d[pc.query_frame]
    assert q[:, 0].min() < W / 4 and q[:, 0].max() > 3 * W / 4 and q[:, 1].min() < H / 4
    assert pc.sampling == "grid" and summarize([pc])["err_2d_px"]["median"] < 0.3


def test_color_detector_finds_a_moving_hand_not_the_static_table():
    rng = np.random.default_rng(0)
    wood, skin = np.array([158, 128, 92]), np.array([224, 173, 140])  # table (0.62, 0.5, 0.36), a skin tone
    video, truth = [], []
    for k in range(7):
        img = np.clip(wood + rng.normal(0, 4, (H, W, 3)), 0, 255)
        hand = np.zeros((H, W), bool)
        hand[30:50, 10 + 12 * k:30 + 12 * k] = True                     # the hand moves right
        img[hand] = np.clip(skin + rng.normal(0, 4, (hand.sum(), 3)), 0, 255)
        video.append(img.astype(np.uint8))
        truth.append(hand)
    from minimotovla.lifting.pipeline import background, color_mask, mask_iou

    bg = background(np.stack(video))
    ious = [mask_iou(color_mask(f, "human", bg), m) for f, m in zip(video, truth)]
    assert min(ious) > 0.9
    assert color_mask(video[0], "human", bg)[:, W - 20:].sum() == 0  # the table is never the hand
    with pytest.raises(LiftingError, match="embodiment"):
        color_mask(video[0], "alien")


def test_points_outside_the_mask_are_flagged_but_keep_tracking():
    ep = synthetic_episode()
    cfg = LiftConfig(n_points=60)
    t = lift_with_truth(ep, cfg).query_frame
    k = (t + 2) % ep.T
    ep.mask[k] = False                                 # the detector misses the plate in frame k
    pc = lift_with_truth(ep, cfg)
    assert pc.query_frame == t and not pc.valid[k].any()
    assert pc.extra["alive_fraction"] > 0.9 and pc.valid[(k + 1) % ep.T].mean() > 0.9  # tracking went on
    np.testing.assert_array_equal(pc.valid, pc.valid & np.isfinite(pc.points).all(-1))


def test_query_frame_is_drawn_again_where_the_hand_is_missing():
    from minimotovla.lifting.pipeline import choose_query_frame

    masks = np.zeros((20, 8, 8), bool)
    masks[14:, :4] = True                                 # the hand enters at frame 14, 32 pixels
    rng = np.random.default_rng(0)
    ts = [choose_query_frame(masks, 30, rng, draws=50) for _ in range(20)]
    assert min(ts) >= 14
    with pytest.raises(LiftingError, match="largest mask in the video: 32 pixels"):
        choose_query_frame(masks, 40, rng)


def test_variant_names_tell_settings_apart():
    names = {LiftConfig().variant(), LiftConfig(fb_threshold=np.inf).variant(), LiftConfig(n_points=32).variant(),
             LiftConfig(depth_source="mono", align="table").variant(), LiftConfig(sampling="grid").variant(),
             LiftConfig(seed=1).variant()}
    assert len(names) == 6 and LiftConfig().variant() == "mask-render-metric-n200"
