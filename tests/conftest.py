"""Shared pytest fixtures.

``tiny_datasets``: the three datasets of the ``tiny`` preset (labeled robot,
unlabeled robot, human), generated once per pytest run into a temporary
folder; the fixture is that ``datasets/tiny`` folder, with ``labeled/``,
``unlabeled/`` and ``human/`` inside (see ``minimotovla.sim.generate``).

``tok`` (the project's tokenizer) and ``scenes`` (four rendered stage-0 training
scenes at 32 px) for the stage-0 tests.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_datasets(tmp_path_factory):
    from minimotovla.sim.generate import ensure_datasets

    return ensure_datasets(preset="tiny", root=tmp_path_factory.mktemp("minimotovla_home"))


@pytest.fixture(scope="session")
def tok():
    from minimotovla.train.stage0_data import build_tokenizer

    return build_tokenizer()


@pytest.fixture(scope="session")
def scenes():
    import numpy as np

    from minimotovla.train import stage0_data as s0

    return s0.render_scenes(np.arange(s0.TRAIN_SEED_START, s0.TRAIN_SEED_START + 4), image_size=32, progress=False)


@pytest.fixture
def cli_here(capsys):
    """``cli_here(*args)``: (exit status, stderr) of ``python -m minimotovla ARGS`` through the package's entry point
    in this process, for refusals that come before any work (a process each would start torch every time)."""
    from minimotovla.__main__ import main

    def run(*args):
        try:
            code = main(list(args))
        except SystemExit as exc:                               # the parser's own errors exit
            code = exc.code
        return code, capsys.readouterr().err
    return run
