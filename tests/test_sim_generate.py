"""The generated datasets: contents, caching, atomic writes and clear errors."""
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from minimotovla.datasets.episode import EpisodeError, load_episode, read_manifest  # noqa: E402
from minimotovla.sim import EVAL_SEED_START  # noqa: E402
from minimotovla.sim.generate import PRESETS, ensure_datasets, episode_paths, task_list  # noqa: E402
from minimotovla.utils import BadInput  # noqa: E402


def test_three_datasets_with_the_right_contents(tiny_datasets):
    cfg = PRESETS["tiny"]
    for name in ("labeled", "unlabeled", "human"):
        rows = read_manifest(tiny_datasets / name)
        assert {r["task"] for r in rows} == set(task_list(cfg, name))
        for path in episode_paths(tiny_datasets / name):
            ep = load_episode(path)
            assert ep.success and ep.seed < EVAL_SEED_START and ep.image_size == cfg.image_size
            assert (ep.q is not None) == (name == "labeled") == (ep.actions is not None)
            assert ep.embodiment == ("human" if name == "human" else "robot")
            assert ep.mask.any(axis=(1, 2)).mean() > 0.8, "the embodiment is visible in most frames"
            assert ep.instruction and ep.extra["dataset"] == name


def test_second_run_is_cached(tiny_datasets):
    before = {p: p.stat().st_mtime_ns for p in tiny_datasets.rglob("ep_*.npz")}
    ensure_datasets(preset="tiny", root=tiny_datasets.parents[1])
    after = {p: p.stat().st_mtime_ns for p in tiny_datasets.rglob("ep_*.npz")}
    assert before == after
    assert not list(tiny_datasets.rglob(".*tmp*")), "temporary files left behind"


def test_interrupted_run_is_completed(tiny_datasets, tmp_path):
    """A missing episode (as if the run had been killed) is regenerated, nothing else."""
    import shutil

    root = tmp_path / "home"
    shutil.copytree(tiny_datasets, root / "datasets" / "tiny")
    folder = root / "datasets" / "tiny" / "labeled"
    victim = episode_paths(folder)[0]
    victim.unlink()
    others = {p: p.stat().st_mtime_ns for p in folder.glob("ep_*.npz")}
    ensure_datasets(preset="tiny", root=root, datasets=["labeled"])
    assert victim.is_file() and load_episode(victim).success
    assert all(p.stat().st_mtime_ns == t for p, t in others.items())


def test_more_labeled_demos_keep_the_presets_own_and_add_the_next_seeds(tiny_datasets, tmp_path):
    import shutil

    root = tmp_path / "more"
    shutil.copytree(tiny_datasets, root / "datasets" / "tiny")
    folder = root / "datasets" / "tiny" / "labeled"
    before = {p: p.stat().st_mtime_ns for p in folder.glob("ep_*.npz")}
    ensure_datasets(preset="tiny", root=root, datasets=["labeled"], labeled_per_task=2)
    rows = read_manifest(folder)
    tasks = task_list(PRESETS["tiny"], "labeled")
    assert sorted(r["task"] for r in rows) == sorted(tasks * 2)
    assert all(p.stat().st_mtime_ns == t for p, t in before.items())        # the preset's own demos stay
    first = {r["task"]: r["seed"] for r in read_manifest(tiny_datasets / "labeled")}
    for task in tasks:
        seeds = sorted(r["seed"] for r in rows if r["task"] == task)
        assert seeds[0] == first[task] and seeds[1] > seeds[0]
    assert sorted(p.name for p in (root / "datasets" / "tiny").iterdir()) == sorted(
        p.name for p in tiny_datasets.iterdir())


def test_a_preset_with_more_labeled_demos_gets_its_own_folder_and_keeps_the_shared_one(tiny_datasets, tmp_path,
                                                                                     monkeypatch):
    import shutil

    from minimotovla.sim import generate
    from minimotovla.train.stage2 import load_labeled

    root = tmp_path / "own"
    shutil.copytree(tiny_datasets, root / "datasets" / "tiny")
    shared = root / "datasets" / "tiny" / "labeled"
    before = sorted((p.name, p.stat().st_mtime_ns) for p in shared.iterdir())
    monkeypatch.setitem(generate.LABELED, "tiny", 2)
    own = generate.labeled_dir("tiny", root)
    assert own == root / "datasets" / "tiny" / "labeled_2"
    ensure_datasets(preset="tiny", root=root, datasets=["labeled"])
    assert sorted((p.name, p.stat().st_mtime_ns) for p in shared.iterdir()) == before     # untouched
    rows, first = read_manifest(own), {r["task"]: r["seed"] for r in read_manifest(shared)}
    tasks = task_list(PRESETS["tiny"], "labeled")
    assert sorted(r["task"] for r in rows) == sorted(tasks * 2)
    assert all(min(r["seed"] for r in rows if r["task"] == t) == first[t] for t in tasks)  # the shared ones first
    ds = load_labeled("tiny", 32, 0.5, root)
    assert [os.path.dirname(p) for p in ds.paths] == [str(own)] * len(rows)


def test_bad_files_and_folders_give_clear_errors(tiny_datasets, tmp_path):
    with pytest.raises(EpisodeError, match="not found"):
        episode_paths(tmp_path / "no_such_dataset")
    path = episode_paths(tiny_datasets / "labeled")[0]
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:1000])
    with pytest.raises(EpisodeError, match="corrupt or truncated"):
        load_episode(tmp_path / "cut.npz")
    with pytest.raises(ValueError, match="unknown datasets"):
        ensure_datasets(preset="tiny", root=tmp_path, datasets=["imagenet"])
    with pytest.raises(ValueError, match="unknown preset"):
        ensure_datasets(preset="huge", root=tmp_path)
    manifest = json.loads((tiny_datasets / "labeled" / "manifest.json").read_text())
    assert manifest["failed"] == [] or all(not r["success"] for r in manifest["failed"])
    assert np.all([r["success"] for r in manifest["episodes"]])


def test_failed_runs_are_counted_and_kept_out(tmp_path, monkeypatch):
    """A run whose success check fails is listed under "failed", never under "episodes",
    and the generator tries the next seed instead."""
    from minimotovla.sim import generate

    real = generate.run_episode
    first = generate.seed_for("labeled", "red_cube_on_plate", 0)

    def flaky(dataset, task, seed, image_size, max_steps):
        ep = real(dataset, task, seed, image_size, max_steps)
        ep.success = ep.success and seed != first  # pretend the first seed failed
        return ep

    monkeypatch.setattr(generate, "run_episode", flaky)
    cfg = generate.GenConfig(image_size=(32, 32), per_task={"labeled": 1}, tasks={"labeled": ["red_cube_on_plate"]})
    rows = generate.generate_dataset("labeled", cfg, tmp_path / "labeled")
    manifest = json.loads((tmp_path / "labeled" / "manifest.json").read_text())
    assert [r["seed"] for r in manifest["failed"]] == [first]
    assert [r["seed"] for r in manifest["episodes"]] == [first + 1]
    assert [r["seed"] for r in read_manifest(tmp_path / "labeled")] == [first + 1] and len(rows) == 2


def test_more_videos_get_their_own_folder_and_the_control_reads_as_many_from_the_tasks_it_keeps(tiny_datasets,
                                                                                                tmp_path, monkeypatch):
    """A preset of ``VIDEOS`` fills ``human_<n>`` (the shared folder untouched, its seeds first); stage 1 reads the
    first ``videos_per_task`` of each task, and a variant that leaves a task out reads as many videos in all from
    the others (``train/stage1.py: load_video_data``)."""
    import shutil
    from dataclasses import replace

    from minimotovla.sim import generate
    from minimotovla.train.stage1 import load_video_data
    from minimotovla.train.variants import get_variant

    root = tmp_path / "own"
    shutil.copytree(tiny_datasets, root / "datasets" / "tiny")
    shared = root / "datasets" / "tiny" / "human"
    before = sorted((p.name, p.stat().st_mtime_ns) for p in shared.iterdir())
    monkeypatch.setitem(generate.VIDEOS, "tiny", {"human": 2})
    own = generate.video_dir("tiny", "human", root)
    assert own == root / "datasets" / "tiny" / "human_2"
    ensure_datasets(preset="tiny", root=root, datasets=["human"])
    assert sorted((p.name, p.stat().st_mtime_ns) for p in shared.iterdir()) == before     # untouched
    rows, first = read_manifest(own), {r["task"]: r["seed"] for r in read_manifest(shared)}
    tasks = task_list(PRESETS["tiny"], "human")
    assert sorted(r["task"] for r in rows) == sorted(tasks * 2)
    assert all(min(r["seed"] for r in rows if r["task"] == t) == first[t] for t in tasks)
    var = replace(get_variant("motovla-rh"), stage1=("human",), weights=(1.0,))
    main = load_video_data("tiny", var, 32, 16, root, 0.0, videos_per_task=1)[0]
    lifted = read_manifest(main.episode_paths[0].parents[3] / "lifted" / "tiny" / "human_2" / "mask-render-metric-n16")
    assert sorted(pc.task for pc in main.clouds) == sorted(tasks)
    assert {pc.seed for pc in main.clouds} == {min(r["seed"] for r in lifted if r["task"] == t) for t in tasks}
    keep = max(tasks, key=lambda t: sum(r["task"] == t for r in lifted))                # lifting kept both of it
    out = tuple(t for t in tasks if t != keep)
    control = load_video_data("tiny", replace(var, leave_out=out), 32, 16, root, 0.0, videos_per_task=1)[0]
    assert [pc.task for pc in control.clouds] == [keep] * 2                              # as many videos in all
    with pytest.raises(BadInput, match="fewer"):
        load_video_data("tiny", replace(var, leave_out=out), 32, 16, root, 0.0, videos_per_task=2)
