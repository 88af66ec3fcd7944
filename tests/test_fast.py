"""The fast inference path (`dcvsmnet.fast`): BatchNorm folding, batched views, the same disparity as
the eager network, bfloat16, predict, argument errors; CUDA graphs where a GPU is present.

Tolerances: in float64 the fast path must match the eager network to ~1e-9 px (the fold and the fused
ops change rounding only). In float32 a random network sits on near-ties of its top-2 choice (the 2nd
and 3rd costs of a pixel differ by ~1e-6 at 10% of the pixels), so one ulp can flip a choice: the
float32 checks allow a few such pixels. bfloat16 changes every cost by ~0.4%, which flips many choices
of a random network: it is checked loosely against the float64 truth.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import dcvsmnet
from dcvsmnet import VARIANTS, DCVSMNet
from dcvsmnet.blocks import Conv3d, ConvBnAct, ResidualBlock
from dcvsmnet.evaluate import _as_predictor
from dcvsmnet.fast import (FastDCVSMNet, _activation_slope, _ConvEpilogue, _FusedResidualBlock, _InFloat32,
                           _OneDNNConvAct, _PhaseShuffle, _WidthPacked, _WinogradConvAct, _depth_unroll_applies,
                           _depth_unrolled_winograd, _fuse_conv_epilogues, _is_phase_decomposable,
                           _width_packing_applies, _winograd_applies,
                           _keep_in_float32, _phase_conv, _rewrite_transposed_convolutions, _transform,
                           bfloat16_supported, fold_batchnorm, optimize_for_inference)

from conftest import devices
from test_model import _images, _randomize_batchnorm, requires_ext

pytestmark = requires_ext
CUDA = devices()[1:]  # the "cuda" parameter, which skips itself without a GPU
requires_cpu_bfloat16 = pytest.mark.skipif(
    not bfloat16_supported("cpu"), reason="this CPU has no oneDNN bfloat16 convolutions (AVX2 only)")


def _model(seed: int = 0, max_disp: int = 64, variant: str = "gwc_and_norm_correlation", device="cpu") -> DCVSMNet:
    """A random eval network on the reference ops, BatchNorm statistics random too (so folding matters)."""
    torch.manual_seed(seed)
    config = dcvsmnet.DCVSMNetConfig(VARIANTS[variant].cost_volumes, max_disp, VARIANTS[variant].coupling_scales)
    model = DCVSMNet.from_config(config, ops="reference").eval()
    _randomize_batchnorm(model, seed + 100)
    return model.to(device)


@pytest.fixture(scope="module")
def small_model() -> DCVSMNet:
    """One network for the tests that only read it (optimize_for_inference copies it)."""
    return _model(seed=17, max_disp=32)


def _eager(model: DCVSMNet, left, right) -> torch.Tensor:
    with torch.no_grad():
        return model(left, right)


# ---- BatchNorm folding ----------------------------------------------------------------------------

_CONVS = [
    (nn.Conv2d, dict(in_channels=4, out_channels=6, kernel_size=3, padding=1, bias=False), 2),
    (nn.Conv2d, dict(in_channels=4, out_channels=6, kernel_size=3, stride=2, groups=2, bias=True), 2),
    (nn.Conv3d, dict(in_channels=4, out_channels=6, kernel_size=(1, 3, 3), padding=(0, 1, 1), bias=False), 3),
    (nn.ConvTranspose2d, dict(in_channels=4, out_channels=6, kernel_size=4, stride=2, padding=1, bias=False), 2),
    (nn.ConvTranspose2d, dict(in_channels=4, out_channels=6, kernel_size=3, groups=2, bias=True), 2),
    (nn.ConvTranspose3d, dict(in_channels=4, out_channels=6, kernel_size=4, stride=2, padding=1, bias=False), 3),
]


@pytest.mark.parametrize("affine", [True, False])
@pytest.mark.parametrize("conv_cls, kwargs, dims", _CONVS)
def test_fold_batchnorm_is_exact(conv_cls, kwargs, dims, affine):
    torch.manual_seed(0)
    bn = (nn.BatchNorm3d if dims == 3 else nn.BatchNorm2d)(kwargs["out_channels"], affine=affine)
    seq = nn.Sequential(conv_cls(**kwargs), bn, nn.LeakyReLU())
    if affine:
        _randomize_batchnorm(seq, seed=1)
    else:
        bn.running_mean, bn.running_var = 0.3 * torch.randn(6), 0.5 + torch.rand(6)
    seq.double().eval()
    x = torch.randn(2, 4, *(5, 6, 7)[3 - dims:], dtype=torch.float64)
    expected = seq(x)
    folded = fold_batchnorm(copy.deepcopy(seq))
    assert [type(m) for m in folded] == [conv_cls, nn.LeakyReLU]
    torch.testing.assert_close(folded(x), expected, rtol=0, atol=1e-12)


def test_fold_batchnorm_keeps_what_it_cannot_fold():
    """A BatchNorm without running statistics normalises by the batch even in eval; one after a
    non-convolution has nothing to fold into."""
    batch_stats = nn.Sequential(nn.Conv2d(3, 4, 1), nn.BatchNorm2d(4, track_running_stats=False))
    after_act = nn.Sequential(nn.Conv2d(3, 4, 1), nn.ReLU(), nn.BatchNorm2d(4))
    for seq in (batch_stats, after_act):
        fold_batchnorm(seq)
        assert isinstance(seq[-1], nn.BatchNorm2d)


_ONEDNN, _WINOGRAD = "mkldnn::_convolution_pointwise", "dcvsm_ext::conv3x3_winograd"


@pytest.mark.parametrize("act", [nn.LeakyReLU(0.2), nn.ReLU(), None])
@pytest.mark.parametrize("fusion, conv, kernel", [
    (_OneDNNConvAct, nn.Conv2d(8, 16, 3, 2, 1), _ONEDNN),
    (_OneDNNConvAct, Conv3d(8, 16, (1, 3, 3), 1, (0, 2, 2), dilation=(1, 2, 2)), _ONEDNN),
    (_WinogradConvAct, nn.Conv2d(8, 16, 3, 1, 1), _WINOGRAD),
    (_WinogradConvAct, nn.Conv2d(8, 4, 3, 1, 2, dilation=2), _WINOGRAD),
])
def test_cpu_conv_act_is_conv_then_act(fusion, conv, kernel, act):
    """The CPU float32 fusions: one call with bias and activation inside (oneDNN's, or Winograd's for the
    same-size 3x3 2-D convolutions); PyTorch's own modules elsewhere (float64 here), exactly."""
    conv = copy.deepcopy(conv)  # the parameters are shared between cases
    torch.manual_seed(0)
    x = torch.randn(2, 8, *(6, 10, 12)[3 - conv.weight.dim() + 2:])
    expected = conv(x) if act is None else act(conv(x))
    fused = fusion(conv, act)
    with torch.autograd.profiler.profile() as prof:
        got = fused(x)
    assert kernel in {e.key for e in prof.key_averages()}
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    double = copy.deepcopy(fused).double()
    reference = double.conv(x.double())
    assert torch.equal(double(x.double()), reference if act is None else act(reference))
    if act is None:  # a ResidualBlock's second convolution: the shortcut summed inside the call
        residual = torch.randn(expected.shape)
        torch.testing.assert_close(fused(x, residual=residual), expected + residual, rtol=1e-5, atol=1e-5)
        assert torch.equal(double(x.double(), residual=residual.double()), reference + residual.double())


def test_winograd_applies_to_same_size_3x3_convolutions_only():
    assert _winograd_applies(nn.Conv2d(4, 4, 3, 1, 1)) and _winograd_applies(nn.Conv2d(4, 4, 3, 1, 2, dilation=2))
    for conv in (nn.Conv2d(4, 4, 3, 2, 1), nn.Conv2d(4, 4, 3, 1, 0), nn.Conv2d(4, 4, 1),
                 nn.Conv2d(4, 4, 3, 1, 1, bias=False), nn.Conv2d(4, 4, 3, 1, 1, groups=2),
                 nn.Conv2d(4, 4, 3, 1, 1, padding_mode="reflect"),
                 nn.Conv2d(4, 4, 3, 1, (1, 2), dilation=(1, 2)), nn.Conv3d(4, 4, 3, 1, 1)):
        assert not _winograd_applies(conv), conv


@pytest.mark.parametrize("act", [nn.LeakyReLU(0.2), nn.ReLU(), None])
@pytest.mark.parametrize("conv", [nn.Conv2d(8, 16, 3, 2, 1, bias=True), nn.ConvTranspose3d(8, 4, 4, 2, 1, bias=True)])
def test_conv_epilogue_module_is_conv_then_act(conv, act):
    """The CUDA (and CPU float64) fusion: the convolution without bias, then bias, residual and
    activation in one `conv_epilogue`; in float64 exactly the modules' numbers."""
    conv = copy.deepcopy(conv).double()
    torch.manual_seed(0)
    x = torch.randn(2, 8, *(6, 10, 12)[3 - conv.weight.dim() + 2:], dtype=torch.float64)
    fused, plain = _ConvEpilogue(conv, _activation_slope(act)), conv(x)
    # Exactly: the convolution without bias, then the bias. The module itself may add its bias inside
    # the convolution, which rounds differently on some CPUs (1e-15 on an AVX2 EPYC's thnn kernel).
    if conv.transposed:
        unbiased = F.conv_transpose3d(x, conv.weight, None, conv.stride, conv.padding, conv.output_padding)
    else:
        unbiased = conv._conv_forward(x, conv.weight, None)
    composed = unbiased + conv.bias.view(-1, *[1] * (unbiased.dim() - 2))
    torch.testing.assert_close(composed, plain, rtol=1e-12, atol=1e-12)
    assert torch.equal(fused(x), composed if act is None else act(composed))
    residual = torch.randn(plain.shape, dtype=torch.float64)
    assert torch.equal(fused(x, residual=residual),
                       (composed + residual) if act is None else act(composed + residual))


@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("conv_cls, size", [(nn.ConvTranspose2d, (5, 7)), (nn.ConvTranspose3d, (3, 5, 4))])
def test_phase_convolution_is_the_transposed_one(conv_cls, size, bias):
    """A stride-2, kernel-4, padding-1 transposed convolution as a plain 3-tap one with 2^k phases
    per output channel, then their interleave: the same numbers (float64), in the input's layout."""
    torch.manual_seed(0)
    conv = conv_cls(5, 3, 4, 2, 1, bias=bias).double()
    x = torch.randn(2, 5, *size, dtype=torch.float64)
    plain = _phase_conv(conv)
    assert plain.out_channels == 3 * 2 ** len(size) and plain.kernel_size == (3,) * len(size)
    expected = conv(x)
    layout = torch.channels_last if len(size) == 2 else torch.channels_last_3d
    phases = plain(x).contiguous(memory_format=layout)
    for y in (phases, phases.contiguous()):
        out = _PhaseShuffle()(y)
        assert out.shape == expected.shape and out.is_contiguous(memory_format=layout) == (y is phases)
        torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kwargs", [dict(output_padding=1), dict(groups=2), dict(dilation=2),
                                    dict(kernel_size=3), dict(stride=1)])
def test_other_transposed_convolutions_are_not_phase_decomposed(kwargs):
    args = dict(in_channels=4, out_channels=2, kernel_size=4, stride=2, padding=1) | kwargs
    assert not _is_phase_decomposable(nn.ConvTranspose3d(**args))
    assert _is_phase_decomposable(nn.ConvTranspose3d(4, 2, 4, 2, 1))


def test_transposed_conv_bn_act_rewritten_keeps_its_activation():
    """A folded transposed ConvBnAct with an activation (not in the default model: its 16 -> 1 one has
    neither BatchNorm nor activation) becomes phase convolution -> same activation -> interleave."""
    torch.manual_seed(3)
    block = ConvBnAct(8, 3, 4, 2, padding=1, dims=3, transposed=True).eval()
    _randomize_batchnorm(block, 4)
    block.double()
    x = torch.randn(1, 8, 3, 4, 5, dtype=torch.float64)
    expected = block(x)
    net = fold_batchnorm(nn.Sequential(copy.deepcopy(block)))
    _rewrite_transposed_convolutions(net)
    assert isinstance(net[0][1], _PhaseShuffle) and isinstance(net[0][0].act, nn.LeakyReLU)
    torch.testing.assert_close(net(x), expected, rtol=0, atol=1e-12)


def test_optimize_leaves_the_random_number_generator_alone(small_model):
    state = torch.get_rng_state()
    optimize_for_inference(small_model)
    assert torch.equal(torch.get_rng_state(), state)


def test_odd_channel_3d_convolutions_stay_in_float32():
    """What the CUDA bf16/fp16 path keeps in float32 (run here on the CPU): the 3-D convolutions with a
    channel count that is not a multiple of 8, each computing in float32 with autocast off."""
    net = fold_batchnorm(copy.deepcopy(_model(seed=11)))
    _fuse_conv_epilogues(net)
    wrapped = _keep_in_float32(net)
    channels = sorted((m.module.conv.in_channels, m.module.conv.out_channels) for m in wrapped)
    # the gwc and norm-correlation stems, each hourglass's last upsampling, the cost aggregation
    assert channels == [(1, 1), (1, 8), (16, 1), (16, 1), (20, 8)]
    stem = next(m for m in wrapped if m.module.conv.in_channels == 20)
    x = torch.randn(1, 20, 4, 6, 8)
    expected = stem.module(x)
    net.to(torch.bfloat16)
    for m in wrapped:
        m.float()  # what optimize_for_inference does: these keep float32 weights
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = stem(x.bfloat16())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, expected, rtol=1e-2, atol=1e-2)  # the input was rounded to bfloat16


# ---- CUDA: 3-D convolutions as 2-D ones (run here on the CPU, in float64) --------------------------

_CL3 = torch.channels_last_3d


@pytest.mark.parametrize("slope", [None, 0.1])
@pytest.mark.parametrize("kernel, pack, width", [((1, 5, 5), 4, 16), ((1, 3, 3), 4, 8), ((1, 3, 7), 2, 10),
                                                 ((1, 5, 9), 8, 16), ((1, 1, 5), 4, 4)])
def test_the_width_packed_convolution_is_the_3d_one(kernel, pack, width, slope):
    """On the packed view (pack columns' channels side by side) the 2-D convolution computes the 1 x kh x kw
    3-D one, borders included (widths of one packed column too), NDHWC out whatever the input's layout;
    widths that are no multiple of the pack run the original module."""
    torch.manual_seed(0)
    conv = nn.Conv3d(8, 8, kernel, padding=(0, kernel[1] // 2, kernel[2] // 2)).double()
    module = _ConvEpilogue(conv, slope)
    packed = _WidthPacked(module, pack)
    act = (lambda y: y) if slope is None else nn.LeakyReLU(slope)
    x = torch.randn(2, 8, 3, 5, width, dtype=torch.float64)
    expected = act(conv(x))
    out = packed(x.contiguous(memory_format=_CL3))
    assert out.shape == expected.shape and out.is_contiguous(memory_format=_CL3)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    from_ncdhw = packed(x)
    assert from_ncdhw.is_contiguous(memory_format=_CL3) and torch.equal(from_ncdhw, out)
    odd = torch.randn(1, 8, 2, 3, width + 1, dtype=torch.float64).contiguous(memory_format=_CL3)
    assert torch.equal(packed(odd), module(odd))


def test_width_packing_applies_to_the_8_channel_aggregation_only():
    def epilogue(*args, **kwargs):
        return _ConvEpilogue(nn.Conv3d(*args, **kwargs), None)

    assert _width_packing_applies(epilogue(8, 8, (1, 5, 5), padding=(0, 2, 2)))
    for other in (epilogue(8, 8, (1, 3, 3), padding=(0, 1, 1)), epilogue(16, 16, (1, 5, 5), padding=(0, 2, 2)),
                  epilogue(8, 8, (1, 5, 5), padding=(0, 2, 2), stride=(1, 1, 2)),
                  epilogue(8, 8, (1, 5, 5), padding=(0, 1, 1)), epilogue(8, 8, (3, 5, 5), padding=(1, 2, 2)),
                  _ConvEpilogue(nn.Conv2d(8, 8, 5, padding=2), None), nn.Conv3d(8, 8, (1, 5, 5), padding=(0, 2, 2))):
        assert not _width_packing_applies(other), other


@pytest.mark.parametrize("chunk_slices", [None, 1, 2])  # None: one call a batch item
@pytest.mark.parametrize("layout", [_CL3, torch.contiguous_format])  # CUDA's cost volumes are NCDHW
@pytest.mark.parametrize("depth", [1, 5])
@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("channels", [(20, 8), (24, 8), (3, 2)])
def test_the_depth_unrolled_winograd_is_the_3d_convolution(channels, residual, depth, layout, chunk_slices,
                                                           monkeypatch):
    """Every depth tap lands on its neighbour slice, across chunk borders too, and nothing past the ends."""
    torch.manual_seed(1)
    c, o = channels
    if chunk_slices is not None:
        monkeypatch.setattr(dcvsmnet.fast, "_DEPTH_UNROLL_CHUNK_ELEMENTS", chunk_slices * 6 * 10 * (c + 3 * o))
    x = torch.randn(2, c, depth, 6, 10, dtype=torch.float64).contiguous(memory_format=layout)
    weight, bias = torch.randn(o, c, 3, 3, 3, dtype=torch.float64), torch.randn(o, dtype=torch.float64)
    shortcut = torch.randn(2, o, depth, 6, 10, dtype=torch.float64).contiguous(memory_format=_CL3) if residual else None
    expected = F.conv3d(x, weight, bias, padding=1) + (0 if shortcut is None else shortcut)
    out = _depth_unrolled_winograd(x, weight, bias, shortcut, 0.2)
    assert out.is_contiguous(memory_format=_CL3)
    torch.testing.assert_close(out, F.leaky_relu(expected, 0.2), rtol=0, atol=1e-10)


def test_depth_unrolling_applies_to_same_size_3x3x3_convolutions_that_narrow_the_channels():
    assert _depth_unroll_applies(nn.Conv3d(20, 8, 3, padding=1))
    assert _depth_unroll_applies(nn.Conv3d(24, 8, 3, padding=1))
    for other in (nn.Conv3d(1, 8, 3, padding=1), nn.Conv3d(8, 16, 3, padding=1), nn.Conv3d(8, 8, 3, padding=1),
                  nn.Conv3d(20, 8, 3, padding=1, bias=False),
                  nn.Conv3d(20, 8, 3, stride=2, padding=1), nn.Conv3d(20, 8, (1, 3, 3), padding=(0, 1, 1)),
                  nn.Conv3d(20, 8, 3, padding=2, dilation=2), nn.Conv2d(20, 8, 3, padding=1)):
        assert not _depth_unroll_applies(other), other


# ---- the fast network against the eager one --------------------------------------------------------

@pytest.mark.parametrize("variant, size", [("gwc_and_norm_correlation", (64, 128)),
                                           ("gwc_subtract_and_concat", (32, 64))])
def test_fast_float64_matches_eager(variant, size):
    """Folding, batched views, channels-last and the fused ops (vs the authors' loops) change only
    rounding: in float64 the disparities agree to ~1e-12."""
    model = _model(seed=1, variant=variant).double()
    left, right = (t.double() for t in _images(1, *size, seed=2))
    fast = optimize_for_inference(model, dtype=torch.float64)
    out = fast(left, right)
    assert out.dtype == torch.float64 and out.shape == (1, *size)
    torch.testing.assert_close(out, _eager(model, left, right), rtol=0, atol=1e-9)


@pytest.mark.parametrize("variant", ["gwc_and_norm_correlation", "gwc_subtract_and_concat"])
def test_the_cuda_rewrites_compose(variant):
    """The sequence of rewrites the CUDA path applies (epilogues, phase convolutions, channels-last),
    run here on the CPU in float64: the eager network's disparity to ~1e-12."""
    model = _model(seed=12, variant=variant).double()
    left, right = (t.double() for t in _images(1, 64, 128, seed=13))
    net = copy.deepcopy(model)
    _transform(net, "cuda", torch.float64, channels_last=True)
    assert any(isinstance(m, _PhaseShuffle) for m in net.modules())
    assert sum(isinstance(m, _WidthPacked) for m in net.modules()) == len(net.branches)  # each branch's aggregation
    assert not any(isinstance(m, _OneDNNConvAct) for m in net.modules())
    left, right = (t.contiguous(memory_format=torch.channels_last) for t in (left, right))
    torch.testing.assert_close(_eager(net, left, right), _eager(model, left, right), rtol=0, atol=1e-9)


@pytest.fixture
def conv_precision():
    """Sets cuDNN's float32 convolution precision ("tf32" or "ieee") for the test, restored after."""
    conv = torch.backends.cudnn.conv
    before = conv.fp32_precision

    def set_to(value: str) -> None:
        conv.fp32_precision = value

    yield set_to
    conv.fp32_precision = before


def test_the_cuda_float32_rewrites_use_winograd_only_with_tf32_off(monkeypatch, conv_precision):
    """The CUDA float32 sequence, run here on the CPU: its 57 same-size 3x3 convolutions (and, on large
    volumes, its gwc stem) go to conv3x3_winograd while cuDNN's float32 convolutions are IEEE, to cuDNN
    (here: the CPU's) while TF32 is on, and either way the disparity is the eager network's up to float32
    rounding. With DCVSM_CUDA_WINOGRAD=0, and in NCHW, none goes to it."""
    model = _model(seed=24)
    left, right = (t.contiguous(memory_format=torch.channels_last) for t in _images(1, 64, 128, seed=25))
    monkeypatch.setenv("DCVSM_CUDA_WINOGRAD", "0")
    off = copy.deepcopy(model)
    _transform(off, "cuda", torch.float32, channels_last=True)
    assert not any(m.winograd for m in off.modules() if isinstance(m, _ConvEpilogue))
    monkeypatch.delenv("DCVSM_CUDA_WINOGRAD")  # the default
    net = copy.deepcopy(model)
    _transform(net, "cuda", torch.float32, channels_last=True)
    assert sum(m.winograd for m in net.modules() if isinstance(m, _ConvEpilogue)) == 57
    calls = []
    winograd = dcvsmnet.fast.dcvsm_ext.conv3x3_winograd
    monkeypatch.setattr(dcvsmnet.fast.dcvsm_ext, "conv3x3_winograd", lambda *a: calls.append(1) or winograd(*a))
    expected = _eager(model, left, right)
    for precision, winograd_calls in (("tf32", 0), ("ieee", 57)):
        conv_precision(precision)
        calls.clear()
        error = (_eager(net, left, right) - expected).abs()
        assert len(calls) == winograd_calls
        assert error.median() < 1e-5 and (error < 1e-4).float().mean() > 0.99, (precision, error.median())
    # The gwc stem (20 -> 8) runs depth-unrolled on conv3x3_winograd, one call, only with TF32 off and on
    # volumes of _DEPTH_UNROLL_MIN_VOXELS or more: not at this size, with the threshold lowered yes.
    unrolled = sum(m.depth_unrolled for m in net.modules() if isinstance(m, _ConvEpilogue))
    assert unrolled == 1
    monkeypatch.setattr(dcvsmnet.fast, "_DEPTH_UNROLL_MIN_VOXELS", 0)
    for precision, winograd_calls in (("tf32", 0), ("ieee", 57 + unrolled)):
        conv_precision(precision)
        calls.clear()
        error = (_eager(net, left, right) - expected).abs()
        assert len(calls) == winograd_calls
        assert error.median() < 1e-5 and (error < 1e-4).float().mean() > 0.99, (precision, error.median())
    assert not any(m.depth_unrolled for m in off.modules() if isinstance(m, _ConvEpilogue))
    nchw = copy.deepcopy(model)
    _transform(nchw, "cuda", torch.float32, channels_last=False)
    assert not any(m.winograd or m.depth_unrolled for m in nchw.modules() if isinstance(m, _ConvEpilogue))


@pytest.mark.parametrize("value, on", [(None, True), ("1", True), ("", True), ("0", False), ("false", False),
                                       (" Off ", False), ("NO", False)])
def test_the_cuda_winograd_switch(monkeypatch, value, on):
    if value is None:
        monkeypatch.delenv("DCVSM_CUDA_WINOGRAD", raising=False)
    else:
        monkeypatch.setenv("DCVSM_CUDA_WINOGRAD", value)
    assert dcvsmnet.fast._cuda_winograd_enabled() is on


def test_the_cuda_bfloat16_rewrites_keep_three_convolutions_in_float32():
    """The module tree the CUDA bf16 path builds (built here on the CPU, not run): the transposed
    16 -> 1 convolutions are plain phase ones by then, so only the two stems (20 -> 8, 1 -> 8) and the
    1 -> 1 cost aggregation are left in float32, with float32 weights; everything else is bfloat16."""
    net = copy.deepcopy(_model(seed=14))
    _transform(net, "cuda", torch.bfloat16, channels_last=True)
    kept = [m for m in net.modules() if isinstance(m, _InFloat32)]
    assert sorted((m.module.conv.in_channels, m.module.conv.out_channels) for m in kept) == [(1, 1), (1, 8), (20, 8)]
    in_float32 = {id(p) for m in kept for p in m.parameters()}
    assert all(p.dtype == torch.float32 for m in kept for p in m.parameters())
    assert all(p.dtype == torch.bfloat16 for p in net.parameters() if id(p) not in in_float32)


def test_fast_float32_matches_eager():
    model = _model(seed=3)
    left, right = _images(1, 64, 128, seed=4)
    out = optimize_for_inference(model)(left, right)
    assert out.dtype == torch.float32 and out.shape == (1, 64, 128)
    error = (out - _eager(model, left, right)).abs()
    # oneDNN sums in another order; a flipped top-2 choice at a near-tie is allowed at a few pixels.
    assert error.median() < 1e-5 and (error < 1e-4).float().mean() > 0.99, (error.median(), error.max())


@requires_cpu_bfloat16
def test_bfloat16_is_close_to_float64():
    model = _model(seed=5)
    left, right = _images(1, 64, 128, seed=6)
    truth = _eager(copy.deepcopy(model).double(), left.double(), right.double())
    out = optimize_for_inference(model, dtype=torch.bfloat16)(left, right)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    error = (out.double() - truth).abs()
    # Measured: median 0.4-0.8 px, 90th percentile 2.5-3.3 px (autocast of the eager network: 0.8-1.4
    # and 2.5-3.6); another random network is 5-13 px away (median).
    assert error.median() < 1.5 and error.quantile(0.9) < 5, (error.median(), error.quantile(0.9))


def test_batch_views_equal_two_calls():
    model = _model(seed=7).double()
    left, right = (t.double() for t in _images(2, 32, 64, seed=8))
    separate = _eager(model, left, right)
    model.batch_views = True
    torch.testing.assert_close(_eager(model, left, right), separate, rtol=0, atol=1e-12)
    # In train mode the flag is ignored: BatchNorm must see each view's own batch statistics.
    model.train()
    with torch.no_grad():
        batched = model(left, right)
        model.batch_views = False
        for a, b in zip(batched, model(left, right)):
            assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, pytest.param(torch.bfloat16, marks=requires_cpu_bfloat16)])
def test_the_model_passed_in_is_untouched(dtype):
    model = _model(seed=9)
    left, right = _images(1, 32, 64, seed=10)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    before = _eager(model, left, right)
    ops, n_modules = model.ops, len(list(model.modules()))
    fast = optimize_for_inference(model, dtype=dtype)
    fast(left, right)
    assert model.state_dict().keys() == state.keys()
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert model.ops is ops and len(list(model.modules())) == n_modules
    assert not model.batch_views and not model.onednn and not model.training
    assert all(p.requires_grad and p.dtype == torch.float32 and p.is_contiguous() for p in model.parameters())
    assert torch.equal(_eager(model, left, right), before)


def test_the_fast_network_is_transformed(small_model):
    fast = optimize_for_inference(small_model)
    net = fast.net
    # `dcvsm eval --fast` and `evaluate` read the variant and the disparity range from it.
    assert fast.config == small_model.config and _as_predictor(fast)[1] == small_model.config.max_disp
    assert isinstance(fast, FastDCVSMNet) and net.ops.name == "ext" and net.batch_views and net.onednn
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules())
    assert all(m.bias is not None for m in net.modules() if isinstance(m, nn.modules.conv._ConvNd)
               and m not in _bare_convs(net))
    assert all(m.inplace for m in net.modules() if isinstance(m, (nn.LeakyReLU, nn.ReLU)))
    # Each hourglass's 16 -> 1 transposed convolution is a plain one whose phases are interleaved.
    assert sum(isinstance(m, _PhaseShuffle) for m in net.modules()) == len(net.branches)
    # CPU: every plain convolution with its activation is one call, Winograd's for the same-size 3x3 2-D
    # ones (float32), oneDNN's for the others; the other transposed ones stay.
    plain = [m for m in small_model.modules() if isinstance(m, ConvBnAct) and not m.conv.transposed]
    same_size_3x3 = [m for m in plain if m.conv.weight.dim() == 4 and m.conv.kernel_size == (3, 3)
                     and m.conv.stride == (1, 1) and m.conv.padding == m.conv.dilation]
    assert len(plain) > 90 and len(same_size_3x3) == 57
    winograd = [m for m in net.modules() if isinstance(m, _WinogradConvAct)]
    assert len(winograd) == len(same_size_3x3)
    assert sum(isinstance(m, _OneDNNConvAct) for m in net.modules()) == len(plain) - len(winograd) + len(net.branches)
    # Every residual sum is inside its block's second convolution.
    blocks = sum(isinstance(m, ResidualBlock) for m in small_model.modules())
    assert blocks == 25 and sum(isinstance(m, _FusedResidualBlock) for m in net.modules()) == blocks
    assert not any(isinstance(m, ResidualBlock) for m in net.modules())
    assert all(m.conv.transposed for m in net.modules() if isinstance(m, ConvBnAct))
    for p in net.parameters():
        assert not p.requires_grad
        if p.dim() in (4, 5):
            fmt = torch.channels_last if p.dim() == 4 else torch.channels_last_3d
            assert p.is_contiguous(memory_format=fmt)


def _bare_convs(net: DCVSMNet) -> set:
    """The convolutions that have no BatchNorm in the network: they keep bias=None (or their own bias)."""
    bare = {net.features.compress[1], net.context.up_1}
    for branch in net.branches:
        bare.add(branch.hourglass.up[2][0].conv)  # the phase convolution of the 16 -> 1 transposed one
        for c in branch.hourglass.coupling:
            bare.update((c.lower[1], c.fuse[2]))
    return bare


def test_caller_autocast_does_not_change_float32(small_model):
    left, right = _images(1, 32, 64, seed=13)
    fast = optimize_for_inference(small_model)
    plain = fast(left, right)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.equal(fast(left, right), plain)


def test_predict_with_the_fast_model():
    """Images of any size (padded to 32 inside), numpy in and out, as with the eager network."""
    model = _model(seed=14).double()
    g = np.random.default_rng(15)
    left, right = (g.integers(0, 256, (40, 70, 3), dtype=np.uint8) for _ in range(2))
    expected = dcvsmnet.predict(model, left, right)
    got = dcvsmnet.predict(optimize_for_inference(model, dtype=torch.float64), left, right)
    assert isinstance(got, np.ndarray) and got.shape == (40, 70) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)  # float32 output of both


def test_the_fast_model_is_inference_only(small_model):
    """It stays in eval mode: .train() warns, and a parent module's .train() (a frozen teacher in a
    model being trained) goes through."""
    fast = optimize_for_inference(small_model)
    with pytest.warns(UserWarning, match="inference only"):
        assert fast.train() is fast
    assert not fast.training and fast.eval() is fast and not fast.training
    parent = torch.nn.Sequential(torch.nn.Linear(1, 1), fast)
    with pytest.warns(UserWarning, match="inference only"):
        parent.train()
    assert parent.training and parent[0].training and not fast.training


def test_the_fast_output_is_an_ordinary_tensor_and_the_model_saves(small_model, tmp_path):
    """As DCVSMNet's: the output may be changed in place (not an inference-mode tensor); torch.save and
    deepcopy of the fast model work, and the copies give the same disparities."""
    import copy

    fast = optimize_for_inference(small_model)
    left, right = torch.randn(2, 1, 3, 64, 96, generator=torch.Generator().manual_seed(3))
    out = fast(left, right)
    assert not out.is_inference()
    expected = out.clone()
    out.clamp_(max=1.0)  # in place
    torch.save(fast, tmp_path / "fast.pt")
    for other in (torch.load(tmp_path / "fast.pt", weights_only=False), copy.deepcopy(fast)):
        torch.testing.assert_close(other(left, right), expected, rtol=0, atol=0)


def test_cudnn_autotuning_is_given_back_by_the_last_of_overlapping_calls(monkeypatch):
    """The flag is the process's; two threads' calls overlap as first-in, first-out: it stays set until
    the last leaves and then has the value the application gave it."""
    from dcvsmnet.fast import _cudnn_benchmark

    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    first, second = _cudnn_benchmark(), _cudnn_benchmark()
    first.__enter__()
    second.__enter__()
    assert torch.backends.cudnn.benchmark
    first.__exit__(None, None, None)
    assert torch.backends.cudnn.benchmark  # the second call still runs
    second.__exit__(None, None, None)
    assert torch.backends.cudnn.benchmark is False


@pytest.mark.parametrize("kwargs, match", [
    (dict(dtype=torch.int8), "dtype must be one of"),
    (dict(dtype=torch.float16), "float16 needs a model on a CUDA device"),
    (dict(height=64), "height and width go together"),
    (dict(height=64, width=100), "width must be a positive multiple of 32, got 100"),
    (dict(height=0, width=64), "height must be a positive multiple of 32"),
    (dict(height=64, width=64, batch_size=0), "batch_size must be a positive int, got 0"),
    (dict(batch_size=2), "batch_size needs height and width"),
    (dict(cuda_graphs="yes"), "cuda_graphs must be a bool"),
    (dict(max_graphs=-1), "max_graphs must be an int >= 0"),
])
def test_optimize_rejects_bad_arguments(small_model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        optimize_for_inference(small_model, **kwargs)


def test_optimize_rejects_bfloat16_where_the_cpu_has_none(small_model, monkeypatch):
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    assert not bfloat16_supported("cpu")
    with pytest.raises(ValueError, match="this CPU has no bfloat16 convolutions .*use torch.float32"):
        optimize_for_inference(small_model, dtype=torch.bfloat16)


@pytest.mark.skipif(torch.cuda.is_available(), reason="what a machine without CUDA answers")
def test_bfloat16_supported_is_false_for_cuda_without_a_gpu():
    assert bfloat16_supported("cuda") is False and bfloat16_supported("cuda:1") is False


def test_optimize_rejects_other_modules(small_model):
    with pytest.raises(ValueError, match="model must be a DCVSMNet, got Conv2d"):
        optimize_for_inference(nn.Conv2d(3, 3, 1))
    fast = optimize_for_inference(small_model)
    with pytest.raises(ValueError, match="got FastDCVSMNet"):
        optimize_for_inference(fast)


@pytest.mark.parametrize("left, right, match", [
    (torch.zeros(1, 3, 32, 64, dtype=torch.uint8), torch.zeros(1, 3, 32, 64, dtype=torch.uint8), "floating"),
    (torch.zeros(1, 3, 32, 64), torch.zeros(1, 3, 32, 64, device="meta"), "share dtype and device"),
    (torch.zeros(1, 3, 32, 64, device="meta"), torch.zeros(1, 3, 32, 64, device="meta"),
     "the images must be on the model's device cpu, got meta"),
    (torch.zeros(1, 3, 32, 48), torch.zeros(1, 3, 32, 48), "multiples of 32"),
    (torch.zeros(1, 3, 32, 64), torch.zeros(1, 3, 32, 96), "same shape"),
])
def test_forward_rejects_bad_images(small_model, left, right, match):
    fast = optimize_for_inference(small_model)
    with pytest.raises(ValueError, match=match):
        fast(left, right)


# ---- CUDA graphs (skipped without a GPU) -----------------------------------------------------------

@pytest.fixture
def no_tf32():
    """float32 convolutions in full precision (TF32 would move every cost by ~1e-3)."""
    before = torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = before


@pytest.mark.parametrize("device", CUDA)
def test_cuda_2d_forms_of_3d_convolutions(device, no_tf32):
    """On the card, in IEEE float32: the width-packed aggregation and the depth-unrolled Winograd against
    cuDNN's 3-D convolution; the packed one under bf16 autocast too, loosely."""
    torch.manual_seed(2)
    conv = nn.Conv3d(8, 8, (1, 5, 5), padding=(0, 2, 2)).to(device)
    packed = _WidthPacked(_ConvEpilogue(conv, 0.01))
    x = torch.randn(1, 8, 12, 24, 80, device=device).contiguous(memory_format=_CL3)
    expected = F.leaky_relu(conv(x), 0.01)
    torch.testing.assert_close(packed(x), expected, rtol=1e-5, atol=1e-5)
    with torch.autocast(device, dtype=torch.bfloat16):
        torch.testing.assert_close(packed(x).float(), expected, rtol=2e-2, atol=2e-2)
    # Winograd's float32 bound, as in tests/test_ops_winograd.py: 2e-5 of the convolution's largest value
    for (c, o), layout in (((20, 8), torch.contiguous_format), ((24, 8), _CL3)):  # the gwc volume is NCDHW
        x = torch.randn(1, c, 12, 24, 80, device=device).contiguous(memory_format=layout)
        weight, bias = torch.randn(o, c, 3, 3, 3, device=device) / (27 * c) ** 0.5, torch.randn(o, device=device)
        out = _depth_unrolled_winograd(x, weight, bias, None, None)
        exact = F.conv3d(x.double(), weight.double(), None, padding=1)
        assert (out - bias.view(-1, 1, 1, 1) - exact).abs().max() / exact.abs().max() < 2e-5, (c, o)


@pytest.mark.parametrize("unroll_all", [False, True])
@pytest.mark.parametrize("device", CUDA)
def test_cuda_graph_replays_the_eager_fast_path(device, no_tf32, unroll_all, monkeypatch):
    """With TF32 off; with unroll_all the gwc stem runs depth-unrolled even on these small volumes."""
    if unroll_all:
        monkeypatch.setattr(dcvsmnet.fast, "_DEPTH_UNROLL_MIN_VOXELS", 0)
    model = _model(seed=20, device=device)
    fast = optimize_for_inference(model, height=64, width=128)
    assert fast.graph_shapes == [(1, 3, 64, 128)]  # captured by optimize_for_inference
    for seed in (21, 22):  # fresh inputs each call: the graph must read them, not the captured ones
        left, right = (t.to(device) for t in _images(1, 64, 128, seed=seed))
        replayed = fast(left, right)
        fast.cuda_graphs = False
        eager = fast(left, right)
        fast.cuda_graphs = True
        torch.testing.assert_close(replayed, eager, rtol=0, atol=1e-4)
    error = (replayed - _eager(model, left, right)).abs()
    assert error.median() < 1e-4 and (error < 1e-3).float().mean() > 0.99


@pytest.mark.parametrize("device", CUDA)
def test_cuda_graph_cache(device):
    fast = optimize_for_inference(_model(seed=23, device=device), max_graphs=2)
    images = {s: torch.randn(s, device=device) for s in [(1, 3, 32, 64), (2, 3, 32, 64), (1, 3, 64, 64)]}
    outputs = {s: fast(x, x) for s, x in images.items()}
    assert fast.graph_shapes == [(1, 3, 32, 64), (2, 3, 32, 64)]  # the third shape ran eagerly
    for s, x in images.items():
        assert outputs[s].shape == (s[0], *s[2:])
        torch.testing.assert_close(fast(x, x), outputs[s], rtol=0, atol=1e-4)
    tf32 = torch.backends.cudnn.allow_tf32
    try:
        torch.backends.cudnn.allow_tf32 = not tf32  # another precision: the old graph would replay old kernels
        fast(images[(1, 3, 32, 64)], images[(1, 3, 32, 64)])
        assert len(fast._graphs) == 2  # full: ran eagerly
    finally:
        torch.backends.cudnn.allow_tf32 = tf32
    fast.float()  # a .to() that moves nothing keeps them (test_inputs_that_require_grad_and_moves_that_move_nothing)
    assert fast.graph_shapes == [(1, 3, 32, 64), (2, 3, 32, 64)]
    fast.double()  # a move of the weights drops them
    assert fast.graph_shapes == []


@pytest.mark.parametrize("device", CUDA)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_cuda_low_precision_and_predict(device, dtype):
    model = _model(seed=24, device=device)
    left, right = (t.to(device) for t in _images(1, 64, 128, seed=25))
    truth = _eager(copy.deepcopy(model).double(), left.double(), right.double())
    fast = optimize_for_inference(model, dtype=dtype)
    # the two stems and the 1 -> 1 aggregation (test_the_cuda_bfloat16_rewrites_keep_three_convolutions_in_float32)
    assert len([m for m in fast.net.modules() if isinstance(m, _InFloat32)]) == 3
    out = fast(left, right)
    assert out.dtype == torch.float32 and fast.graph_shapes == [(1, 3, 64, 128)]
    error = (out.double() - truth).abs()
    assert error.median() < 1.5 and error.quantile(0.9) < 5, (error.median(), error.quantile(0.9))
    image = torch.rand(3, 50, 100, device=device)
    assert dcvsmnet.predict(fast, image, image).shape == (50, 100)
    # predict hands over images in the weights' dtype, float32 came first: one graph serves both
    assert fast.graph_shapes == [(1, 3, 64, 128)]


@pytest.fixture
def deterministic_cudnn():
    """cuDNN's deterministic algorithms only, so that replays can be compared bit for bit: transposed
    convolutions run as cuDNN's backward-data, whose fastest algorithms may add in any order."""
    before = torch.backends.cudnn.deterministic
    torch.backends.cudnn.deterministic = True
    yield
    torch.backends.cudnn.deterministic = before


@pytest.mark.parametrize("device", CUDA)
def test_cuda_graph_replays_on_two_streams_in_turn(device, deterministic_cudnn):
    """Calls on two streams, alternating, without waiting in between: each replay must wait for the
    previous one's copy-out (an event), else it overwrites the graph's inputs while they are read."""
    fast = optimize_for_inference(_model(seed=5, max_disp=32, device=device))
    pairs = [tuple(t.to(device) for t in _images(1, 32, 64, seed=seed)) for seed in (6, 7)]
    expected = [fast(*pair) for pair in pairs]
    assert not torch.equal(*expected) and fast.graph_shapes == [(1, 3, 32, 64)]
    streams = [torch.cuda.Stream(), torch.cuda.Stream()]
    torch.cuda.synchronize()
    outputs = []
    for i in range(8):
        with torch.cuda.stream(streams[i % 2]):
            outputs.append(fast(*pairs[i % 2]))
    torch.cuda.synchronize()
    for i, out in enumerate(outputs):
        assert torch.equal(out, expected[i % 2]), (i, (out - expected[i % 2]).abs().max().item())


def test_inputs_that_require_grad_and_moves_that_move_nothing():
    """The output has no gradient, so images that require grad are refused (not silently cut off);
    a .to() that leaves the weights where they are keeps the captured graphs (a stand-in entry here)."""
    fast = optimize_for_inference(_model(seed=3, max_disp=32))
    left, right = _images(1, 32, 64, seed=4)
    with pytest.raises(ValueError, match="runs without autograd .*differentiate the original DCVSMNet"):
        fast(left.requires_grad_(True), right)
    with torch.no_grad():
        assert fast(left, right).shape == (1, 32, 64)
    fast._graphs[("stand-in",)] = None
    fast.to("cpu").float()
    assert ("stand-in",) in fast._graphs
    fast.double()
    assert fast._graphs == {}


@pytest.mark.parametrize("device", devices())
def test_compile_matches_the_eager_fast_path(device, no_tf32):
    """compile=True (opt-in; inductor fuses the bias adds, activations and residual sums), inside
    the CUDA graph on a GPU. The default variant: its norm-correlation stem (one input channel) once
    failed inductor's stride check on the CPU. It comes last, as the slowest (about 20 s on the CPU)."""
    model = _model(seed=26, max_disp=32, device=device)
    left, right = (t.to(device) for t in _images(1, 32, 64, seed=27))
    fast = optimize_for_inference(model, compile=True)
    torch.testing.assert_close(fast(left, right), optimize_for_inference(model)(left, right), rtol=0, atol=1e-4)
    assert fast.graph_shapes == ([(1, 3, 32, 64)] if device == "cuda" else [])
