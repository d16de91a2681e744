"""The smoke switch and the presets (minimotovla/presets.py)."""
import pytest

from minimotovla import presets
from minimotovla.presets import PRESET_ENV, PRESETS, SMOKE_ENV, check_preset, current_preset, is_smoke, pick

TABLE = {"tiny": 1, "smoke": 10, "classroom": 100}


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    """Every test starts with neither variable set (the suite itself runs under MINIMOTOVLA_SMOKE=1)."""
    monkeypatch.delenv(SMOKE_ENV, raising=False)
    monkeypatch.delenv(PRESET_ENV, raising=False)


def _preset_tables():
    """Every module-level table of the package keyed by run presets (a dict literal with a "tiny" key):
    (module, name), found in the source, so a table added to the package is checked without being listed here."""
    import ast
    from pathlib import Path

    pkg = Path(presets.__file__).parent
    for path in sorted(pkg.rglob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict) and any(
                    isinstance(k, ast.Constant) and k.value == "tiny" for k in node.value.keys):
                module = ".".join(path.relative_to(pkg.parent).with_suffix("").parts).removesuffix(".__init__")
                yield module, node.targets[0].id


MODEL_TABLES = {("minimotovla.model.config", "MODEL_PRESETS"), ("minimotovla.model.config", "RUN_TO_MODEL")}


def test_every_preset_resolves_in_every_preset_table_of_the_package():
    """A run preset without a row falls back to its BASE's (pick); every run preset has a model (RUN_TO_MODEL)."""
    import importlib

    from minimotovla.model.config import MODEL_PRESETS, RUN_TO_MODEL, model_config

    tables = sorted(set(_preset_tables()))
    assert {("minimotovla.train.stage1", "STAGE1"), ("minimotovla.train.stage2", "STAGE2"),
            ("minimotovla.sim.generate", "PRESETS"), ("minimotovla.evaluate.experiment", "EXPERIMENT")} <= set(tables)
    for module, name in tables:
        if (module, name) in MODEL_TABLES:
            continue
        table = getattr(importlib.import_module(module), name)
        for preset in PRESETS:
            row = pick(table, preset)
            assert row is table[preset if preset in table else presets.BASE[preset]], (module, name, preset)
    assert set(RUN_TO_MODEL) == set(PRESETS) and set(RUN_TO_MODEL.values()) <= set(MODEL_PRESETS)
    for preset in PRESETS:
        assert model_config(preset) == model_config(RUN_TO_MODEL[preset])
    assert set(presets.BASE) <= set(PRESETS) and set(presets.BASE.values()) <= set(PRESETS) - set(presets.BASE)
    assert (SMOKE_ENV, PRESET_ENV) == ("MINIMOTOVLA_SMOKE", "MINIMOTOVLA_PRESET")  # named in README and Makefile


@pytest.mark.parametrize("value, expected", [
    ("1", True), ("true", True), ("TRUE", True), ("yes", True), ("on", True), (" 1 ", True),
    ("0", False), ("", False), ("false", False), ("no", False), ("off", False), ("2", False),
])
def test_is_smoke_values(monkeypatch, value, expected):
    monkeypatch.setenv(SMOKE_ENV, value)
    assert is_smoke() is expected


def test_is_smoke_is_off_when_unset():
    assert is_smoke() is False


def test_current_preset_follows_the_smoke_switch(monkeypatch):
    assert current_preset() == "classroom"
    monkeypatch.setenv(SMOKE_ENV, "1")
    assert current_preset() == "smoke"
    monkeypatch.setenv(SMOKE_ENV, "0")
    assert current_preset() == "classroom"


@pytest.mark.parametrize("smoke", ["1", "0", None])
@pytest.mark.parametrize("name", PRESETS)
def test_an_explicit_preset_overrides_the_smoke_switch(monkeypatch, name, smoke):
    if smoke is not None:
        monkeypatch.setenv(SMOKE_ENV, smoke)
    monkeypatch.setenv(PRESET_ENV, f" {name} ")
    assert current_preset() == name


def test_a_blank_explicit_preset_is_ignored(monkeypatch):
    monkeypatch.setenv(PRESET_ENV, "  ")
    monkeypatch.setenv(SMOKE_ENV, "1")
    assert current_preset() == "smoke"


def test_an_unknown_explicit_preset_is_a_clear_error(monkeypatch):
    monkeypatch.setenv(PRESET_ENV, "huge")
    with pytest.raises(ValueError, match=r"^unknown preset 'huge'; expected one of tiny, smoke, classroom, long, "
                                         r"frozen, transfer$"):
        current_preset()


@pytest.mark.parametrize("name", PRESETS)
def test_check_preset_returns_a_known_name(name):
    assert check_preset(name) == name


@pytest.mark.parametrize("bad", ["Tiny", "paper", "", "smoke "])
def test_check_preset_error_message(bad):
    with pytest.raises(ValueError) as info:
        check_preset(bad)
    assert str(info.value) == f"unknown preset {bad!r}; expected one of tiny, smoke, classroom, long, frozen, transfer"


def test_pick_uses_the_given_or_the_current_preset(monkeypatch):
    assert pick(TABLE, "tiny") == 1
    assert pick(TABLE) == 100
    monkeypatch.setenv(SMOKE_ENV, "1")
    assert pick(TABLE) == 10
    assert pick(TABLE, "classroom") == 100


def test_pick_with_a_missing_preset(monkeypatch):
    with pytest.raises(ValueError, match=r"^preset 'smoke' not defined here; available: tiny, classroom$"):
        pick({"tiny": 1, "classroom": 100}, "smoke")
    monkeypatch.setenv(SMOKE_ENV, "1")
    with pytest.raises(ValueError, match=r"^preset 'smoke' not defined here; available: tiny$"):
        pick({"tiny": 1})


@pytest.mark.parametrize("name", ["long", "frozen"])
def test_long_and_frozen_use_their_own_row_or_the_classroom_one_and_the_classroom_data(tmp_path, name):
    from minimotovla.lifting.cli import lifted_dir
    from minimotovla.lifting.config import preset_config
    from minimotovla.model import model_config
    from minimotovla.sim.generate import dataset_dir
    from minimotovla.train.checkpoint import checkpoint_path, shipped_stage0_path
    from minimotovla.train.runs import run_dir
    from minimotovla.train.stage1 import stage1_path
    from minimotovla.train.stage2 import stage2_settings

    assert pick(TABLE, name) == 100 and pick({**TABLE, name: 7}, name) == 7
    assert presets.data_preset(name) == "classroom" and presets.data_preset("smoke") == "smoke"
    assert dataset_dir(name, tmp_path) == tmp_path / "datasets" / "classroom"
    assert lifted_dir(name, "human", preset_config(name), tmp_path) == lifted_dir(
        "classroom", "human", preset_config("classroom"), tmp_path)
    assert preset_config(name).n_queries == preset_config("classroom").n_queries == 4
    assert checkpoint_path(name, 0, tmp_path) == checkpoint_path("classroom", 0, tmp_path)
    assert shipped_stage0_path(name) == shipped_stage0_path("classroom")
    assert model_config(name) == model_config("classroom")
    assert stage1_path(name, "motovla-rh", 0, tmp_path) == run_dir("classroom", "motovla-rh", 0, tmp_path) / "stage1.pt"
    assert run_dir(name, "pi0", 0, tmp_path) != run_dir("classroom", "pi0", 0, tmp_path)   # its stage 2 is its own
    assert stage2_settings(name).loop.steps > stage2_settings("classroom").loop.steps
    from minimotovla.sim.generate import LABELED, labeled_dir

    own = {"long": "labeled", "frozen": f"labeled_{LABELED.get('frozen')}"}[name]     # frozen: its own labeled set
    assert labeled_dir(name, tmp_path) == tmp_path / "datasets" / "classroom" / own
    assert labeled_dir("classroom", tmp_path) == tmp_path / "datasets" / "classroom" / "labeled"


def test_the_frozen_preset_trains_the_predictor_alone_from_a_cache_with_boxes_and_keeps_the_last_weights():
    from minimotovla.train.stage2 import stage2_settings

    st = stage2_settings("frozen")
    assert st.freeze_vlm and st.cache_copies > 0 and st.keep == "final" and st.boxes
    assert st.loop.steps * st.loop.batch == 16 * stage2_settings("long").loop.steps * stage2_settings("long").loop.batch


def test_pick_with_an_unknown_preset():
    with pytest.raises(ValueError, match="unknown preset 'paper'"):
        pick({**TABLE, "paper": 1000}, "paper")


def test_the_package_exports_the_same_functions():
    import minimotovla

    assert minimotovla.current_preset is presets.current_preset and minimotovla.is_smoke is presets.is_smoke


def test_the_transfer_preset_reads_four_times_the_labeled_demos_in_videos_from_folders_of_its_own(tmp_path):
    """transfer: the classroom's data folder, network, backbone and 50 labeled demos; its video folders
    ``<dataset>_<n>`` beside the shared ones; a stage 1 and a stage 2 of its own."""
    from minimotovla.lifting.cli import lifted_dir
    from minimotovla.lifting.config import preset_config
    from minimotovla.model import model_config
    from minimotovla.sim.generate import PRESETS as GEN
    from minimotovla.sim.generate import VIDEOS, dataset_dir, labeled_dir, video_dir
    from minimotovla.sim.tasks import NEW_MOTIONS, tasks_for
    from minimotovla.train.runs import run_dir
    from minimotovla.train.stage1 import stage1_path, stage1_settings
    from minimotovla.train.stage2 import stage2_settings

    shared = tmp_path / "datasets" / "classroom"
    assert dataset_dir("transfer", tmp_path) == shared and labeled_dir("transfer", tmp_path) == shared / "labeled"
    assert model_config("transfer") == model_config("classroom")
    per = stage1_settings("transfer").videos_per_task
    assert per >= 4 * GEN["classroom"].per_task["labeled"]
    for name in ("unlabeled", "human"):
        n = VIDEOS["transfer"][name]
        assert video_dir("transfer", name, tmp_path) == shared / f"{name}_{n}"
        assert video_dir("classroom", name, tmp_path) == shared / name
        tasks = tasks_for(name)                      # the control reads as many, from the tasks it keeps
        assert n >= round(per * len(tasks) / len(set(tasks) - set(NEW_MOTIONS)))
    assert lifted_dir("transfer", "human_330", preset_config("transfer"), tmp_path).parent.parent == \
        tmp_path / "lifted" / "classroom"
    assert stage1_path("transfer", "motovla-rh", 0, tmp_path) == run_dir("transfer", "motovla-rh", 0, tmp_path) / "stage1.pt"
    st = stage2_settings("transfer")
    assert st.boxes and st.freeze_vlm and st.keep == "final"
