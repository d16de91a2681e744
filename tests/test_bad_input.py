"""Bad input never destroys data: a table of bad command lines, each run as a subprocess.

Every row must exit 2 with exactly one ``error:`` line on stderr (no traceback),
and leave every file of its scratch folder byte-identical, with no file added:
the sentinel ``keep.txt`` outside every output folder, a good checkpoint, a
previous lift output, a dataset, a student's notebook. The rows run two at a
time; each scratch folder is its own ``$MINIMOTOVLA_HOME`` (tiny preset).
"""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


# ------------------------------------------------------------------ the scratch folder of a row
def _template(folder: Path) -> Path:
    """keep.txt, home/ (a good checkpoint), ds/ (a dataset of one real episode), o/ (a previous
    lift output), nb/ (a solution notebook), student/ (a student's copy), afile (a plain file)."""
    from test_lifting import synthetic_episode

    from minimotovla.datasets.episode import save_episode, write_manifest

    (folder / "keep.txt").write_text("the sentinel: outside every output folder\n")
    ckpt = folder / "home" / "checkpoints" / "tiny"
    ckpt.mkdir(parents=True)
    (ckpt / "stage0.pt").write_bytes(b"a good, trained checkpoint")
    (ckpt / "stage0.json").write_text("{}")
    ep = synthetic_episode(T=6, seed=1)
    save_episode(ep, folder / "ds" / "ep_00000.npz")
    write_manifest(folder / "ds", [{"file": "ep_00000.npz", "T": ep.T}])
    (folder / "o").mkdir()
    for name in ("ep_00000.npz", "manifest.json", "report.json"):
        (folder / "o" / name).write_text(f"previous lift output {name}")
    (folder / "nb").mkdir()
    shutil.copy(REPO / "notebooks" / "01_flow_matching.ipynb", folder / "nb")
    (folder / "student").mkdir()
    (folder / "student" / "01_flow_matching.ipynb").write_text("a student's own work")
    (folder / "afile").write_text("a plain file, not a folder")
    return folder


def _manifest(rows):
    """A prep step: replace ds/manifest.json with ``rows`` (a str is written as is)."""
    def prep(root: Path):
        text = rows if isinstance(rows, str) else json.dumps({"episodes": rows})
        (root / "ds" / "manifest.json").write_text(text.replace("{root}", str(root)))
    return prep


def _symlink_out(root: Path):
    (root / "ds" / "ep_link.npz").symlink_to(root / "keep.txt")
    _manifest([{"file": "ep_link.npz"}])(root)


def _damage(name: str, how: str):
    """A prep step that damages ds/ep_00000.npz (rewritten as ``name``)."""
    def prep(root: Path):
        src = root / "ds" / "ep_00000.npz"
        with np.load(src, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        if how == "truncate":
            (root / name).write_bytes(src.read_bytes()[:2000])
            return
        if how == "nan":
            data["depth"] = data["depth"].copy()
            data["depth"][0, 0, 0] = np.nan
        elif how == "extra":
            data["surprise"] = np.zeros(3)
        elif how == "shape":
            data["K"] = np.eye(4)
        elif how == "pickle":
            data["rgb"] = np.array([{"a": 1}], dtype=object)
        elif how == "meta":
            data["meta_json"] = np.array('{"task": "a", "task": "b"}')
        with open(root / name, "wb") as fh:
            np.savez(fh, **data)
    return prep


def _results(how: str):
    """A results folder res/model/ep_00000.npz with a damaged predictions file beside it."""
    def prep(root: Path):
        (root / "res" / "model").mkdir(parents=True)
        shutil.copy(root / "ds" / "ep_00000.npz", root / "res" / "model")
        pred = root / "res" / "model" / "ep_00000.pred.npz"
        if how == "truncate":
            pred.write_bytes(b"PK\x03\x04 truncated")
        else:
            np.savez(pred, meta_json=np.array("{}"), steps=np.arange(2), pred_q=np.full((2, 4, 7), np.nan))
    return prep


def _both(*steps):
    def prep(root: Path):
        for step in steps:
            step(root)
    return prep


# ------------------------------------------------------------------ the table
# (id, command line, what the error line must contain, prep step or None, extra environment)
CASES = [
    # lift: names read from a manifest are never trusted
    ("lift-manifest-absolute", "lift --src ds --out out", "not a plain relative name",
     _manifest([{"file": "{root}/keep.txt"}]), {}),
    ("lift-manifest-dotdot", "lift --src ds --out out", "not a plain relative name",
     _manifest([{"file": "../keep.txt"}]), {}),
    ("lift-manifest-symlink-out", "lift --src ds --out out", "leads outside the folder", _symlink_out, {}),
    ("lift-manifest-absolute-into-old-output", "lift --src ds --out o", "not a plain relative name",
     _manifest([{"file": "{root}/o/ep_00000.npz"}]), {}),
    ("lift-manifest-invalid-json", "lift --src ds --out out", "not valid JSON", _manifest("{\"episodes\": [}"), {}),
    ("lift-manifest-duplicated-key", "lift --src ds --out out", "duplicated key",
     _manifest('{"episodes": [], "episodes": []}'), {}),
    ("lift-manifest-duplicated-row", "lift --src ds --out out", "twice",
     _manifest([{"file": "ep_00000.npz"}, {"file": "ep_00000.npz"}]), {}),
    ("lift-manifest-not-a-list", "lift --src ds --out out", "no list of", _manifest('{"episodes": 3}'), {}),
    ("lift-manifest-row-without-file", "lift --src ds --out out", "not an object with a", _manifest([{"T": 3}]), {}),
    ("lift-manifest-file-not-a-string", "lift --src ds --out out", "is not a file name", _manifest([{"file": 7}]), {}),
    # lift: folders
    ("lift-src-is-out", "lift --src ds --out ds", "same folder or nested", None, {}),
    ("lift-out-inside-src", "lift --src ds --out ds/lifted", "same folder or nested", None, {}),
    ("lift-src-inside-out", "lift --src ds --out .", "same folder or nested", None, {}),
    ("lift-out-is-a-file", "lift --src ds --out afile", "is not a folder", None, {}),
    ("lift-src-without-out", "lift --src ds", "--src needs --out", None, {}),
    ("lift-out-without-src", "lift --out out", "--out needs --src", None, {}),
    ("lift-src-missing", "lift --src nope --out out", "dataset directory not found", None, {}),
    # lift: settings
    ("lift-grid-1e9-points", "lift --src ds --out out --sampling grid --n-points 1000000000", "1..10,000", None, {}),
    ("lift-zero-points", "lift --src ds --out out --n-points 0", "--n-points must be an integer in 1..10,000", None, {}),
    ("lift-negative-points", "lift --src ds --out out --n-points -3", "--n-points", None, {}),
    ("lift-points-not-a-number", "lift --src ds --out out --n-points many", "invalid int value", None, {}),
    ("lift-fb-nan", "lift --src ds --out out --fb-threshold nan", "--fb-threshold must be a finite number", None, {}),
    ("lift-fb-negative", "lift --src ds --out out --fb-threshold -1", "--fb-threshold", None, {}),
    ("lift-seed-negative", "lift --src ds --out out --seed -1", "--seed must be an integer", None, {}),
    ("lift-sampling-choice", "lift --src ds --out out --sampling spiral", "invalid choice", None, {}),
    ("lift-preset-unknown", "lift --preset huge", "unknown preset", None, {}),
    ("lift-above-memory-budget", "lift --src ds --out out --n-points 10000", "above the memory budget", None,
     {"MINIMOTOVLA_MEMORY_GB": "0.001"}),
    # view: loaders fail cleanly and name the file
    ("view-truncated-episode", "view bad.npz --export out.html", "bad.npz", _damage("bad.npz", "truncate"), {}),
    ("view-nan-episode", "view bad.npz --export out.html", "NaN", _damage("bad.npz", "nan"), {}),
    ("view-extra-field-episode", "view bad.npz --export out.html", "unexpected or duplicated fields",
     _damage("bad.npz", "extra"), {}),
    ("view-wrong-shape-episode", "view bad.npz --export out.html", "'K' has shape", _damage("bad.npz", "shape"), {}),
    ("view-pickled-episode", "view bad.npz --export out.html", "bad.npz", _damage("bad.npz", "pickle"), {}),
    ("view-duplicated-metadata-key", "view bad.npz --export out.html", "bad.npz", _damage("bad.npz", "meta"), {}),
    ("view-truncated-predictions", "view res --export out.html", "ep_00000.pred.npz", _results("truncate"), {}),
    ("view-nan-predictions", "view res --export out.html", "pred_q contains NaN", _results("nan"), {}),
    ("view-missing-path", "view nope", "path not found", None, {}),
    ("view-bad-host", "view ds --host nosuch.invalid", "--host must be an IP address", None, {}),
    ("view-port-too-big", "view ds --port 70000", "--port must be in 0..65535", None, {}),
    ("view-export-is-a-folder", "view ds --export o", "is a folder", None, {}),
    ("view-unknown-episode", "view ds --episode ep_99999.npz --export out.html", "ep_99999", None, {}),
    # train: settings checked before any work; the good checkpoint stays
    ("train-negative-steps", "train --stage 0 --steps -5", "--steps must be an integer in 1..1,000,000", None, {}),
    ("train-zero-steps", "train --stage 0 --steps 0", "--steps", None, {}),
    ("train-zero-batch", "train --stage 0 --batch 0", "--batch must be an integer in 1..512", None, {}),
    ("train-nan-lr", "train --stage 0 --lr nan", "--lr must be a finite number", None, {}),
    ("train-missing-cuda-device", "train --stage 0 --device cuda:99", "cuda:99", None, {}),
    ("train-unknown-device", "train --stage 0 --device tpu", "--device must be", None, {}),
    ("train-stage2-before-stage1", "train --stage 2 --variant grid", "starts from stage 1", None, {}),
    ("train-variant-unknown", "train --stage 1 --variant nope", "unknown variant", None, {}),
    ("train-zero-threads", "train --stage 0 --threads 0", "--threads", None, {}),
    ("train-unknown-preset", "train --stage 0 --preset huge", "unknown preset", None, {}),
    ("train-home-is-a-file", "train --stage 0", "is not a folder", None, {"MINIMOTOVLA_HOME": "afile"}),
    ("train-negative-loc-sigma", "train --stage 0 --loc-sigma -1", "--loc-sigma must be a finite number", None, {}),
    ("train-pack-with-aux-loss", "train --stage 0 --pack", "--pack needs --aux-weight 0", None, {}),
    # vlm-report: the checkpoint must exist and be a stage-0 checkpoint
    ("vlm-report-missing-checkpoint", "vlm-report nope.pt", "not found", None, {}),
    ("vlm-report-corrupt-checkpoint", "vlm-report home/checkpoints/tiny/stage0.pt --json out.json", "corrupt",
     None, {}),
    # generate
    ("generate-zero-workers", "generate --workers 0", "--workers must be an integer in 1..64", None, {}),
    ("generate-unknown-dataset", "generate --datasets labeled,robots", "--datasets must be", None, {}),
    ("generate-no-dataset", "generate --datasets ,", "--datasets must be", None, {}),
    ("generate-unknown-preset", "generate --preset huge", "unknown preset", None, {}),
    ("generate-out-is-a-file", "generate --out afile", "is not a folder", None, {}),
    # bench, demo
    ("bench-paper", "bench --preset paper", "counted, not timed", None, {}),
    ("bench-zero-repeats", "bench --preset tiny --repeats 0", "--repeats must be an integer in 1..10,000", None, {}),
    ("bench-json-is-a-folder", "bench --preset tiny --json o", "is a folder", None, {}),
    ("bench-policy-missing", "bench --preset tiny --policy missing.pt", "not found", None, {}),
    ("bench-json-onto-a-checkpoint", "bench --preset tiny --json home/checkpoints/tiny/stage0.pt",
     "is a checkpoint of the project", None, {}),
    ("bench-json-onto-an-episode", "bench --preset tiny --json ds/ep_00000.npz", "is an episode", None, {}),
    ("bench-json-onto-a-manifest", "bench --preset tiny --json ds/manifest.json", "is a dataset manifest", None, {}),
    ("vlm-report-json-onto-its-input", "vlm-report home/checkpoints/tiny/stage0.pt --json home/checkpoints/tiny/stage0.pt",
     "is an input of this command", None, {}),
    ("bench-zero-procs", "bench --preset tiny --procs 0", "--procs must be an integer", None, {}),
    ("train-zero-procs", "train --stage 2 --preset tiny --procs 0", "--procs must be an integer", None, {}),
    ("train-procs-stage0", "train --stage 0 --preset tiny --procs 2", "--procs applies to stages 1 and 2", None, {}),
    ("train-procs-batch", "train --stage 2 --preset tiny --procs 3", "must be a multiple of it", None, {}),
    ("train-bad-precision", "train --stage 2 --preset tiny --precision fp16", "invalid choice", None, {}),
    ("demo-unknown-step", "demo --only fly", "unknown demo step", None, {}),
    ("demo-out-is-a-file", "demo --out afile", "is not a folder", None, {}),
    # exercises (refusals implemented in exercises.py)
    ("exercises-out-is-the-notebooks", "exercises --notebooks nb --out nb", "nb", None, {}),
    ("exercises-out-inside-the-notebooks", "exercises --notebooks nb --out nb/student", "nb", None, {}),
    ("exercises-existing-file", "exercises --notebooks nb --out student", "--force", None, {}),
    # the command line itself
    ("no-command", "", "no COMMAND given", None, {}),
    ("unknown-command", "fly", "invalid choice", None, {}),
    ("unknown-option", "lift --bogus", "unrecognized arguments", None, {}),
]
if not AS_ROOT:  # root writes through read-only permissions: the row means nothing there
    CASES.append(("lift-out-read-only", "lift --src ds --out ro/out", "not writable",
                  lambda root: (root / "ro").mkdir(mode=0o555), {}))


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _run(case, template: Path, scratch: Path) -> dict:
    name, line, _, prep, env_extra = case
    root = scratch / name
    shutil.copytree(template, root, symlinks=True)
    if prep is not None:
        prep(root)
    before = _snapshot(root)
    env = {**os.environ, "MINIMOTOVLA_HOME": str(root / "home"), "MINIMOTOVLA_PRESET": "tiny",
           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("MINIMOTOVLA_DEBUG", None)
    env.update({k: str(root / v) if k == "MINIMOTOVLA_HOME" else v for k, v in env_extra.items()})
    proc = subprocess.run([sys.executable, "-m", "minimotovla", *line.split()], cwd=root, env=env,
                          capture_output=True, text=True, timeout=60)
    return {"rc": proc.returncode, "stderr": proc.stderr, "stdout": proc.stdout,
            "before": before, "after": _snapshot(root)}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    template = _template(tmp_path_factory.mktemp("bad_input_template"))
    scratch = tmp_path_factory.mktemp("bad_input")
    with ThreadPoolExecutor(2) as pool:
        out = pool.map(lambda c: _run(c, template, scratch), CASES)
        return {case[0]: r for case, r in zip(CASES, out)}


def test_the_table_is_large_and_covers_every_command():
    commands = {line.split()[0] for _, line, *_ in CASES if line}
    assert len(CASES) >= 40
    assert commands >= {"generate", "lift", "view", "train", "vlm-report", "bench", "demo", "exercises"}


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_error_line_and_destroys_nothing(case, results):
    name, line, expect, _, _ = case
    r = results[name]
    lines = [x for x in r["stderr"].splitlines() if x.strip()]
    assert r["rc"] == 2, f"{line!r}: exit {r['rc']}\n{r['stderr']}"
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{line!r} stderr:\n{r['stderr']}"
    assert "Traceback" not in r["stderr"] + r["stdout"]
    assert expect in lines[0], f"{line!r}: {lines[0]!r} lacks {expect!r}"
    assert r["after"] == r["before"], f"{line!r} changed or added files: " + \
        str(sorted(set(r["after"].items()) ^ set(r["before"].items())))


# ------------------------------------------------------------------ make lab
@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
@pytest.mark.parametrize("uid", ["0", "1000"])
def test_make_lab_allows_root_and_stays_on_localhost(uid):
    out = subprocess.run(["make", "-n", "lab", f"LAB_UID={uid}"], cwd=REPO, capture_output=True, text=True,
                         timeout=30).stdout
    lab = [x for x in out.splitlines() if "jupyter lab" in x]
    assert len(lab) == 1 and "--ServerApp.ip=127.0.0.1" in lab[0]
    assert ("--allow-root" in lab[0]) == (uid == "0")


# ------------------------------------------------------------------ in-process checks of the helpers
def test_written_files_honour_the_umask(tmp_path):
    from minimotovla.utils import atomic_write_text

    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640


def test_lift_deletes_only_clouds_it_wrote(tmp_path):
    """A dropped episode's name in the output folder is unlinked only if lifting wrote that file."""
    from test_lifting import synthetic_episode

    from minimotovla.datasets.episode import save_episode, write_manifest
    from minimotovla.lifting.cli import lift_dataset
    from minimotovla.lifting.pipeline import LiftConfig

    ep = synthetic_episode(T=6, seed=1)
    ep.mask[:] = False  # nothing detected: dropped
    save_episode(ep, tmp_path / "src" / "ep_00000.npz")
    write_manifest(tmp_path / "src", [{"file": "ep_00000.npz"}])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "ep_00000.npz").write_text("not ours")
    report = lift_dataset(tmp_path / "src", tmp_path / "out", LiftConfig(n_points=8), progress=False)
    assert report["dropped_count"] == 1 and (tmp_path / "out" / "ep_00000.npz").read_text() == "not ours"


def test_a_checkpoint_of_another_preset_names_the_settings_that_differ(tmp_path):
    import torch

    from minimotovla.model import VLM, model_config
    from minimotovla.train.checkpoint import load_checkpoint, load_stage0, save_checkpoint
    from minimotovla.train.stage0_data import build_tokenizer
    from minimotovla.utils import BadInput

    tok = build_tokenizer()
    cfg = model_config("tiny", vocab_size=len(tok))
    path = save_checkpoint(tmp_path / "stage0.pt", 0, VLM(cfg.vlm), cfg, tok)
    with pytest.raises(BadInput, match="settings differ: .*depth: checkpoint 2, expected 4"):
        load_stage0(path, preset="classroom")
    ckpt = torch.load(path, weights_only=True)
    next(iter(ckpt["model"].values())).view(-1)[0] = float("nan")
    torch.save(ckpt, tmp_path / "nan.pt")
    with pytest.raises(BadInput, match="NaN"):
        load_checkpoint(tmp_path / "nan.pt")
