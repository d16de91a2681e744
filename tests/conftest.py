"""Shared pytest fixtures.

``tiny_datasets``: the three datasets of the ``tiny`` preset (labeled robot,
unlabeled robot, human), generated once per test session into a temporary
folder; the fixture is that ``datasets/tiny`` folder, with ``labeled/``,
``unlabeled/`` and ``human/`` inside (see ``minimotovla.sim.generate``).
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_datasets(tmp_path_factory):
    from minimotovla.sim.generate import ensure_datasets

    return ensure_datasets(preset="tiny", root=tmp_path_factory.mktemp("minimotovla_home"))
