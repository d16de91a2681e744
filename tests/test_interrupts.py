"""Ctrl-C (SIGINT to the process group, as a terminal sends it) in the multi-worker commands.

Each command test starts ``python -m minimotovla ...`` in its own process group with its own
``$MINIMOTOVLA_HOME`` (smoke preset), waits until a first unit of work is on disk, sends SIGINT to
the group and checks: exit status 130, one ``interrupted:`` line and no traceback on stderr, no
temporary file of ``utils.atomic_path`` left, every finished file of the manifest readable, no
process of the command left; the same command run again completes (and resumes, where it can).
The ``interrupts`` helpers, the evaluation loop and ``experiment`` are also tested in this process.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import psutil  # noqa: E402
import pytest  # noqa: E402

from minimotovla import interrupts  # noqa: E402
from minimotovla.datasets.episode import MANIFEST, load_episode, read_manifest  # noqa: E402
from minimotovla.datasets.pointcloud import load_pointcloud  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 90  # seconds any one command may take here


# ------------------------------------------------------------------ helpers: a command and its Ctrl-C
def _env(home: Path) -> dict:
    """The environment of a command: its own home, the smoke preset, one thread per process."""
    env = {k: v for k, v in os.environ.items() if k != "MINIMOTOVLA_PRESET"}
    return {**env, "MINIMOTOVLA_HOME": str(home), "MINIMOTOVLA_SMOKE": "1", "MUJOCO_GL": "egl",
            "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def _start(home: Path, *args: str) -> subprocess.Popen:
    """``python -m minimotovla ARGS`` in a process group of its own (its workers join it, as in a terminal)."""
    return subprocess.Popen([sys.executable, "-m", "minimotovla", *args], env=_env(home), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_ctrl_c_default)


def _ctrl_c_default() -> None:
    """Ctrl-C as in a terminal, even where the tests were started with it ignored (a background job)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(home: Path, *args: str) -> subprocess.CompletedProcess:
    """``python -m minimotovla ARGS`` to its end."""
    return subprocess.run([sys.executable, "-m", "minimotovla", *args], env=_env(home), cwd=REPO,
                          capture_output=True, text=True, timeout=TIMEOUT)


def _ctrl_c_when(proc: subprocess.Popen, ready, timeout: float = TIMEOUT) -> tuple[int, str, list]:
    """Wait until ``ready()``, then Ctrl-C the process group; (exit status, stderr, the processes it had then)."""
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            out, err = proc.communicate()
            pytest.fail(f"the command ended (or hung) before its first unit of work: {proc.returncode}\n{out}\n{err}")
        time.sleep(0.01)
    children = psutil.Process(proc.pid).children(recursive=True)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("the command did not end after Ctrl-C")
    return proc.returncode, err, children


def _processes_of(home: Path) -> list:
    """The live processes whose environment or command line names ``home`` (ours: the others are unreadable)."""
    found = []
    for p in psutil.process_iter(["cmdline", "environ", "status"]):
        info = p.info
        if info["status"] == psutil.STATUS_ZOMBIE or p.pid == os.getpid():
            continue
        if (info["environ"] or {}).get("MINIMOTOVLA_HOME") == str(home) or str(home) in " ".join(info["cmdline"] or ()):
            found.append(p)
    return found


def _check_interrupted(rc: int, err: str, children: list, home: Path) -> str:
    """Exit 130, the last stderr line ``interrupted: ...``, no traceback, no process, no temporary file left;
    the last line."""
    last = err.strip().splitlines()[-1] if err.strip() else ""
    assert rc == interrupts.EXIT_STATUS, err
    assert last.startswith("interrupted:"), err
    assert "Traceback" not in err, err
    _, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, f"processes left: {alive}"
    assert not _processes_of(home), "a process of the command is still running"
    assert not [p for p in home.rglob(".*.tmp*")], "temporary files left"
    return last


# ------------------------------------------------------------------ the commands
@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    """One home for the generate and lift tests (lift then finds its episodes there)."""
    return tmp_path_factory.mktemp("interrupts_home")


def _episodes_on_disk(home: Path) -> list:
    return list((home / "datasets" / "smoke").glob("*/ep_*.npz"))


def test_generate_ctrl_c_keeps_finished_episodes_and_resumes(home):
    from minimotovla.sim.generate import PRESETS, task_list

    args = ("generate", "--workers", "2", "--labeled-per-task", "4")
    proc = _start(home, *args)
    rc, err, children = _ctrl_c_when(proc, lambda: _episodes_on_disk(home))
    assert children, "generate --workers 2 started no worker"
    last = _check_interrupted(rc, err, children, home)
    assert " episodes kept; " in last and last.endswith(interrupts.AGAIN), last
    kept = {}
    for folder in [f for f in (home / "datasets" / "smoke").iterdir() if (f / MANIFEST).is_file()]:
        data = json.loads((folder / MANIFEST).read_text())
        for row in data["episodes"] + data["failed"]:
            kept[folder / row["file"]] = (folder / row["file"]).stat().st_mtime_ns
            load_episode(folder / row["file"])
    assert kept, "no finished episode in the manifests"
    again = _run(home, *args)
    assert again.returncode == 0, again.stderr
    cfg = PRESETS["smoke"]
    for name in ("labeled", "unlabeled", "human"):
        per_task = 4 if name == "labeled" else cfg.per_task[name]
        assert len(read_manifest(home / "datasets" / "smoke" / name)) == per_task * len(task_list(cfg, name))
    assert all(path.stat().st_mtime_ns == t for path, t in kept.items()), "a finished episode was made again"


def test_lift_ctrl_c_keeps_finished_clouds_and_resumes(home):
    lifted = home / "lifted" / "smoke"
    args = ("lift", "--no-progress")
    proc = _start(home, *args)
    rc, err, children = _ctrl_c_when(proc, lambda: list(lifted.glob("*/*/ep_*.npz")))
    last = _check_interrupted(rc, err, children, home)
    assert " episodes done" in last and last.endswith(interrupts.AGAIN), last
    stopped = [f for f in lifted.glob("*/*") if json.loads((f / "report.json").read_text()).get("interrupted")]
    assert len(stopped) == 1, "one dataset's lifting was interrupted"
    clouds = [f / row["file"] for f in lifted.glob("*/*") for row in read_manifest(f)]
    assert clouds and all(load_pointcloud(path).T > 0 for path in clouds)
    kept = {path: path.stat().st_mtime_ns for path in clouds}
    again = _run(home, *args)
    assert again.returncode == 0, again.stderr
    for name in ("labeled", "unlabeled", "human"):
        (folder,) = (lifted / name).iterdir()
        report = json.loads((folder / "report.json").read_text())
        total = len(read_manifest(home / "datasets" / "smoke" / name))
        assert "interrupted" not in report and report["episodes"] == total
        assert report["kept"] + report["dropped_count"] == total == report["kept"] + len(report["dropped"])
        assert len(read_manifest(folder)) == report["kept"]
    assert all(path.stat().st_mtime_ns == t for path, t in kept.items()), "a finished cloud was lifted again"


def test_evaluate_ctrl_c_stops_its_workers(tmp_path):
    out = tmp_path / "home" / "evaluate" / "expert"
    args = ("evaluate", "expert", "--workers", "2", "--worlds", "2", "--episodes", "16", "--tasks",
            "red_cube_on_plate", "--videos", "2", "--no-progress")
    proc = _start(tmp_path / "home", *args)
    rc, err, children = _ctrl_c_when(proc, lambda: list((out / "videos").glob("*.webm")))
    last = _check_interrupted(rc, err, children, tmp_path / "home")
    assert " of 16 episodes rolled out, no summary written; " in last, last
    assert not (out / "summary.json").exists()
    again = _run(tmp_path / "home", *args)
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "summary.json").read_text())["tasks"]["red_cube_on_plate"]["n"] == 16


# ------------------------------------------------------------------ in this process
@pytest.fixture
def default_ctrl_c():
    """SIGINT handled by Python's own handler (KeyboardInterrupt) during the test, as in a command."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


def test_deferred_ctrl_c_sets_the_flag_and_a_second_one_raises(default_ctrl_c):
    with interrupts.deferred_ctrl_c() as ctrl_c:
        assert not ctrl_c.requested
        signal.raise_signal(signal.SIGINT)
        assert ctrl_c.requested
        with interrupts.deferred_ctrl_c() as inner:                     # nested: the same flag
            assert inner is ctrl_c
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)


def _ctrl_c_at_one(job: int) -> int:
    if job == 1:
        signal.raise_signal(signal.SIGINT)
    return job


def test_finished_in_this_process_ends_after_the_job_in_progress(default_ctrl_c):
    with interrupts.deferred_ctrl_c() as ctrl_c:
        assert list(interrupts.finished(_ctrl_c_at_one, [0, 1, 2, 3], None, ctrl_c)) == [0, 1]
        assert ctrl_c.requested


def _running(pid: int) -> bool:
    """True while process ``pid`` exists and is not a zombie."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_finished_in_a_pool_stops_its_workers_at_once(default_ctrl_c):
    pool = interrupts.spawn_executor(2)
    t0 = time.monotonic()
    with interrupts.deferred_ctrl_c() as ctrl_c:
        pids = []
        for _ in interrupts.finished(time.sleep, [0.0, 30, 30, 30], pool, ctrl_c):   # the first (0 s) job
            pids = [p.pid for p in pool._processes.values()]
            ctrl_c.requested = True                                      # as the first Ctrl-C does
    assert time.monotonic() - t0 < 20 and pids
    assert not [pid for pid in pids if _running(pid)], "a worker is still running"


def test_remove_temporaries_removes_only_atomic_path_leftovers(tmp_path):
    keep = [tmp_path / "ep_000001.npz", tmp_path / ".hidden", tmp_path / "manifest.json"]
    for path in keep + [tmp_path / ".ep_000002.AbCd_123.tmp.npz"]:          # the last: what a killed worker leaves
        path.write_text("x")
    assert [p.name for p in interrupts.remove_temporaries(tmp_path)] == [".ep_000002.AbCd_123.tmp.npz"]
    assert sorted(tmp_path.iterdir()) == sorted(keep)


class CtrlCPolicy:
    """A random policy that presses Ctrl-C (once, whichever copy of it) at step 8 of an episode."""

    name = "ctrl-c"
    pressed = False

    def __init__(self):
        from minimotovla.evaluate.policy import RandomPolicy

        self.random = RandomPolicy()

    def reset(self, world, seed: int) -> None:
        self.random.reset(world, seed)

    def act(self, obs: dict):
        if obs["t"] >= 8 and not CtrlCPolicy.pressed:
            CtrlCPolicy.pressed = True
            signal.raise_signal(signal.SIGINT)
        return self.random.act(obs)


def test_evaluate_in_this_process_stops_at_the_next_decision(default_ctrl_c, tmp_path):
    from minimotovla.evaluate.runner import evaluate

    CtrlCPolicy.pressed = False
    with pytest.raises(interrupts.Interrupted, match=r"0 of 4 episodes rolled out, no summary written"):
        evaluate(CtrlCPolicy(), ["red_cube_on_plate", "push_button"], 2, workers=1, record_videos=0,
                 out_dir=tmp_path, progress=False, worlds=2)
    assert not (tmp_path / "summary.json").exists() and not list(tmp_path.rglob(".*.tmp*"))


def test_experiment_keeps_every_finished_run(default_ctrl_c, tmp_path, monkeypatch):
    """Ctrl-C in the second run's evaluation: the first run's summary is kept, the second writes none."""
    from minimotovla.evaluate import experiment as ex
    from minimotovla.evaluate.policy import RandomPolicy

    def run_variant(variant, seed, cfg, preset, out, root=None, progress=True, fraction=1.0, tasks=None):
        policy = CtrlCPolicy() if variant == "motovla-rh" else RandomPolicy()
        return ex.evaluate_once(ex.run_folder(out, variant, seed, cfg, fraction), policy, cfg,
                                ["red_cube_on_plate"], {"row": variant}, progress=False)

    monkeypatch.setattr(ex, "run_variant", run_variant)
    CtrlCPolicy.pressed = False
    cfg = ex.experiment_config("tiny", fractions=(), references=(), videos=0)
    folders = ex.run_folders(cfg, tmp_path)
    folders[1].mkdir(parents=True)
    (folders[1] / ".summary.ABCDEFGH.tmp.json").write_text("{")          # as a killed process leaves it
    with pytest.raises(interrupts.Interrupted) as caught:
        ex.run_experiment("tiny", tmp_path, cfg=cfg, progress=False)
    assert str(caught.value) == "interrupted: 1 of 2 runs kept; run the same command again to continue"
    assert (folders[0] / "summary.json").is_file() and not (folders[1] / "summary.json").exists()
    assert not list(tmp_path.rglob(".*.tmp*"))
    (call,) = json.loads((tmp_path / "runtime.json").read_text())        # the stopped call's time counts too
    assert call["interrupted"] is True and call["seconds_this_call"] > 0
