"""The 3D viewer: meshes, layers, paths on disk, the live server and the static export."""
import socket
import threading
import time
import urllib.request

import numpy as np
import pytest

from minimotovla.datasets.episode import Episode, save_episode, write_manifest
from minimotovla.datasets.pointcloud import DynamicPointCloud, save_pointcloud
from minimotovla.datasets.results import save_predictions
from minimotovla.geometry import matrix_to_quat, quat_to_matrix, rpy_to_matrix
from minimotovla.viewer import ViewerError, ViewerServer, open_path
from minimotovla.viewer.meshes import geom_mesh, pose_from_q, posed_geom_mesh
from minimotovla.viewer.recording import Recording
from minimotovla.viewer.server import main


# ------------------------------------------------------------------ a toy world
def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` looking at ``target`` (OpenCV axes)."""
    z = np.subtract(target, eye) / np.linalg.norm(np.subtract(target, eye))
    x = np.cross(z, up) / np.linalg.norm(np.cross(z, up))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([x, np.cross(z, x), z], 1), eye
    return T


def toy_episode(T=8, H=48, W=64, robot=True) -> Episode:
    """A table, a cube sliding along y and a two-link 'arm' turning about z, seen from the front."""
    names = ["world", "table", "cube", "link1", "link2"]
    ang = np.linspace(0, 0.6, T)
    pos = np.zeros((T, 5, 3))
    pos[:, 1] = [0.3, 0, -0.01]
    pos[:, 2] = np.stack([np.full(T, 0.3), np.linspace(-0.1, 0.1, T), np.full(T, 0.02)], 1)
    pos[:, 3] = [0, 0, 0.1]
    pos[:, 4] = np.stack([0.15 * np.cos(ang), 0.15 * np.sin(ang), np.full(T, 0.1)], 1)
    quat = np.tile([1.0, 0, 0, 0], (T, 5, 1))
    quat[:, 3] = quat[:, 4] = np.stack([np.cos(ang / 2), 0 * ang, 0 * ang, np.sin(ang / 2)], 1)
    types = ["plane", "box", "box", "capsule", "cylinder", "sphere", "ellipsoid"]
    geom_body = np.array([0, 1, 2, 3, 4, 4, 4], np.int32)
    size = np.array([[1, 1, 0.1], [0.3, 0.3, 0.01], [0.02, 0.02, 0.02], [0.015, 0.07, 0], [0.012, 0.03, 0],
                     [0.02, 0, 0], [0.03, 0.01, 0.01]], float)
    gpos = np.array([[0, 0, -0.02], [0, 0, 0], [0, 0, 0], [0.075, 0, 0], [0, 0, 0], [0.05, 0, 0], [0, 0, 0.03]])
    gquat = np.tile([1.0, 0, 0, 0], (7, 1))
    gquat[3] = [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]  # capsule along x
    rgba = np.array([[0.9, 0.9, 0.9, 1], [0.6, 0.45, 0.3, 1], [0.9, 0.1, 0.1, 1], [0.2, 0.2, 0.2, 1],
                     [0.3, 0.3, 0.3, 1], [0.4, 0.4, 0.4, 1], [0.1, 0.1, 0.8, 0.5]])
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    yy, xx = np.mgrid[:H, :W]
    rgb = np.stack([np.broadcast_to((xx * 4) % 256, (T, H, W)), np.broadcast_to((yy * 5) % 256, (T, H, W)),
                    np.tile(np.arange(T)[:, None, None] * 30, (1, H, W))], -1).astype(np.uint8)
    q = np.concatenate([pos[:, 4] + [0.1, 0, 0], np.zeros((T, 2)), ang[:, None], np.zeros((T, 1))], 1)
    return Episode(
        rgb=rgb, depth=np.ones((T, H, W), np.float32), mask=np.zeros((T, H, W), bool),
        seg_body=np.full((T, H, W), -1, np.int16), K=K, T_world_cam=look_at([0.9, -0.35, 0.45], [0.25, 0, 0.05]),
        T_world_base=np.eye(4), body_names=names, body_pos=pos, body_quat=quat, geom_body=geom_body,
        geom_type=types, geom_size=size, geom_pos=gpos, geom_quat=gquat, geom_rgba=rgba,
        instruction="push the cube", task="toy_push", embodiment="robot" if robot else "human", seed=3,
        success=True, embodiment_bodies=["link1", "link2"], q=q if robot else None,
        actions=np.zeros((T - 1, 7)) if robot else None)


def toy_cloud(ep: Episode, n=40, depth="metric", noise=0.0) -> DynamicPointCloud:
    """n points on the cube's top face, in the camera frame, with ground truth."""
    rng = np.random.default_rng(0)
    local = np.concatenate([rng.uniform(-0.02, 0.02, (n, 2)), np.full((n, 1), 0.02)], 1)
    world = ep.body_pos[:, 2][:, None] + local[None]  # (T, n, 3)
    Tcw = np.linalg.inv(ep.T_world_cam)
    cam = world @ Tcw[:3, :3].T + Tcw[:3, 3]
    valid = np.ones((ep.T, n), bool)
    valid[0, :5] = False
    return DynamicPointCloud(points=(cam + noise).astype(np.float32), valid=valid,
                             tracks_2d=np.zeros((ep.T, n, 2), np.float32), query_frame=ep.T // 2, K=ep.K,
                             T_world_cam=ep.T_world_cam, episode="ep_00000.npz", depth_source=depth,
                             points_gt=cam.astype(np.float32))


def toy_recording(T=8) -> Recording:
    ep = toy_episode(T)
    rec = Recording.from_episode(ep)
    rec.add_pointcloud(toy_cloud(ep))
    return rec


# ------------------------------------------------------------------ geometry
def test_rotations_roundtrip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-10)
    # a quarter turn about z maps x to y
    np.testing.assert_allclose(rpy_to_matrix([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]),
                               rpy_to_matrix([0, 0, np.pi / 2]), atol=1e-12)
    T = pose_from_q(np.array([0.1, 0.2, 0.3, 0, 0, 0, 1.0]), np.eye(4))
    np.testing.assert_allclose(T[:3, 3], [0.1, 0.2, 0.3])


@pytest.mark.parametrize("kind,size,extent", [
    ("box", [0.1, 0.2, 0.3], [0.1, 0.2, 0.3]), ("sphere", [0.05, 0, 0], [0.05, 0.05, 0.05]),
    ("ellipsoid", [0.1, 0.05, 0.02], [0.1, 0.05, 0.02]), ("capsule", [0.02, 0.1, 0], [0.02, 0.02, 0.12]),
    ("cylinder", [0.03, 0.05, 0], [0.03, 0.03, 0.05]), ("plane", [0.5, 0.4, 0.1], [0.5, 0.4, 0.0])])
def test_geom_meshes_have_mujoco_extents_and_face_outwards(kind, size, extent):
    V, F = geom_mesh(kind, size)
    assert V.shape[1] == 3 and F.shape[1] == 3 and F.max() < len(V) and F.min() >= 0
    np.testing.assert_allclose(V.max(0), extent, atol=1e-9)  # MuJoCo sizes are half-lengths
    np.testing.assert_allclose(V.min(0), -np.array(extent), atol=1e-9)
    if kind != "plane":  # closed surface: the signed volume is positive iff normals face outwards
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
        assert vol > 0
        if kind == "box":
            assert vol == pytest.approx(8 * np.prod(size))
        if kind == "sphere":  # 16 x 8 lathe: within 10 % of 4/3 pi r^3
            assert vol == pytest.approx(4 / 3 * np.pi * size[0] ** 3, rel=0.1)


def test_posed_geom_mesh_applies_the_geom_pose():
    quat = [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]  # 90 degrees about y: z -> x
    V, _ = posed_geom_mesh("capsule", [0.02, 0.1, 0], [1, 2, 3], quat)
    np.testing.assert_allclose(V.max(0) - [1, 2, 3], [0.12, 0.02, 0.02], atol=1e-9)
    with pytest.raises(ViewerError, match="geom type 'hfield'"):
        geom_mesh("hfield", [1, 1, 1])


# ------------------------------------------------------------------ layers
def test_layers_go_to_the_world_frame():
    ep = toy_episode()
    pc = toy_cloud(ep)
    rec = Recording.from_episode(ep)
    rec.add_pointcloud(pc)
    gt = rec.layers["ground truth"].data
    np.testing.assert_allclose(gt.mean(1), ep.body_pos[:, 2] + [0, 0, 0.02], atol=0.02)  # back on the cube
    np.testing.assert_allclose(rec.layers["lifted metric"].data, gt, atol=1e-6)
    assert rec.layers["lifted metric"].color == (255, 0, 200)
    chunk = rec.add_points("predicted points", np.broadcast_to(pc.points[:4, None], (4, 3) + pc.points.shape[1:]),
                           steps=[0, 2, 4, 6])
    assert chunk.kind == "chunk" and [chunk.index_at(t) for t in range(8)] == [0, 0, 1, 1, 2, 2, 3, 3]
    path = rec.add_path("predicted actions", np.tile(ep.q[:1, None], (2, 4, 1)), steps=[1, 5])
    assert path.index_at(0) == -1 and path.data.shape == (2, 4, 4, 4)
    np.testing.assert_allclose(rec.ee[:, :3, 3], ep.q[:, :3])  # T_world_base = I
    human = Recording.from_episode(toy_episode(robot=False))
    assert human.ee is None and any("end-effector" in n for n in human.notes)


def test_bad_layers_rejected():
    rec = toy_recording()
    with pytest.raises(ViewerError, match="'x': points have 3 frames"):
        rec.add_points("x", np.zeros((3, 5, 3)))
    with pytest.raises(ViewerError, match="NaN"):
        rec.add_points("x", np.full((8, 5, 3), np.nan))
    with pytest.raises(ViewerError, match="frame must be"):
        rec.add_points("x", np.zeros((8, 5, 3)), frame="robot")
    with pytest.raises(ViewerError, match="steps must be"):
        rec.add_points("x", np.zeros((2, 4, 5, 3)), steps=[3, 1])
    with pytest.raises(ViewerError, match="poses must be"):
        rec.add_path("x", np.zeros((2, 4, 3)))
    with pytest.raises(ViewerError, match="color"):
        rec.add_points("x", np.zeros((8, 5, 3)), color=(300, 0, 0))


# ------------------------------------------------------------------ paths on disk
@pytest.fixture
def toy_tree(tmp_path):
    return write_toy_tree(tmp_path)


def write_toy_tree(tmp_path):
    """outputs-like tree: datasets/<preset>/labeled, lifted/<preset>/labeled/<variant>, results/<model>."""
    ep = toy_episode()
    ds = tmp_path / "datasets" / "tiny" / "labeled"
    save_episode(ep, ds / "ep_00000.npz")
    write_manifest(ds, [{"file": "ep_00000.npz", "task": ep.task}])
    for variant, depth in (("mask-render-metric-n40", "metric"), ("mask-render-mono_points-n40", "mono")):
        save_pointcloud(toy_cloud(ep, depth=depth, noise=0.003 * (depth == "mono")),
                        tmp_path / "lifted" / "tiny" / "labeled" / variant / "ep_00000.npz")
    for model in ("pi0_B", "motovla_RH"):
        save_episode(ep, tmp_path / "results" / model / "ep_00000.npz")
    pc = toy_cloud(ep).points
    save_predictions(tmp_path / "results" / "motovla_RH" / "ep_00000.pred.npz", steps=[0, 4],
                     pred_points=np.stack([pc[1:5], pc[4:8]]), pred_q=np.tile(ep.q[:1, None], (2, 4, 1)),
                     model="MotoVLA (R+H)")
    return tmp_path


def test_open_every_kind_of_path(toy_tree):
    ep_path = toy_tree / "datasets" / "tiny" / "labeled" / "ep_00000.npz"
    rec = open_path(ep_path).recording()  # an episode finds its lifted clouds
    assert set(rec.layers) == {"ground truth", "lifted metric", "lifted mono"}
    cat = open_path(toy_tree / "datasets" / "tiny" / "labeled")
    assert cat.kind == "dataset" and cat.episodes() == ["ep_00000.npz"]
    cat = open_path(toy_tree / "lifted" / "tiny" / "labeled")
    assert cat.kind == "lifted" and cat.entries[""]["ep_00000.npz"].episode.samefile(ep_path)
    assert "lifted mono" in cat.recording().layers
    cat = open_path(toy_tree / "results")
    assert cat.kind == "results" and cat.groups == ["motovla_RH", "pi0_B"]
    rec = cat.recording("ep_00000.npz", "motovla_RH")
    assert rec.layers["predicted points"].kind == "chunk" and rec.layers["predicted actions"].kind == "path"
    assert rec.title.endswith("[MotoVLA (R+H)]")
    rec = cat.recording("ep_00000.npz", "pi0_B")  # shows what exists, says what is missing
    assert "predicted points" not in rec.layers and any("no predictions for pi0_B" in n for n in rec.notes)


def test_bad_paths_give_clear_errors(toy_tree, tmp_path, capsys):
    with pytest.raises(ViewerError, match="path not found"):
        open_path(tmp_path / "nope")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(ViewerError, match="is not an episode, point-cloud or predictions file"):
        open_path(tmp_path / "notes.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ViewerError, match="nothing to view"):
        open_path(tmp_path / "empty")
    with pytest.raises(ViewerError, match="no model 'gpt'"):
        open_path(toy_tree / "results").recording(group="gpt")
    from minimotovla.__main__ import main as cli

    assert cli(["view", str(tmp_path / "nope")]) == 2 and "path not found" in capsys.readouterr().err


# ------------------------------------------------------------------ live server
def _threads():
    return {t.ident for t in threading.enumerate()}


def _new_threads(before, wait=5.0):
    """Threads started since ``before`` that are still alive after up to ``wait`` seconds."""
    deadline = time.time() + wait
    while _threads() - before and time.time() < deadline:
        time.sleep(0.05)
    return [t.name for t in threading.enumerate() if t.ident in _threads() - before]


def test_server_serves_the_page_and_scene_then_stops(toy_tree):
    before = _threads()
    with ViewerServer(open_path(toy_tree / "results"), group="motovla_RH", play=False) as v:
        assert v.host == "127.0.0.1" and v.port > 0
        page = urllib.request.urlopen(v.url, timeout=10).read().decode()
        assert "<html" in page.lower() and "viser" in page.lower()
        names = v.node_names()
        for node in ("/world", "/camera", "/camera/frustum", "/ee", "/scene/cube", "/scene/link2/g4_cylinder",
                     "/layers/predicted_points/points", "/layers/predicted_actions/path",
                     "/layers/predicted_actions/poses"):
            assert node in names, node
        v._frame.value = 5  # the timeline moves the scene
        np.testing.assert_allclose(v.view.nodes["/scene/cube"].position, v.view.rec.body_pos[5, 2], atol=1e-6)
        v._group.value = "pi0_B"  # the model dropdown reloads; pi0 has no predictions
        assert "/layers/predicted_points/points" not in v.node_names()
        assert "no predictions" in v._info.content
    assert _new_threads(before) == []
    with pytest.raises(OSError):
        urllib.request.urlopen(v.url, timeout=2)


def test_server_shows_lifted_layers_of_an_episode(toy_tree):
    with ViewerServer(open_path(toy_tree / "datasets" / "tiny" / "labeled" / "ep_00000.npz")) as v:
        names = v.node_names()
        for node in ("/layers/ground_truth/points", "/layers/lifted_metric/points", "/layers/lifted_metric/trail",
                     "/layers/lifted_mono/points"):
            assert node in names, node
        v.view.set_visible("lifted metric", False)
        assert not v.view.nodes["/layers/lifted_metric/points"].visible
        assert v._toggles.keys() >= {"scene", "camera", "end-effector", "ground truth", "lifted mono"}


def test_unknown_model_stops_the_server(toy_tree):
    before = _threads()
    with pytest.raises(ViewerError, match="no model 'gpt'"):
        ViewerServer(open_path(toy_tree / "results"), group="gpt")
    assert _new_threads(before) == []


def test_port_in_use_is_a_clear_error(toy_tree):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        before = _threads()
        with pytest.raises(ViewerError, match=f"port {port} on 127.0.0.1 is in use"):
            ViewerServer(open_path(toy_tree / "results"), port=port)
        assert _new_threads(before) == []


# ------------------------------------------------------------------ static export
def test_export_is_self_contained_and_small(tmp_path):
    from minimotovla.viewer.export import save_html, show_inline

    rec = toy_recording(T=8)
    out = save_html(rec, tmp_path / "scene.html")
    text = out.read_text()
    assert "__VISER_EMBED_DATA__" in text and text.rstrip().lower().endswith("</html>")
    assert "http://" not in text.split("__VISER_EMBED_DATA__")[1][:200]
    assert out.stat().st_size < 3e6
    assert "srcdoc=" in show_inline(rec).data
    assert "data-minimotovla-caption" in text and "lifted metric" in text.split("data-minimotovla-caption")[1]
    with pytest.raises(ViewerError, match="must end in .html"):
        save_html(rec, tmp_path / "scene.png")


def test_view_command_prints_the_url_and_stops_on_ctrl_c(toy_tree):
    import re
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "minimotovla", "view", str(toy_tree / "datasets" / "tiny" / "labeled")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+", line)
        assert url, line
        assert b"viser" in urllib.request.urlopen(url.group(0), timeout=10).read().lower()
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=90)[0]
    finally:
        proc.kill()
    assert proc.returncode == 0 and "viewer stopped" in out


def test_scene_view_follows_the_recording_frame_by_frame():
    import viser

    from minimotovla.viewer.scene import SceneView, quiet

    rec = toy_recording(T=8)
    rec.add_points("predicted points", np.zeros((2, 4, 5, 3)), steps=[3, 6])
    with quiet():
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server.scene, rec)
        chunk = view.nodes["/layers/predicted_points/points"]
        assert not chunk.visible  # nothing predicted before frame 3
        view.set_frame(4)
        assert chunk.visible
        np.testing.assert_allclose(view.nodes["/scene/link2"].wxyz, rec.body_quat[4, 4], atol=1e-6)
        lifted = rec.layers["lifted metric"]
        np.testing.assert_allclose(view.nodes["/layers/lifted_metric/points"].points, lifted.data[4], atol=1e-6)
        view.set_frame(0)  # 5 points are lost at frame 0: they are not drawn
        assert len(view.nodes["/layers/lifted_metric/points"].points) == lifted.data.shape[1] - 5
        view.set_visible("predicted points", False)
        view.set_frame(7)
        assert not chunk.visible  # a toggled-off layer stays off as time moves
        static = "/scene/world/g0_plane"  # meshes hang under body frames; only those move
        assert static in view.nodes and "/scene/world" not in [f"/scene/{rec.body_names[b]}" for b in view._moving]
    finally:
        with quiet():
            server.stop()


def test_lifted_cloud_without_its_episode_still_shows(tmp_path):
    pc_path = save_pointcloud(toy_cloud(toy_episode()), tmp_path / "lifted" / "tiny" / "labeled" / "v" / "ep_00000.npz")
    rec = open_path(pc_path).recording()
    assert rec.rgb is None and not rec.geoms and "lifted metric" in rec.layers
    assert any("source episode 'ep_00000.npz' not found" in n for n in rec.notes)


def test_view_command_exports_html(toy_tree, tmp_path, capsys):
    args = type("A", (), {"path": str(toy_tree / "results"), "host": "127.0.0.1", "port": 0, "episode": None,
                          "model": "motovla_RH", "export": str(tmp_path / "r.html"), "force": False})
    assert main(args) == 0
    assert "wrote" in capsys.readouterr().out and (tmp_path / "r.html").stat().st_size > 1e5
    args.model, args.export = "pi0_B", str(tmp_path / "pi0.html")  # the export says what is missing too
    assert main(args) == 0
    assert "missing: no predictions for pi0_B" in (tmp_path / "pi0.html").read_text()


def test_real_tiny_episode_scene_and_export(tiny_datasets, tmp_path):
    """A simulator episode: every geom drawable, the end-effector frame from q sits on the
    pinch point of the gripper body (0.108 m along its x axis), the export stays small."""
    from minimotovla.datasets.episode import read_manifest
    from minimotovla.viewer.export import save_html

    folder = tiny_datasets / "labeled"
    cat = open_path(folder)
    rec = cat.recording(read_manifest(folder)[0]["file"])
    kinds = {g[1] for g in rec.geoms}
    assert kinds <= {"box", "sphere", "capsule", "cylinder", "ellipsoid", "plane"}, kinds
    g = rec.body_names.index("gripper_link")
    pinch = rec.body_pos[:, g] + quat_to_matrix(rec.body_quat[:, g])[..., 0] * 0.108  # (T, 3)
    np.testing.assert_allclose(rec.ee[:, :3, 3], pinch, atol=2e-3)
    out = save_html(rec, tmp_path / "real.html")
    assert out.stat().st_size < 4e6, f"export of one episode is {out.stat().st_size / 1e6:.1f} MB"


def test_view_command_stops_on_ctrl_c_even_if_started_with_it_ignored(toy_tree):
    """A Python started with SIGINT ignored (as a child of a process that ignores it) keeps ignoring it
    unless the command installs the handler: it used to hang here."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "minimotovla", "view", str(toy_tree / "datasets" / "tiny" / "labeled")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        assert "http://127.0.0.1:" in proc.stdout.readline()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()


def test_ctrl_c_stops_the_live_viewer_cleanly(toy_tree):
    """SIGINT to the process group (a terminal's Ctrl-C), three times over: exit 0, "viewer stopped", no
    traceback (the playback thread's locks are never interrupted: the signal only sets a flag)."""
    import os
    import signal
    import subprocess
    import sys

    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-m", "minimotovla", "view", str(toy_tree / "results"), "--port", "0"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                env={**os.environ, "MUJOCO_GL": "egl"})
        assert "Ctrl-C to stop" in proc.stdout.readline()
        time.sleep(0.5)                                     # the playback thread is running
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0 and "viewer stopped" in out and "Traceback" not in err, err
