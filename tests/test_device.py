"""The device choice (utils.get_device) on a CPU machine, with CUDA's answers stood in: what --device cuda,
cuda:N, auto and cpu give when a GPU is there and when it is not (nothing here needs a GPU)."""
import pytest
import torch

from minimotovla.utils import BadInput, get_device


@pytest.mark.parametrize("gpus", [0, 2])
def test_the_device_choice(monkeypatch, gpus):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    assert get_device() == get_device("cpu") == torch.device("cpu")
    assert get_device("auto") == torch.device("cuda" if gpus else "cpu")
    if gpus:
        assert get_device("cuda") == torch.device("cuda") and get_device("cuda:1") == torch.device("cuda:1")
        with pytest.raises(BadInput, match="2 CUDA device"):
            get_device("cuda:2")
    else:
        with pytest.raises(BadInput, match="CUDA is not available"):
            get_device("cuda")
    for bad in ("gpu", "cuda:x", "CUDA", 3):
        with pytest.raises(BadInput):
            get_device(bad)
