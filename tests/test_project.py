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


def test_the_installed_packages_are_the_pinned_versions():
    """Every dependency of pyproject.toml is pinned (==), environment.yml pins the same, and the
    environment running the tests has exactly those versions (a local build tag such as +cpu aside)."""
    from importlib.metadata import version

    pins = _pyproject_pins()
    assert {"torch", "mujoco", "numpy"} <= set(pins)
    for name, pin in pins.items():
        assert "==" in pin, f"{pin}: not pinned"
        wanted = pin.split("==", 1)[1]
        assert version(name).split("+")[0] == wanted, f"{name} {version(name)} installed, pyproject pins {wanted}"
        assert _conda_pins().get(name) == pin, f"environment.yml: {_conda_pins().get(name)} against {pin}"


@pytest.mark.parametrize("nb", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_committed_without_outputs(nb):
    cells = json.loads(nb.read_text())["cells"]
    dirty = [i for i, c in enumerate(cells)
             if c["cell_type"] == "code" and (c.get("outputs") or c.get("execution_count"))]
    assert not dirty, f"{nb.name}: cells {dirty} have outputs; clear them before committing"


def test_cli_help_lists_every_command_and_each_command_has_a_working_help(capsys):
    """``python -m minimotovla --help`` (a fresh process) names every command; each command's module
    imports and its ``--help`` exits 0 with its own usage line."""
    import os
    import subprocess
    import sys

    from minimotovla.__main__ import COMMANDS, main

    r = subprocess.run([sys.executable, "-m", "minimotovla", "--help"], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    listed = set(re.findall(r"^    ([a-z][a-z0-9-]*)\s", r.stdout, re.M))
    assert listed == set(COMMANDS), sorted(listed ^ set(COMMANDS))
    for name in COMMANDS:
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        out = capsys.readouterr().out
        assert e.value.code == 0 and out.startswith(f"usage: python -m minimotovla {name}"), (name, out[:200])


def test_cli_bad_input_is_one_clear_line(capsys):
    from minimotovla.__main__ import main

    assert main(["generate", "--preset", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown preset 'nope'" in err and "Traceback" not in err
