"""conv3x3_winograd against oneDNN's direct convolution (what the fast CPU float32 path ran before it), on
the feature extractor's same-size 3x3 layers at 384x1248 (left and right as one batch of 2), NHWC,
with the bias and LeakyReLU inside both calls.

    pytest benchmarks/bench_conv3x3.py --benchmark-columns=min,median,max

Cases (how many such convolutions one forward runs): 32 -> 32 at 192x624 (8), 64 -> 64 at 96x312 (31),
128 -> 128 at 96x312 (5) and with dilation 2 (6), the compression 320 -> 128 at 96x312 (1). Each result
is checked after timing against float64 direct convolution, to float32's rounding of the transforms.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import dcvsm_ext

CASES = {
    "32->32 at 192x624": (32, 32, 192, 624, 1),
    "64->64 at 96x312": (64, 64, 96, 312, 1),
    "128->128 at 96x312": (128, 128, 96, 312, 1),
    "128->128 at 96x312, dilation 2": (128, 128, 96, 312, 2),
    "320->128 at 96x312": (320, 128, 96, 312, 1),
}
SLOPE = 0.01


def _onednn(x, weight, bias, dilation):
    return torch.ops.mkldnn._convolution_pointwise(x, weight, bias, [dilation] * 2, [1, 1], [dilation] * 2, 1,
                                                   "leaky_relu", [SLOPE], "")


def _winograd(x, weight, bias, dilation):
    return dcvsm_ext.conv3x3_winograd(x, weight, bias, None, SLOPE, dilation)


IMPLS = {"onednn-direct": _onednn, "winograd": _winograd}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("impl", list(IMPLS))
def test_conv3x3_cpu(benchmark, case, impl):
    c_in, c_out, h, w, dilation = CASES[case]
    benchmark.group = f"conv3x3 {case} float32 cpu"
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, c_in, h, w, generator=gen).contiguous(memory_format=torch.channels_last)
    weight = torch.randn(c_out, c_in, 3, 3, generator=gen) * (2 / (9 * c_in)) ** 0.5
    bias = torch.randn(c_out, generator=gen)
    with torch.no_grad():
        out = benchmark.pedantic(lambda: IMPLS[impl](x, weight, bias, dilation), rounds=7, warmup_rounds=1)
        exact = F.leaky_relu(F.conv2d(x.double(), weight.double(), bias.double(), padding=dilation,
                                      dilation=dilation), SLOPE)
    assert (out.double() - exact).abs().max() <= 2e-5 * exact.abs().max()
    gflop = 2 * 9 * c_in * c_out * h * w * 2 / 1e9  # of direct convolution
    benchmark.extra_info.update(direct_gflop=gflop, direct_gflop_per_s=gflop / benchmark.stats.stats.median)
