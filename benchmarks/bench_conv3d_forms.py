"""The fast CUDA path's 2-D forms of its slowest 3-D convolutions against cuDNN's 3-D convolution, on the
quarter-resolution cost volume at 384x1248 with 192 disparities ([1, C, 48, 96, 312]), each with its bias
and LeakyReLU (`conv_epilogue`), cuDNN autotuned, the weights channels-last as in the fast path:

- the cost branches' 1x5x5 8 -> 8 aggregation (two a forward) as `dcvsmnet.fast._WidthPacked` (4 columns
  packed into 32 channels, a 2-D convolution), in bf16 (autocast), at PyTorch's default precision (TF32)
  and with TF32 off (`ieee`), on an NDHWC volume;
- the stems 3x3x3 20 -> 8 (gwc, gwc_subtract) and 24 -> 8 (concat; not in the default network) as
  `dcvsmnet.fast._depth_unrolled_winograd` (2-D Winograd over the depth taps), with TF32 off only (the
  fast path uses it there alone), on an NCDHW volume (as the CUDA volume ops return it) and an NDHWC one;
- the same form for the hourglasses' 3x3x3 16 -> 16 on the eighth-resolution volume [1, 16, 24, 48, 156]
  (six a forward), which the fast path leaves to cuDNN (`_depth_unroll_applies` takes only narrowing
  convolutions, and `_DEPTH_UNROLL_MIN_VOXELS` only large volumes): measured to show whether it should.

    pytest benchmarks/bench_conv3d_forms.py --benchmark-columns=min,median,max

CUDA only (the CPU path runs oneDNN). Each result is checked after timing against float64 (the
Winograd ones by the largest error over the convolution's largest value, < 2e-5, as
tests/test_ops_winograd.py).
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import dcvsm_ext
from dcvsmnet.fast import _ConvEpilogue, _depth_unrolled_winograd, _WidthPacked
from dcvsmnet.model import to_channels_last
from latency_vs_resolution import precision  # beside this file

pytestmark = pytest.mark.skipif(not (torch.cuda.is_available() and dcvsm_ext.has_cuda()),
                                reason="needs a CUDA build and GPU")
VOLUME = (48, 96, 312)
HOURGLASS_VOLUME = (24, 48, 156)
SLOPE = 0.01
SETTINGS = {"bf16": "default", "tf32": "default", "ieee": "tf32-off"}  # latency_vs_resolution's names


def _volume(channels: int, gen: torch.Generator, layout=torch.channels_last_3d, size=VOLUME) -> torch.Tensor:
    return torch.randn(1, channels, *size, generator=gen).cuda().contiguous(memory_format=layout)


def _timed(benchmark, fn, bf16: bool):
    def run():  # synchronised: the kernels' time, not the launch's
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            out = fn()
        torch.cuda.synchronize()
        return out

    before = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = True
    try:
        return benchmark.pedantic(run, rounds=50, warmup_rounds=5)
    finally:
        torch.backends.cudnn.benchmark = before


@pytest.mark.parametrize("mode", list(SETTINGS))
@pytest.mark.parametrize("impl", ["cudnn-3d", "width-packed"])
def test_aggregation_1x5x5(benchmark, mode, impl):
    benchmark.group = f"1x5x5 8->8 at 48x96x312, {mode}"
    gen = torch.Generator().manual_seed(0)
    x = _volume(8, gen)
    conv = nn.Conv3d(8, 8, (1, 5, 5), padding=(0, 2, 2))
    with torch.no_grad():
        conv.weight.normal_(0, (2 / 200) ** 0.5, generator=gen)
        conv.bias.normal_(0, 1, generator=gen)
    module = _ConvEpilogue(conv.cuda(), SLOPE)
    fn = to_channels_last(module if impl == "cudnn-3d" else _WidthPacked(module))
    with precision(SETTINGS[mode]):
        out = _timed(benchmark, lambda: fn(x), mode == "bf16")
    expected = F.leaky_relu(F.conv3d(x.double(), conv.weight.double(), conv.bias.double(), padding=(0, 2, 2)), SLOPE)
    tolerance = {"bf16": 5e-2, "tf32": 5e-3, "ieee": 1e-5}[mode]
    torch.testing.assert_close(out.double(), expected, rtol=tolerance, atol=tolerance)


@pytest.mark.parametrize("layout", ["ncdhw", "ndhwc"])
@pytest.mark.parametrize("case", [(20, 8, VOLUME), (24, 8, VOLUME), (16, 16, HOURGLASS_VOLUME)],
                         ids=["20-8", "24-8", "16-16-hourglass"])
@pytest.mark.parametrize("impl", ["cudnn-3d", "depth-unrolled-winograd"])
def test_3x3x3_ieee(benchmark, case, layout, impl):
    c, o, size = case
    benchmark.group = f"3x3x3 {c}->{o} at {'x'.join(map(str, size))}, {layout}, ieee"
    gen = torch.Generator().manual_seed(1)
    x = _volume(c, gen, torch.contiguous_format if layout == "ncdhw" else torch.channels_last_3d, size)
    weight = (torch.randn(o, c, 3, 3, 3, generator=gen) * (2 / (27 * c)) ** 0.5).cuda()
    bias = torch.randn(o, generator=gen).cuda()
    if impl == "cudnn-3d":
        weight = weight.contiguous(memory_format=torch.channels_last_3d)

        def fn():
            return dcvsm_ext.conv_epilogue(F.conv3d(x, weight, None, padding=1), bias, None, SLOPE)
    else:
        def fn():
            return _depth_unrolled_winograd(x, weight, bias, None, SLOPE)
    with precision("tf32-off"):
        out = _timed(benchmark, fn, bf16=False)
    unbiased = F.conv3d(x.double(), weight.double(), None, padding=1)
    expected = F.leaky_relu(unbiased + bias.double().view(-1, 1, 1, 1), SLOPE)
    relative = ((out.double() - expected).abs().max() / unbiased.abs().max()).item()
    benchmark.extra_info["relative_error"] = relative
    assert relative < 2e-5, relative  # Winograd's float32 bound (tests/test_ops_winograd.py)
