"""The perception-error sweep (evaluate/noise.py): the privileged policy with a position error."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from minimotovla.evaluate import noise
from minimotovla.train.privileged import PRIVILEGED, PrivilegedPolicy, check_noise_mm, train_privileged
from minimotovla.utils import BadInput


@pytest.fixture(scope="module")
def privileged(tiny_datasets, tmp_path_factory):
    path = tmp_path_factory.mktemp("priv") / "privileged.pt"
    train_privileged(tiny_datasets / "labeled", path, PRIVILEGED["tiny"], seed=0)
    return path


class _World:
    """Just what PrivilegedPolicy.act reads: the task and body positions."""

    def __init__(self, task):
        from minimotovla.sim import TASKS

        self.task, self.pos = TASKS[task], {}

    def body_pose(self, name):
        return self.pos.setdefault(name, np.array([0.3, 0.05, 0.02]) + 0.01 * len(self.pos)), np.eye(3)


def test_offsets_are_horizontal_per_episode_and_of_the_asked_size(privileged):
    pol = PrivilegedPolicy(privileged, noise_mm=10.0)
    offs = []
    for seed in range(400):
        pol.reset(None, seed)
        offs.append(pol.offset.copy())
    offs = np.stack(offs)                                                     # (400, 2, 3) metres
    assert np.all(offs[..., 2] == 0)                                          # heights stay true
    radial = np.linalg.norm(offs[..., :2], axis=-1).mean() * 1000
    assert abs(radial - noise.mean_offset_mm(10.0)) < 0.08 * noise.mean_offset_mm(10.0)
    pol.reset(None, 7)
    again = pol.offset.copy()
    pol.reset(None, 7)
    assert np.array_equal(again, pol.offset)                                  # a function of the episode seed


def test_the_policy_reads_the_true_position_plus_its_offset(privileged, monkeypatch):
    import minimotovla.train.privileged as priv

    seen = []
    real = priv.features
    monkeypatch.setattr(priv, "features", lambda q, task, o, t: seen.append((o, t)) or real(q, task, o, t))
    world = _World("red_cube_on_plate")
    for mm in (0.0, 20.0):
        pol = PrivilegedPolicy(privileged, noise_mm=mm)
        pol.reset(world, 3)
        a = pol.act({"world": world, "q": np.zeros(7)})
        assert a.shape == (4, 7) and np.isfinite(a).all()
        o, t = seen[-1]
        np.testing.assert_allclose(o - world.body_pose("red_cube")[0], pol.offset[0])
        np.testing.assert_allclose(t - world.body_pose("plate")[0], pol.offset[1])
        assert (np.abs(pol.offset).max() == 0) == (mm == 0)


def test_pixel_scale_agrees_with_a_pinhole_projection_by_hand():
    from minimotovla.sim import TASKS
    from minimotovla.sim.world import build_world

    seed, task = 1_000_000, "green_cube_in_basket"
    got = noise.pixel_scale_mm([task], {task: [seed]}, image_side=96, scenes=1)
    world = build_world(seed, task)
    K, T = world.K, world.T_world_cam
    side = world.image_size[1]
    cam = np.linalg.inv(T)
    ratios = []
    for body in (TASKS[task].obj, TASKS[task].target):
        p = world.body_pose(body)[0]
        for d in ([0.01, 0, 0], [0, 0.01, 0]):
            uv = []
            for x in (p, p + np.array(d)):
                c = cam[:3, :3] @ x + cam[:3, 3]
                uv.append((K @ (c / c[2]))[:2])
            ratios.append(10.0 / (np.linalg.norm(uv[1] - uv[0]) * 96 / side))
    world.close()
    assert got == pytest.approx(float(np.mean(ratios)), rel=1e-6)
    assert 3 < got < 30                                                        # mm per pixel of a 96 px image


def test_mean_offset_is_the_rayleigh_mean():
    rng = np.random.default_rng(0)
    assert np.linalg.norm(rng.normal(0, 7.0, (200_000, 2)), axis=1).mean() == pytest.approx(
        noise.mean_offset_mm(7.0), rel=0.01)
    assert noise.mean_offset_mm(2.0) == pytest.approx(2.0 * math.sqrt(math.pi / 2))


@pytest.mark.parametrize("bad", [-1, float("nan"), "ten", 1e6])
def test_bad_noise_is_refused(bad):
    with pytest.raises(BadInput):
        check_noise_mm(bad)


def _cli(root, *args):
    env = {"MINIMOTOVLA_HOME": str(root), "MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-m", "minimotovla", *args], capture_output=True, text=True, env=env,
                          timeout=600)


def test_cli_sweeps_writes_its_files_and_refuses_bad_input(privileged, tmp_path, monkeypatch, cli_here):
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path))
    out = tmp_path / "sweep"
    r = _cli(tmp_path, "noise-sweep", str(privileged), "--mm", "0,40", "--episodes", "1", "--workers", "1",
             "--tasks", "red_cube_on_plate", "--no-progress", "--out", str(out), "--mark-px", "1.5")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "sweep.json").read_text())
    assert [lv["sigma_mm"] for lv in res["levels"]] == [0.0, 40.0] and res["mm_per_px"] > 0
    assert (out / "sweep.png").stat().st_size > 5000
    for args in (["--mm", "5,nan"], ["--mm", "5,5"], ["--tasks", "fly"], ["--episodes", "0"]):
        code, err = cli_here("noise-sweep", str(privileged), *args, "--out", str(tmp_path / "bad"))
        assert code == 2 and err.startswith("error:") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "bad").exists()
    code, err = cli_here("evaluate", "expert", "--position-noise", "5", "--episodes", "1")
    assert code == 2 and "privileged" in err
    for policy in ("expert", str(privileged)):
        code, err = cli_here("evaluate", policy, "--boxes-from", "simulator", "--episodes", "1")
        assert code == 2 and "boxes" in err and len(err.strip().splitlines()) == 1, err
    missing = _cli(tmp_path, "noise-sweep", str(tmp_path / "none.pt"))       # and one refusal as a process
    assert missing.returncode == 2 and "no such checkpoint" in missing.stderr


def test_a_stage2_checkpoint_takes_no_position_noise(tmp_path):
    from minimotovla.train.policy import load_policy

    fake = Path(tmp_path) / "stage2.pt"
    fake.write_bytes(b"not a checkpoint")
    with pytest.raises(BadInput):
        load_policy(fake, noise_mm=5.0)
