"""The settings of stages 1 and 2 (train/stage1.py, stage2.py: Stage1Settings, Stage2Settings), the
``train`` command line that builds them (train/cli.py) and the frozen preset's boxes; no training."""
import argparse
import inspect
import json
from dataclasses import fields
from pathlib import Path

import pytest

from minimotovla.train import cli
from minimotovla.train import stage1 as s1
from minimotovla.train import stage2 as s2
from minimotovla.train.loop import LoopSettings
from minimotovla.utils import BadInput

ROOT = Path(__file__).resolve().parents[1]
CORE = ["preset", "variant", "seed", "steps", "batch", "lr", "device", "resume", "progress", "root", "settings", "force"]
RUN_CONTROL = {"variant", "seed", "steps", "batch", "lr", "device", "resume", "preset", "stage", "threads",
               "no_progress", "procs", "force"}                        # train --stage 1/2 flags that are no setting of the run


def _parser():
    p = argparse.ArgumentParser(prog="train")
    cli.add_arguments(p)
    return p


def _help_sections(text: str) -> dict:
    """``train --help`` cut at its group titles: title -> the options that start a line under it."""
    sections, title = {}, None
    for line in text.splitlines():
        if line and not line.startswith(" ") and line.endswith(":"):
            title = line[:-1]
            sections[title] = []
        elif title and line.startswith("  -"):
            sections[title] += [o.split()[0] for o in line.strip().split(", ") if o.startswith("-")]
    return sections


def test_train_help_shows_the_method_first_and_every_flag_in_exactly_one_group(capsys):
    from minimotovla.__main__ import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--help"])
    assert e.value.code == 0
    sections = _help_sections(capsys.readouterr().out)
    assert [t for t in sections if t in cli.GROUPS] == list(cli.GROUPS)
    flags = [o for a in _parser()._actions for o in a.option_strings if o.startswith("--") and o != "--help"]
    assert len(flags) == len(set(flags)) >= 29
    for flag in flags:
        where = [t for t, opts in sections.items() if flag in opts]
        assert where and len(where) == 1 and where[0] in cli.GROUPS, (flag, where)
    assert {"--stage", "--variant", "--steps", "--batch", "--lr", "--seed"} <= set(sections["the method"])
    assert {"--boxes", "--freeze-vlm", "--cache-copies", "--head"} <= set(sections["extensions and research knobs"])


@pytest.mark.parametrize("train", [s1.train_stage1, s2.train_stage2])
def test_the_training_functions_take_the_core_arguments_and_one_settings_object(train):
    params = inspect.signature(train).parameters
    assert list(params)[:-1] == CORE and params["settings"].default is None
    assert list(params.values())[-1].kind is inspect.Parameter.VAR_KEYWORD        # fields of the settings, by name


@pytest.mark.parametrize("stage", [1, 2])
def test_every_training_flag_is_a_core_argument_or_a_settings_field(stage):
    """A knob of stage 1 or 2 is a field of its settings dataclass (or of its loop, or the augmentation's
    shift), never a loose argument; the command line sets each one."""
    settings = s1.Stage1Settings if stage == 1 else s2.Stage2Settings
    names = {f.name for f in fields(settings)} | {f.name for f in fields(LoopSettings)} | {"shift"}
    refused = set(cli.STAGE0_ONLY) | {"aux_weight", "ref_weight", "pack", "loc_init", "loc_sigma", "eval_split"}
    if stage == 1:
        refused |= {"freeze_vision", "shift", "boxes", "box_labels", "head", "labeled_fraction"}
    for action in _parser()._actions:
        if action.dest in ("help",) or action.dest in refused or action.dest in RUN_CONTROL:
            continue
        assert action.dest in names, f"--{action.dest} is no field of {settings.__name__}"


def test_settings_come_from_the_preset_with_overrides_and_bad_ones_are_refused():
    st = s2.stage2_settings("classroom", shift=0, freeze_vlm=True, cache_copies=2, steps=7, decay="cosine")
    assert (st.augment.shift, st.freeze_vlm, st.cache_copies, st.loop.steps, st.loop.decay) == (0, True, 2, 7, "cosine")
    assert st.loop.batch == s2.STAGE2["classroom"].loop.batch and st.augment.jitter == s2.STAGE2["classroom"].augment.jitter
    assert s2.stage2_settings("classroom", boxes=None) == s2.STAGE2["classroom"]            # None keeps the field
    with pytest.raises(TypeError, match="no setting"):
        s2.stage2_settings("classroom", boxs=True)
    for bad, needle in ((dict(box_labels="oracle"), "box_labels must be one of"), (dict(head="conv"), "head must be"),
                        (dict(keep="last"), "keep must be"), (dict(labeled_fraction=0.0), "labeled_fraction"),
                        (dict(cache_copies=2, freeze_vlm=False), "needs freeze_vlm")):
        with pytest.raises(BadInput, match=needle):
            s2.stage2_settings("classroom", **bad)
    with pytest.raises(BadInput, match="needs freeze_vlm"):
        s1.stage1_settings("classroom", cache_copies=2, freeze_vlm=False)
    # a VLM that trains: no cache and float32 unless asked (the classroom stage 1 caches h and runs bf16)
    assert (s1.STAGE1["classroom"].cache_copies, s1.STAGE1["classroom"].loop.precision) == (2, "bf16")
    st = s1.stage1_settings("classroom", freeze_vlm=False)
    assert (st.freeze_vlm, st.cache_copies, st.loop.precision) == (False, 0, "fp32")
    assert s2.stage2_settings("frozen", freeze_vlm=False, precision="bf16").loop.precision == "bf16"


def test_stage1_freezes_the_vlm_by_default_everywhere_but_separation():
    default = inspect.signature(s1.freeze_for_stage1).parameters["freeze_vlm"].default
    assert default is True and all(st.freeze_vlm is True for st in s1.STAGE1.values())
    assert s1.stage1_settings("classroom", "motovla-rh").freeze_vlm is True
    assert s1.stage1_settings("classroom", "separate").freeze_vlm is False           # its VLM carries stage 1
    assert s1.stage1_settings("classroom", "separate", freeze_vlm=True).freeze_vlm is True


def test_the_cli_builds_the_settings_the_python_api_builds(monkeypatch, tmp_path):
    """``train --stage N`` hands the training function exactly the settings object the API's defaults
    with the same overrides give (so the two paths train the same run)."""
    seen = {}

    def fake(*args, **kw):
        seen.update(args=args, kw=kw)
        raise _Stop

    monkeypatch.setenv("MINIMOTOVLA_HOME", str(tmp_path))
    monkeypatch.setattr(s1, "train_stage1", fake)
    monkeypatch.setattr(s2, "train_stage2", fake)
    line = ["--stage", "2", "--variant", "pi0", "--preset", "tiny", "--boxes", "--box-labels", "detector",
            "--freeze-vlm", "--cache-copies", "2", "--shift", "0", "--head", "mlp", "--labeled-fraction", "0.5",
            "--decay", "cosine", "--steps", "3", "--seed", "4"]
    with pytest.raises(_Stop):
        cli._main_stage12(_checked(line))
    assert seen["args"][:4] == ("tiny", "pi0", 4, 3) and seen["kw"]["settings"] == s2.stage2_settings(
        "tiny", boxes=True, box_labels="detector", freeze_vlm=True, cache_copies=2, shift=0, head="mlp",
        labeled_fraction=0.5, decay="cosine")
    with pytest.raises(_Stop):
        cli._main_stage12(_checked(["--stage", "1", "--variant", "separate", "--preset", "tiny", "--weights", "1,3"]))
    assert seen["kw"]["settings"] == s1.stage1_settings("tiny", "separate", weights=[1.0, 3.0])
    assert seen["kw"]["settings"].freeze_vlm is False


class _Stop(Exception):
    pass


def _checked(line):
    args = _parser().parse_args(line)
    cli.check_args(args)
    return args


def test_the_frozen_preset_sets_everything_the_headline_result_needs(tmp_path, monkeypatch):
    """``experiment --preset frozen`` trains stage 2 with boxes and writes the committed run folders and
    config; ``--no-boxes`` trains the run without them, in its own files."""
    from minimotovla.evaluate import experiment as ex
    from minimotovla.evaluate.experiment_report import run_tag

    st = s2.stage2_settings("frozen")
    assert st.boxes and st.freeze_vlm and st.cache_copies > 0 and st.keep == "final"
    assert not any(s2.stage2_settings(p).boxes for p in ("tiny", "long"))
    for p in ("smoke", "classroom"):                  # what a student trains: the frozen preset's recipe, 50 demos
        st = s2.stage2_settings(p)
        assert st.boxes and st.freeze_vlm and st.cache_copies > 0 and st.keep == "final" and st.loop.decay == "cosine"
    cfg = ex.experiment_config("frozen")
    committed = ROOT / "results" / "experiment" / "frozen150_boxes"
    assert cfg.boxes is json.loads((committed / "results.json").read_text())["config"]["boxes"] is True
    for fraction in (1.0, 0.5):                      # the folder names run_variant gives, as committed
        name = "seed0" + ("" if fraction >= 1 else f"_labeled{fraction:g}") + run_tag(cfg)
        assert (committed / "runs" / "pi0" / name / "summary.json").exists(), name
    assert run_tag(ex.experiment_config("frozen", boxes=False)) == "" and run_tag(ex.experiment_config("long")) == ""
    assert run_tag(ex.experiment_config("classroom")) == "_boxes"
    parser = argparse.ArgumentParser()
    ex.add_arguments(parser)
    assert parser.parse_args(["--no-boxes"]).boxes is False and parser.parse_args([]).boxes is None
    trained = []
    monkeypatch.setattr(s2, "train_stage2", lambda *a, settings, **k: trained.append(settings))
    for boxes, file in ((False, "stage2.pt"), (True, "stage2_boxes.pt"), (None, "stage2_boxes.pt")):
        assert ex.ensure_stage(2, "frozen", "pi0", 0, tmp_path, False, steps=1, boxes=boxes).name == file
        assert trained[-1] == s2.stage2_settings("frozen", boxes=boxes) and trained[-1].boxes is (boxes is not False)


def test_transfer_runs_start_from_the_stage1_that_reads_the_instruction(tmp_path, monkeypatch):
    """At the transfer preset stage 1 draws half its batch at motion onset and reads the way to the boxes
    (results/instruction/); stage 2 starts from that run, the experiment trains and finds both in the same
    folder, pi0 (B) (no stage 1) keeps its own, and a run without boxes reads none in either stage."""
    from minimotovla.evaluate import experiment as ex
    from minimotovla.train import stage1 as s1
    from minimotovla.train import stage2 as s2
    from minimotovla.train.runs import run_dir
    from minimotovla.train.variants import get_variant, with_videos

    assert with_videos(get_variant("pi0"), (1.0,), 1.5, 0.5, True) == get_variant("pi0")
    st1 = s1.stage1_settings("transfer")
    assert st1.onset_share == 0.5 and st1.stage1_boxes is True
    assert s1.stage1_settings("classroom").stage1_boxes is None
    assert s2.stage2_settings("transfer", boxes=False).stage1_boxes is False
    with pytest.raises(BadInput, match="needs boxes"):
        s2.stage2_settings("transfer", boxes=False, stage1_boxes=True)
    trained = []
    for mod, name in ((s1, "train_stage1"), (s2, "train_stage2")):
        monkeypatch.setattr(mod, name, lambda *a, settings, **k: trained.append(settings))
    for variant in ("motovla-rh", "motovla-rh-lto", "motovla-r"):
        folder = run_dir("transfer", f"{variant}_onset0.5_s1boxes", 0, tmp_path)
        assert ex.ensure_stage(1, "transfer", variant, 0, tmp_path, False) == folder / "stage1.pt"
        assert trained[-1] == st1
        assert ex.ensure_stage(2, "transfer", variant, 0, tmp_path, False) == folder / "stage2_boxes.pt"
        plain = run_dir("transfer", f"{variant}_onset0.5", 0, tmp_path)
        assert ex.ensure_stage(1, "transfer", variant, 0, tmp_path, False, boxes=False) == plain / "stage1.pt"
        assert trained[-1].stage1_boxes is False and trained[-1].onset_share == 0.5
        assert ex.ensure_stage(2, "transfer", variant, 0, tmp_path, False, boxes=False) == plain / "stage2.pt"
        assert not trained[-1].boxes and trained[-1].stage1_boxes is False
    assert ex.ensure_stage(2, "transfer", "pi0", 0, tmp_path, False, 0.5) == \
        run_dir("transfer", "pi0", 0, tmp_path) / "stage2_labeled0.5_boxes.pt"
    assert s1.stage1_file("classroom", "motovla-rh", 0, root=tmp_path) == s1.stage1_path("classroom", "motovla-rh", 0,
                                                                                          tmp_path)


def test_data_efficiency_steps_scale_with_the_demos():
    """``scale_steps``: a run on a fraction of the demos trains the full run's steps times it (the same passes),
    never fewer than the warm-up; off, every size trains the full run's."""
    from dataclasses import replace

    from minimotovla.evaluate import experiment as ex

    cfg = replace(ex.experiment_config("transfer"), scale_steps=True)
    full = s2.stage2_settings("transfer").loop.steps
    assert ex.stage2_steps(cfg, "transfer", 1.0) is None and ex.stage2_steps(cfg, "transfer", 0.25) == full // 4
    assert ex.stage2_steps(replace(cfg, steps2=40), "transfer", 0.25) == s2.stage2_settings("transfer").loop.warmup
    assert ex.stage2_steps(replace(cfg, scale_steps=False), "transfer", 0.25) is None
