"""The whole network, eval-mode forward at KITTI size (384 x 1248), reference vs ext ops.

    pytest benchmarks/bench_model.py --benchmark-columns=min,median,max

A CPU forward takes seconds, so each case runs 1 warm-up + 5 timed rounds there.
`conv3d=onednn` is `DCVSMNet.use_onednn()`: every 3-D convolution on oneDNN (CPU only; not
bit-identical to the authors, so opt-in). Each result is checked against the reference after timing.
"""

from __future__ import annotations

import functools

import pytest
import torch

from conftest import devices, synchronized
from dcvsmnet import DCVSMNet, get_ops

SHAPE = (1, 3, 384, 1248)
ROUNDS = {"cpu": 5, "cuda": 20}


@functools.cache
def _images(device: str):
    g = torch.Generator().manual_seed(0)
    return torch.randn(SHAPE, generator=g).to(device), torch.randn(SHAPE, generator=g).to(device)


def _model(impl: str, device: str) -> DCVSMNet:
    torch.manual_seed(0)
    return DCVSMNet(ops=impl).eval().to(device)


@functools.cache
def _expected(device: str) -> torch.Tensor:
    with torch.inference_mode():
        return _model("reference", device)(*_images(device))


@pytest.mark.parametrize("conv3d", ["default", "onednn"])
@pytest.mark.parametrize("impl", ["reference", "ext"])
@pytest.mark.parametrize("device", devices())
def test_forward_eval_384x1248(benchmark, device, impl, conv3d):
    if conv3d == "onednn" and device != "cpu":
        pytest.skip("oneDNN convolutions are a CPU option")
    get_ops(impl)  # fails clearly if the extension is not built
    benchmark.group = f"DCVSMNet forward eval {SHAPE[2]}x{SHAPE[3]} {device} conv3d={conv3d}"
    benchmark.extra_info.update(impl=impl, conv3d=conv3d, threads=torch.get_num_threads())
    model = _model(impl, device).use_onednn(conv3d == "onednn")
    images = _images(device)

    def forward():
        with torch.inference_mode():
            return model(*images)

    out = benchmark.pedantic(synchronized(forward, device), rounds=ROUNDS[device], warmup_rounds=1, iterations=1)
    assert out.shape == (1, SHAPE[2], SHAPE[3]) and torch.isfinite(out).all()
    # Rounding differences can flip a top-2 choice at a few pixels of this random network.
    close = ((out - _expected(device)).abs() < 1e-3).float().mean().item()
    assert close > 0.99, f"only {close:.2%} of the pixels match the reference"
