"""Result files record paths relative to the project's home, so they mean the same on every machine."""
from __future__ import annotations

from pathlib import Path

from minimotovla.utils import HOME_ENV, recorded_path, repo_root, resolve_recorded


def test_a_path_in_the_home_is_recorded_relative_and_resolves_back(tmp_path, monkeypatch):
    monkeypatch.setenv(HOME_ENV, str(tmp_path / "home"))
    ckpt = tmp_path / "home" / "checkpoints" / "frozen" / "pi0" / "seed0" / "stage2.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"x")
    assert recorded_path(ckpt) == "checkpoints/frozen/pi0/seed0/stage2.pt"
    assert resolve_recorded(recorded_path(ckpt)) == ckpt
    assert recorded_path("checkpoints/x.pt") == "checkpoints/x.pt"           # already relative: unchanged


def test_a_path_in_the_repository_is_recorded_relative_to_it(tmp_path, monkeypatch):
    monkeypatch.setenv(HOME_ENV, str(tmp_path / "home"))
    root = repo_root()
    if root is None:
        return
    shipped = root / "data" / "stage0_classroom.pt"
    assert recorded_path(shipped) == str(Path("data") / "stage0_classroom.pt")
    assert resolve_recorded(recorded_path(shipped)) == shipped               # not in the home: the repository's


def test_a_path_elsewhere_stays_absolute(tmp_path, monkeypatch):
    monkeypatch.setenv(HOME_ENV, str(tmp_path / "home"))
    other = tmp_path / "elsewhere" / "stage2.pt"
    assert recorded_path(other) == str(other)
    assert resolve_recorded(str(other)) == other
