import sys
import pathlib

import pytest
import torch

# torch_formulations.py and speedup_table.py live beside this file.
sys.path.insert(0, str(pathlib.Path(__file__).parent))


def devices():
    import dcvsm_ext

    cuda = torch.cuda.is_available() and dcvsm_ext.has_cuda()
    return ["cpu"] + (["cuda"] if cuda else [])


def synchronized(fn, device):
    """fn, then a wait for the device, so that the timer sees the work and not just its launch."""
    if device != "cuda":
        return fn

    def run():
        out = fn()
        torch.cuda.synchronize()
        return out

    return run


@pytest.fixture
def rounds(request):
    """Few rounds on the CPU, where the reference takes up to seconds per call; many on the GPU."""
    return 5 if request.node.callspec.params.get("device", "cpu") == "cpu" else 50


@pytest.fixture(autouse=True)
def _name_the_card(request):
    """Every benchmark on a CUDA device records the card's name in extra_info (a GPU figure names its card)."""
    if "benchmark" in request.fixturenames and "cuda" in request.node.name and torch.cuda.is_available():
        request.getfixturevalue("benchmark").extra_info["card"] = torch.cuda.get_device_name()
