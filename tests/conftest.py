import pathlib

import pytest
import torch

DATA = pathlib.Path(__file__).parent / "data"


def devices():
    """CPU always; CUDA when this build has CUDA kernels and a GPU is present (else the case skips)."""
    import dcvsm_ext

    cuda_ok = torch.cuda.is_available() and dcvsm_ext.has_cuda()
    return ["cpu", pytest.param("cuda", marks=[pytest.mark.cuda,
                                               pytest.mark.skipif(not cuda_ok, reason="needs a CUDA build and GPU")])]


@pytest.fixture(scope="session")
def upstream():
    """Tensors produced by the authors' own code (see tests/data/README.md)."""
    return torch.load(DATA / "upstream_vectors.pt")
