"""``python -m minimotovla fingerprint``: content hashes of a home's datasets and lifted clouds."""
import json
import shutil

import numpy as np
import pytest


@pytest.fixture
def home(tiny_datasets, tmp_path, monkeypatch):
    """A copy of the tiny datasets in a home of its own (``$MINIMOTOVLA_HOME``), free to be changed."""
    root = tmp_path / "home"
    shutil.copytree(tiny_datasets, root / "datasets" / "tiny")
    monkeypatch.setenv("MINIMOTOVLA_HOME", str(root))
    return root


def _fingerprint(**kw):
    from minimotovla.datasets.fingerprint import fingerprint, sources

    return fingerprint(sources("tiny", **kw))


def test_two_fingerprints_of_the_same_data_agree(home, tmp_path, capsys):
    from minimotovla.__main__ import main

    first = _fingerprint()
    assert [k for k in first if k.startswith("datasets/")] == ["datasets/labeled", "datasets/unlabeled", "datasets/human"]
    assert first["datasets/human"]["q"] == "e3b0c44298fc1c14"          # video only: the hash of nothing
    assert not any(k.startswith("lifted/") for k in first)              # nothing lifted yet
    assert main(["fingerprint", "--preset", "tiny", "--json", str(tmp_path / "fp.json")]) == 0
    out = capsys.readouterr().out
    assert "| datasets/labeled |" in out and "not lifted: lifted/labeled" in out
    assert json.loads((tmp_path / "fp.json").read_text()) == first == _fingerprint()


def test_one_changed_byte_changes_that_dataset_only(home):
    before = _fingerprint()
    path = sorted((home / "datasets" / "tiny" / "human").glob("ep_*.npz"))[0]
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["rgb"][0, 0, 0, 0] ^= 1                                      # one byte of one frame
    np.savez_compressed(path, **arrays)
    after = _fingerprint()
    changed = {(key, k) for key in before if isinstance(before[key], dict)
               for k in before[key] if before[key][k] != after[key][k]}
    assert changed == {("datasets/human", "rgb")}


def test_a_lifted_set_is_hashed_without_its_metadata(home):
    from minimotovla.datasets.fingerprint import sources

    folder = sources("tiny").lifted["lifted/human"]
    folder.mkdir(parents=True)
    np.savez_compressed(folder / "ep_1.npz", meta_json=np.array('{"seconds": 1.0}'), points=np.zeros((2, 3, 3)))
    fp = _fingerprint(datasets=["human"])
    assert set(fp) == {"machine", "python", "mujoco", "torch", "datasets/human", "lifted/human"}
    assert set(fp["lifted/human"]) == {"files", "points"} and fp["lifted/human"]["files"] == 1
    np.savez_compressed(folder / "ep_1.npz", meta_json=np.array('{"seconds": 2.0}'), points=np.zeros((2, 3, 3)))
    assert _fingerprint(datasets=["human"]) == fp                      # timings are not content


def test_bad_input_is_one_error_line_and_writes_nothing(home, tmp_path, capsys):
    from minimotovla.__main__ import main

    def error(*argv):
        assert main(["fingerprint", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and err.count("\n") == 1 and "Traceback" not in err
        return err

    assert "unknown preset 'nope'" in error("--preset", "nope")
    assert "no episodes" in error("--preset", "smoke")                             # no smoke data in this home
    assert "--datasets" in error("--preset", "tiny", "--datasets", "labeled,robots")
    episode = sorted((home / "datasets" / "tiny" / "labeled").glob("ep_*.npz"))[0]
    size = episode.stat().st_size
    for target in (episode, tmp_path / "stage2.pt", home / "datasets" / "tiny" / "labeled" / "manifest.json",
                   home / "datasets" / "tiny" / "labeled" / "fp.json"):
        error("--preset", "tiny", "--json", str(target))
    assert episode.stat().st_size == size and not (tmp_path / "stage2.pt").exists()
    corrupt = home / "datasets" / "tiny" / "human" / "ep_9.npz"
    corrupt.write_bytes(b"PK\x03\x04 not a zip")
    assert "ep_9.npz is not a readable npz" in error("--preset", "tiny", "--json", str(tmp_path / "fp.json"))
    assert not (tmp_path / "fp.json").exists()
