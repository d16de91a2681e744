"""Project-level checks: pins in step, notebooks clean, CLI wired."""
import json
import re
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]


def _pyproject_pins():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = project["dependencies"] + project["optional-dependencies"]["dev"]
    return {re.split(r"[=<>!~ ]", d)[0].lower(): d.replace(" ", "") for d in deps}


def _conda_pins():
    pins, section = {}, None
    for line in (ROOT / "environment.yml").read_text().splitlines():
        if re.match(r"^\w", line):
            section = line.split(":")[0]
        if section != "dependencies":
            continue
        m = re.match(r"\s*-\s+([A-Za-z0-9_.\-]+)\s*(==\S+)?\s*$", line)
        if m and m.group(1).lower() not in ("python", "pip"):
            pins[m.group(1).lower()] = m.group(1) + (m.group(2) or "")
    return pins


def test_environment_yml_matches_pyproject():
    assert _pyproject_pins() == _conda_pins()


def test_torch_and_mujoco_pinned():
    pins = _pyproject_pins()
    assert pins["torch"] == "torch==2.13.0"
    assert pins["mujoco"] == "mujoco==4.0.1"


@pytest.mark.parametrize("nb", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_committed_without_outputs(nb):
    cells = json.loads(nb.read_text())["cells"]
    dirty = [i for i, c in enumerate(cells)
             if c["cell_type"] == "code" and (c.get("outputs") or c.get("execution_count"))]
    assert not dirty, f"{nb.name}: cells {dirty} have outputs; clear them before committing"


def test_cli_help_lists_commands(capsys):
    from minimotovla.__main__ import COMMANDS, build_parser

    help_text = build_parser().format_help()
    for name in COMMANDS:
        assert name in help_text


def test_cli_bad_input_is_one_clear_line(capsys):
    from minimotovla.__main__ import main

    assert main(["generate", "--preset", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown preset 'nope'" in err and "Traceback" not in err
