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


def _a_dataset(folder: str):
    """A prep step: ``folder`` holds a generated dataset (a manifest, no lift report)."""
    def prep(root: Path):
        (root / folder).mkdir(parents=True)
        (root / folder / "manifest.json").write_text('{"episodes": [], "config": {}}')
    return prep


def _link_out(link: str, target: str):
    """A prep step: the symlink ``link`` (parents created) to ``target``, both relative to the scratch folder."""
    def prep(root: Path):
        (root / link).parent.mkdir(parents=True, exist_ok=True)
        (root / target).mkdir(parents=True, exist_ok=True)
        (root / link).symlink_to(root / target, target_is_directory=True)
    return prep


def _loop(root: Path):
    (root / "loop_a").symlink_to(root / "loop_b")
    (root / "loop_b").symlink_to(root / "loop_a")


LONG_NAME = "x" * 300          # longer than a file name may be (255 bytes)
LONG_VALUE = "red_cube," * 12_000  # a 100 KB value: its error line is cut


def _meta(field: str, value):
    """A prep step: ds/ep_00000.npz with its metadata field ``field`` set to ``value``."""
    def prep(root: Path):
        src = root / "ds" / "ep_00000.npz"
        with np.load(src, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data["meta_json"]))
        meta[field] = value
        data["meta_json"] = np.array(json.dumps(meta))
        with open(src, "wb") as fh:
            np.savez_compressed(fh, **data)
    return prep


def _member(src: Path, name: str) -> tuple[int, int]:
    """(offset of the data, compressed size) of zip member ``name`` of ``src``."""
    import struct
    import zipfile

    with zipfile.ZipFile(src) as zf:
        info = zf.getinfo(name)
    head = src.read_bytes()[info.header_offset:info.header_offset + 30]
    n_name, n_extra = struct.unpack("<HH", head[26:30])
    return info.header_offset + 30 + n_name + n_extra, info.compress_size


def _deflate_damage(root: Path):
    """ds/ep_00000.npz with bytes inside the deflate stream of its images inverted (not only the checksum)."""
    src = root / "ds" / "ep_00000.npz"
    start, size = _member(src, "rgb.npy")
    raw = bytearray(src.read_bytes())
    for i in range(start + size // 4, start + size // 2):
        raw[i] ^= 0xFF
    src.write_bytes(bytes(raw))


def _declared(shape, zip_says_too: bool):
    """ds/ep_00000.npz whose depth member's .npy header declares ``shape`` (uint8) over a few real bytes; with
    ``zip_says_too`` the zip's own size fields declare it as well (a decompression bomb's header)."""
    import io
    import math
    import struct
    import zipfile

    def prep(root: Path):
        src = root / "ds" / "ep_00000.npz"
        with zipfile.ZipFile(src) as zf:
            members = {i.filename: zf.read(i) for i in zf.infolist()}
        head = io.BytesIO()
        np.lib.format.write_array_header_1_0(head, {"descr": "|u1", "fortran_order": False, "shape": shape})
        members["depth.npy"] = head.getvalue() + bytes(64)
        with zipfile.ZipFile(src, "w", zipfile.ZIP_STORED) as zf:
            for name, data in members.items():
                zf.writestr(name, data)
        if zip_says_too:                        # the local header's and the central directory's size fields
            declared = len(head.getvalue()) + math.prod(shape)
            raw = bytearray(src.read_bytes())
            with zipfile.ZipFile(src) as zf:
                local = zf.getinfo("depth.npy").header_offset
            raw[local + 22:local + 26] = struct.pack("<I", declared)
            central = raw.rfind(b"PK\x01\x02" + raw[local + 4:local + 6])
            while raw[central + 46:central + 55] != b"depth.npy":
                central = raw.rfind(b"PK\x01\x02", 0, central)
            raw[central + 24:central + 28] = struct.pack("<I", declared)
            src.write_bytes(bytes(raw))
    return prep


def _checkpoint(change):
    """A prep step: ck/bad.pt, the trained run ck/good.pt with ``change(ckpt)`` applied."""
    def prep(root: Path):
        import torch

        ckpt = torch.load(root / "ck" / "good.pt", weights_only=True)
        change(ckpt)
        torch.save(ckpt, root / "ck" / "bad.pt")
    return prep


def _set(*path_and_value):
    """``change(ckpt)`` setting ``ckpt[k1][k2]... = value``."""
    *keys, value = path_and_value

    def change(ckpt):
        d = ckpt
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


def _nan_in_best(ckpt):
    name = next(k for k, t in ckpt["best"].items() if t.is_floating_point())
    ckpt["best"][name] = ckpt["best"][name].clone().fill_(float("nan"))


def _without_red(ckpt):
    ckpt["tokenizer"]["vocab"] = ["rouge" if w == "red" else w for w in ckpt["tokenizer"]["vocab"]]


EVAL = "evaluate ck/bad.pt --episodes 1 --tasks red_cube_on_plate --out ev"


def _both(*steps):
    def prep(root: Path):
        for step in steps:
            step(root)
    return prep


def _human_ds(root: Path):
    """o2/: a dataset of one human episode (no q, no actions)."""
    from test_lifting import synthetic_episode

    from minimotovla.datasets.episode import save_episode, write_manifest

    ep = synthetic_episode(T=6, seed=2)
    ep.q, ep.actions = None, None
    save_episode(ep, root / "o2" / "ep_00000.npz")
    write_manifest(root / "o2", [{"file": "ep_00000.npz", "T": ep.T}])


# ------------------------------------------------------------------ the table
# (id, command line, what the error line must contain, prep step or None, extra environment)
CASES = [
    # lift: names read from a manifest are never trusted
    ("ship-without-the-run", "ship --variant pi0 --out new.pt", "not found: train it first", None, {}),
    ("ship-onto-a-file", "ship --variant pi0 --out keep.txt", "exists; --force", None, {}),
    ("ship-unknown-variant", "ship --variant grid", "invalid choice", None, {}),
    ("ship-zero-workers", "ship --variant pi0 --out new.pt --workers 0", "--workers must be", None, {}),
    ("export-into-a-non-empty-folder", "export --format lerobot ds o", "is not empty", None, {}),
    ("export-unknown-dataset", "export --format lerobot nope out", "neither a dataset name", None, {}),
    ("export-out-inside-the-dataset", "export --format lerobot ds ds/x", "same folder or nested", None, {}),
    ("export-zero-episodes", "export --format lerobot ds out --episodes 0", "--episodes must be", None, {}),
    ("export-unknown-format", "export --format parquet ds out", "invalid choice", None, {}),
    ("export-actions-required", "export --format lerobot o2 out --require-actions", "no actions", _human_ds, {}),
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
    # outputs never replace data: not an input (even with --force), not another kind of the project's data
    ("vlm-report-json-onto-its-input-force",
     "vlm-report home/checkpoints/tiny/stage0.pt --json home/checkpoints/tiny/stage0.pt --force",
     "is an input of this command", None, {}),
    ("offline-json-onto-its-input", "offline home/checkpoints/tiny/stage0.pt --json home/checkpoints/tiny/stage0.pt",
     "is an input of this command", None, {}),
    ("offline-json-onto-a-checkpoint", "offline home/checkpoints/tiny/stage0.pt --json ck.pt",
     "is a checkpoint of the project", lambda root: (root / "ck.pt").write_bytes(b"another checkpoint"), {}),
    ("view-export-onto-its-input", "view ds/ep_00000.npz --export ds/ep_00000.npz", "is an input of this command",
     None, {}),
    ("view-export-onto-a-manifest", "view ds --export ds/manifest.json --force", "is an input of this command",
     None, {}),
    ("lift-out-into-a-dataset", "lift --src ds --out human", "holds an episode dataset", _a_dataset("human"), {}),
    ("lift-out-into-checkpoints", "lift --src ds --out home/checkpoints/tiny", "holds checkpoints", None, {}),
    ("lift-out-into-notebooks", "lift --src ds --out nb", "holds notebooks", None, {}),
    ("demo-out-into-notebooks", "demo --out nb", "holds notebooks", None, {}),
    ("demo-out-into-a-dataset", "demo --out ds", "holds an episode dataset", None, {}),
    ("experiment-out-symlink-out", "experiment --preset tiny --out xp", "leads outside it",
     _link_out("xp/runs/pi0", "elsewhere"), {}),
    # paths the filesystem refuses
    ("lift-out-name-too-long", f"lift --src ds --out {LONG_NAME}", "File name too long", None, {}),
    ("lift-out-symlink-loop", "lift --src ds --out loop_a/out", "leads nowhere", _loop, {}),
    ("generate-out-name-too-long", f"generate --out {LONG_NAME}", "File name too long", None, {}),
    ("generate-out-symlink-loop", "generate --out loop_a", "leads nowhere", _loop, {}),
    ("train-home-name-too-long", "train --stage 0", "File name too long", None, {"MINIMOTOVLA_HOME": LONG_NAME}),
    ("train-home-symlink-loop", "train --stage 0", "leads nowhere", _loop, {"MINIMOTOVLA_HOME": "loop_a"}),
    ("evaluate-out-name-too-long", f"evaluate expert --episodes 1 --out {LONG_NAME}", "File name too long", None, {}),
    ("evaluate-out-symlink-loop", "evaluate expert --episodes 1 --out loop_a", "leads nowhere", _loop, {}),
    ("exercises-out-symlink-loop", "exercises --notebooks nb --out loop_a", "leads nowhere", _loop, {}),
    # smaller ones
    ("experiment-variants-empty", "experiment --preset tiny --variants ,", "--variants names no value", None, {}),
    ("experiment-seeds-empty", "experiment --preset tiny --seeds ,", "--seeds names no value", None, {}),
    ("train-weights-overflow", "train --stage 1 --variant motovla-rh --weights 1e308,1e308", "--weights needs 2 numbers",
     None, {}),
    ("view-host-multicast", "view ds --host 224.0.0.1", "unicast", None, {}),
    ("view-host-broadcast", "view ds --host 255.255.255.255", "unicast", None, {}),
    ("error-line-of-a-long-value", f"generate --datasets {LONG_VALUE}", "characters cut", None, {}),
    # every file read is checked against a schema: episode metadata
    ("view-instruction-not-a-string", "view ds/ep_00000.npz --export out.html",
     "field 'instruction' must be a non-empty string, got 5", _meta("instruction", 5), {}),
    ("view-success-a-string", "view ds/ep_00000.npz --export out.html", "field 'success' must be true or false",
     _meta("success", "yes"), {}),
    ("view-fps-a-string", "view ds/ep_00000.npz --export out.html", "field 'fps' must be a finite number",
     _meta("fps", "fast"), {}),
    # compressed arrays: damage inside the deflate stream, sizes declared before anything is decompressed
    ("view-deflate-damage", "view ds/ep_00000.npz --export out.html", "corrupt or truncated", _deflate_damage, {}),
    ("view-member-declares-12-GB", "view ds/ep_00000.npz --export out.html", "but the zip declares",
     _declared((12, 1000, 1000_000), False), {}),
    ("view-member-a-3.9-GB-bomb", "view ds/ep_00000.npz --export out.html", "above the memory budget",
     _declared((3900, 1000, 1000), True), {"MINIMOTOVLA_MEMORY_GB": "1"}),
    # JSON files: nesting too deep to parse
    ("lift-manifest-nested-too-deeply", "lift --src ds --out out", "nested too deeply",
     _manifest("[" * 100_000 + "]" * 100_000), {}),
    # checkpoints that load under weights_only but hold the wrong structures
    ("evaluate-checkpoint-data-a-list", EVAL, "field 'data' must be a JSON object", _checkpoint(_set("data", [1, 2])), {}),
    ("offline-checkpoint-stats-wrong", "offline ck/bad.pt", "stats lacks the field 'actions'",
     _checkpoint(_set("stats", {"q": "nope"})), {}),
    ("evaluate-checkpoint-settings-a-list", EVAL, "field 'settings' must be a JSON object",
     _checkpoint(_set("settings", [1])), {}),
    ("evaluate-checkpoint-width-1e7", EVAL, "field 'width' must be an integer in 1..1,048,576",
     _checkpoint(_set("config", "predictor", "width", 10**7)), {}),
    ("evaluate-checkpoint-width-5e5", EVAL, "above the memory budget",          # built on the meta device only
     _checkpoint(_set("config", "predictor", "width", 500_000)), {}),
    ("evaluate-checkpoint-nan-in-best", EVAL, "hold NaN or inf", _checkpoint(_nan_in_best), {}),
    ("evaluate-checkpoint-vocabulary-without-the-task", EVAL, "cannot read task red_cube_on_plate",
     _checkpoint(_without_red), {}),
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


def _trained_run(tiny_datasets, folder: Path) -> Path:
    """``folder/good.pt``: a real stage-2 run of the tiny preset (2 steps), the model of the checkpoint rows."""
    import torch

    from minimotovla.train.stage0 import train_stage0
    from minimotovla.train.stage2 import train_stage2

    home = folder.parent / "run_home"
    shutil.copytree(Path(tiny_datasets), home / "datasets" / "tiny")
    torch.set_num_threads(1)
    train_stage0("tiny", root=home, progress=False, evaluate=False)
    path = train_stage2("tiny", "pi0", root=home, steps=2, progress=False)["path"]
    folder.mkdir()
    shutil.copy(path, folder / "good.pt")
    shutil.rmtree(home)
    return folder / "good.pt"


@pytest.fixture(scope="module")
def results(tmp_path_factory, tiny_datasets):
    template = _template(tmp_path_factory.mktemp("bad_input_template"))
    _trained_run(tiny_datasets, template / "ck")
    scratch = tmp_path_factory.mktemp("bad_input")
    with ThreadPoolExecutor(2) as pool:
        out = pool.map(lambda c: _run(c, template, scratch), CASES)
        return {case[0]: r for case, r in zip(CASES, out)}


def test_the_table_is_large_and_covers_every_command():
    commands = {line.split()[0] for _, line, *_ in CASES if line}
    assert len(CASES) >= 40
    assert commands >= {"generate", "lift", "view", "train", "vlm-report", "bench", "demo", "exercises", "export"}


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


def test_an_error_line_is_short_whatever_the_value(results):
    assert len(results["error-line-of-a-long-value"]["stderr"]) < 1000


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


# lift drops a damaged episode of a dataset, with the reason in its report: training never reads it
LIFT_DROPS = [("instruction-not-a-string", _meta("instruction", 5), "field 'instruction' must be a non-empty string"),
              ("extra-a-list", _meta("extra", []), "field 'extra' must be a JSON object"),
              ("deflate-damage", _deflate_damage, "corrupt or truncated"),
              ("member-declares-12-GB", _declared((12, 1000, 1000_000), False), "but the zip declares"),
              ("member-a-3.9-GB-bomb", _declared((3900, 1000, 1000), True), "above the memory budget")]


@pytest.mark.parametrize("prep,expect", [c[1:] for c in LIFT_DROPS], ids=[c[0] for c in LIFT_DROPS])
def test_lift_drops_a_damaged_episode_and_says_why(prep, expect, tmp_path, monkeypatch):
    from test_lifting import synthetic_episode

    from minimotovla.datasets.episode import read_manifest, save_episode, write_manifest
    from minimotovla.lifting.cli import lift_dataset
    from minimotovla.lifting.pipeline import LiftConfig

    save_episode(synthetic_episode(T=6, seed=1), tmp_path / "ds" / "ep_00000.npz")
    write_manifest(tmp_path / "ds", [{"file": "ep_00000.npz"}])
    prep(tmp_path)
    monkeypatch.setenv("MINIMOTOVLA_MEMORY_GB", "1")
    report = lift_dataset(tmp_path / "ds", tmp_path / "out", LiftConfig(n_points=8), progress=False)
    assert report["dropped_count"] == 1 and expect in report["dropped"][0]["reason"], report["dropped"]
    assert read_manifest(tmp_path / "out") == [] and not (tmp_path / "out" / "ep_00000.npz").exists()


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


def test_a_run_summary_of_the_wrong_structure_or_leading_out_is_refused(tmp_path, monkeypatch):
    """The experiment's report reads every run's summary.json through a schema (experiment_report.read_summary)."""
    from minimotovla.evaluate.experiment_report import _load_runs
    from minimotovla.utils import BadInput

    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path / "home"))
    f = tmp_path / "xp" / "runs" / "pi0" / "seed0" / "summary.json"
    f.parent.mkdir(parents=True)
    for text, expect in (("[1, 2]", "holds a JSON array, expected a JSON object"),
                         ('{"tasks": {}}', "lacks the field 'means'"),
                         ('{"tasks": {"a": {"success": "high"}}, "means": {}}', "tasks.a: field 'success' must be"),
                         ('{"tasks": {}, "means": {}, "checkpoint": "/etc/passwd"}', "'checkpoint' /etc/passwd is not"),
                         ('{"tasks": {}, "means": {}, "checkpoint": "../../../x.pt"}', "without '..'"),
                         ("[" * 100_000 + "]" * 100_000, "nested too deeply")):
        f.write_text(text)
        with pytest.raises(BadInput, match=expect):
            _load_runs(tmp_path / "xp")
    f.write_text('{"tasks": {"a": {"success": 0.5, "se": 0.1, "n": 4}}, "means": {}, "checkpoint": "checkpoints/x.pt"}')
    assert _load_runs(tmp_path / "xp")["pi0"]["main"][0]["tasks"]["a"]["n"] == 4


def test_exercises_onto_a_read_only_mount_is_one_error_line(tmp_path):
    """A read-only file system (where root's permissions do not help): mounted here when the machine lets us."""
    mount = tmp_path / "ro"
    mount.mkdir()
    if not AS_ROOT or shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(mount)], capture_output=True).returncode != 0:
        pytest.skip("no read-only mount can be made here (needs root and mount)")
    try:
        proc = subprocess.run([sys.executable, "-m", "minimotovla", "exercises", "--out", str(mount / "student")],
                              capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "is not writable (read-only" in lines[0], proc.stderr
