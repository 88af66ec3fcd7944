"""The fast inference path: `optimize_for_inference(model)` -> a module that computes the same disparity.

What it changes, in a deep copy (the model passed in is left as it is):
- BatchNorm folded into the convolution before it (eval statistics), so no normalisation kernels run;
- the fused ops of `dcvsm_ext` (`ops="ext"`) instead of the authors' Python loops;
- left and right through the feature extractor as one batch (`DCVSMNet.batch_views`);
- channels-last weights and inputs (NHWC / NDHWC end to end: cuDNN and oneDNN run their native
  layout and no tensor is transposed around a convolution), in-place activations;
- CUDA: cuDNN autotuning, and one CUDA graph per input shape, captured on the first call of that shape
  (launch overhead gone); each convolution's bias, activation and residual sum in one pass
  (`dcvsm_ext.conv_epilogue`); CPU: every convolution on oneDNN (`DCVSMNet.use_onednn`), with its bias
  and activation applied inside the oneDNN call, except in float32 the same-size 3x3 2-D ones, which run
  by Winograd's algorithm (`dcvsm_ext.conv3x3_winograd`, a quarter of the multiply-adds); the same on
  CUDA in float32 while TF32 is off for convolutions (IEEE float32 convolutions are compute-bound; with
  TF32 on, cuDNN's tensor-core kernels are faster; DCVSM_CUDA_WINOGRAD=0 in the environment keeps them
  on cuDNN);
- each hourglass's 16 -> 1 transposed convolution as an equivalent plain one (`_phase_conv`);
- CUDA: each cost branch's 1x5x5 8 -> 8 aggregation as a 2-D convolution of 32 channels on the same
  bytes (`_WidthPacked`), and in IEEE float32 the cost volumes' 3x3x3 stems that narrow the channels
  (20 or 24 -> 8), on large volumes, as 2-D Winograd ones over their depth taps
  (`_depth_unrolled_winograd`);
- optionally bfloat16 (CUDA and CPU with AMX / avx512-bf16) or float16 (CUDA) convolutions under
  autocast, with the top-k regression and the upsampling kept in float32; on CUDA the odd-channel
  3-D convolutions in float32 too.

In float32 it computes the eager network's disparity up to float32 rounding; in float64 to ~1e-12.
Rounding can still flip a top-2 choice where two costs are nearly equal (random weights have many
such pixels, trained ones few).
"""

from __future__ import annotations

import contextlib
import copy
import os
import threading
import warnings

import torch
import torch.nn.functional as F
from torch import nn

import dcvsm_ext

from .backend import get_ops
from .blocks import Conv3d, ConvBnAct, ResidualBlock
from .model import INPUT_STRIDE, DCVSMNet, _check_images, channels_last_format, check_size, to_channels_last

DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)
_LOW_PRECISION = (torch.bfloat16, torch.float16)


# ---- BatchNorm folding ----------------------------------------------------------------------------

def fold_batchnorm(module: nn.Module) -> nn.Module:
    """In place: every BatchNorm that directly follows a convolution (plain or transposed) inside an
    nn.Sequential is folded into that convolution's weight and bias with its running statistics,
    and removed. For eval mode only. Returns `module`.

    bn(conv(x)) = conv'(x) with w' = w * s, b' = (b - mean) * s + beta, s = gamma / sqrt(var + eps),
    s along the output channels (dim 0 of a conv weight [out, in/g, ...], dim 1 of a transposed
    conv weight [in, out/g, ...]).
    """
    for seq in list(module.modules()):
        if not isinstance(seq, nn.Sequential):
            continue
        names = list(seq._modules)
        for prev, name in zip(names, names[1:]):
            conv, bn = seq._modules.get(prev), seq._modules[name]  # prev is gone if it was a folded bn
            if isinstance(conv, nn.modules.conv._ConvNd) and _foldable(bn):
                _fold_into(conv, bn)
                del seq._modules[name]
    return module


def _foldable(bn) -> bool:
    # Without running statistics BatchNorm normalises by the batch even in eval mode: nothing to fold.
    return isinstance(bn, nn.modules.batchnorm._BatchNorm) and bn.running_mean is not None


@torch.no_grad()
def _fold_into(conv: nn.modules.conv._ConvNd, bn: nn.modules.batchnorm._BatchNorm) -> None:
    assert bn.num_features == conv.out_channels, (conv, bn)
    f64 = dict(dtype=torch.float64)
    scale = bn.running_var.to(**f64).add(bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.to(**f64)
    shift = -bn.running_mean.to(**f64) * scale
    if bn.bias is not None:
        shift = shift + bn.bias.to(**f64)
    weight = conv.weight.to(**f64)
    k = weight.dim() - 2
    if conv.transposed:
        g = conv.groups
        folded = (weight.reshape(g, -1, conv.out_channels // g, *weight.shape[2:])
                  * scale.reshape(g, 1, -1, *(1,) * k)).reshape(weight.shape)
    else:
        folded = weight * scale.reshape(-1, 1, *(1,) * k)
    bias = shift if conv.bias is None else conv.bias.to(**f64) * scale + shift
    conv.weight = nn.Parameter(folded.to(conv.weight.dtype), requires_grad=False)
    conv.bias = nn.Parameter(bias.to(conv.weight.dtype), requires_grad=False)


def _replace_children(net: nn.Module, replacement) -> list[nn.Module]:
    """In place: every module inside `net` for which replacement(module) returns a module (not None) is
    replaced by it, in its parent; returns the new modules. What each rewrite below is built on."""
    new = []
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            module = replacement(child)
            if module is not None:
                setattr(parent, name, module)
                new.append(module)
    return new


# ---- transposed 3-D convolutions with few output channels as plain convolutions ------------------

# One dimension of a transposed convolution with kernel 4, stride 2, padding 1: output 2m + a (phase a)
# is x[m-1] w[3] + x[m] w[1] for a = 0 and x[m] w[2] + x[m+1] w[0] for a = 1, i.e. a plain 3-tap
# correlation (padding 1) of x with v_a[t] = w[3 + a - 2t] (0 where that is outside 0..3).
# _PHASE_TAPS[a, t, k] = 1 where k = 3 + a - 2t.
_PHASE_TAPS = torch.zeros(2, 3, 4, dtype=torch.float64)
for _a in range(2):
    for _t in range(3):
        if 0 <= 3 + _a - 2 * _t <= 3:
            _PHASE_TAPS[_a, _t, 3 + _a - 2 * _t] = 1


def _is_phase_decomposable(conv: nn.Module | None) -> bool:
    """A transposed convolution that `_phase_conv` can rewrite (the hourglasses' upsampling shape)."""
    if not isinstance(conv, nn.modules.conv._ConvTransposeNd):
        return False
    k = conv.weight.dim() - 2
    return (conv.kernel_size == (4,) * k and conv.stride == (2,) * k and conv.padding == (1,) * k
            and conv.output_padding == (0,) * k and conv.dilation == (1,) * k and conv.groups == 1
            and conv.padding_mode == "zeros")


@torch.no_grad()
def _conv_holding(conv_cls: type, weight: torch.Tensor, bias: torch.Tensor | None, padding,
                  like: torch.Tensor) -> nn.modules.conv._ConvNd:
    """A new `conv_cls` (stride 1) whose weight [C_out, C_in, k...] and bias are these, on `like`'s
    device and in its dtype: how the rewrites below make the plain convolutions they compute. skip_init:
    no random initialisation first (it would advance the caller's RNG)."""
    conv = torch.nn.utils.skip_init(conv_cls, weight.shape[1], weight.shape[0], tuple(weight.shape[2:]),
                                    padding=padding, bias=bias is not None, device=like.device, dtype=like.dtype)
    conv.weight.copy_(weight)
    if bias is not None:
        conv.bias.copy_(bias)
    return conv


@torch.no_grad()
def _phase_conv(conv: nn.modules.conv._ConvTransposeNd) -> nn.modules.conv._ConvNd:
    """The plain convolution (kernel 3, padding 1) with C_out * 2^k output channels, channel
    c * 2^k + phase, whose phases `_PhaseShuffle` interleaves into `conv`'s output (k spatial dims)."""
    weight = conv.weight.detach().to("cpu", torch.float64)  # [C_in, C_out, 4, ...]; folded on the CPU
    c_in, c_out, k = weight.shape[0], weight.shape[1], weight.dim() - 2
    spatial = "xyz"[:k]
    phases, taps = "abc"[:k], "tuv"[:k]
    # W'[o, a.., i, t..] = w[i, o, k..] * prod_d TAPS[a_d, t_d, k_d]
    terms = [f"io{spatial}"] + [f"{phases[d]}{taps[d]}{spatial[d]}" for d in range(k)]
    folded = torch.einsum(",".join(terms) + f"->o{phases}i{taps}", weight, *[_PHASE_TAPS] * k)
    bias = None if conv.bias is None else conv.bias.repeat_interleave(2 ** k)
    return _conv_holding({2: nn.Conv2d, 3: Conv3d}[k], folded.reshape(c_out * 2 ** k, c_in, *(3,) * k), bias, 1,
                         conv.weight)


def _layout_of(x: torch.Tensor) -> torch.memory_format:
    """x's memory format: channels-last (2-D or 3-D) when x is stored so and not also contiguous."""
    channels_last = channels_last_format(x.dim())
    if channels_last is not None and x.is_contiguous(memory_format=channels_last) and not x.is_contiguous():
        return channels_last
    return torch.contiguous_format


class _PhaseShuffle(nn.Module):
    """Interleaves the phases of a `_phase_conv` output, in the input's memory format:
    Tensor[B, C * 2^k, S_1.., S_k] (channel c * 2^k + phase) -> Tensor[B, C, 2 S_1.., 2 S_k]."""

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        k = y.dim() - 2
        b, c, size = y.shape[0], y.shape[1] >> k, y.shape[2:]
        out = torch.empty((b, c, *(2 * s for s in size)), dtype=y.dtype, device=y.device,
                          memory_format=_layout_of(y))
        # out[b, c, 2 m_1 + a_1, ...] = y[b, c * 2^k + (a_1, ..), m_1, ...]: one strided copy
        interleaved = out.view(b, c, *(n for s in size for n in (s, 2)))
        order = [0, 1, *(j for d in range(k) for j in (2 + k + d, 2 + d))]
        interleaved.copy_(y.view(b, c, *(2,) * k, *size).permute(order))
        return out


def _rewrite_transposed_convolutions(net: nn.Module) -> None:
    """In place: every folded 3-D ConvBnAct whose transposed convolution has an output channel count
    that is not a multiple of 8 (each hourglass's last 16 -> 1 upsampling) becomes the equivalent
    plain convolution (`_phase_conv`, same activation: it commutes with the interleave) followed by
    `_PhaseShuffle`. cuDNN runs that transposed convolution in slow generic kernels (0.24 ms a call at
    384x1248 on an H200 in float32, and none on tensor cores in bf16), while the plain one has
    8 output channels; the later passes fuse it like any other convolution."""
    def rewritten(child):
        conv = child._modules.get("conv") if isinstance(child, ConvBnAct) else None
        if not (_is_phase_decomposable(conv) and "bn" not in child._modules and conv.weight.dim() == 5
                and conv.out_channels % 8):
            return None
        phases = _phase_conv(conv)
        with torch.device("meta"):  # a container for `phases`: nothing allocated or drawn
            plain = ConvBnAct(phases.in_channels, phases.out_channels, 3, dims=3, bn=False, act=None)
        plain.conv = phases
        if "act" in child._modules:
            plain.act = child.act
        return nn.Sequential(plain, _PhaseShuffle())

    _replace_children(net, rewritten)


# ---- CPU: convolution and activation in one oneDNN call -------------------------------------------

def _activation_slope(act: nn.Module | None) -> float | None:
    """A ConvBnAct's activation as a LeakyReLU slope: None (no activation), 0.0 for ReLU."""
    if act is None:
        return None
    assert isinstance(act, (nn.LeakyReLU, nn.ReLU)), act
    return act.negative_slope if isinstance(act, nn.LeakyReLU) else 0.0


def _has_onednn_fusion() -> bool:
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")


class _OneDNNConvAct(nn.Module):
    """A folded ConvBnAct (plain 2-D or 3-D convolution, then its activation if any) as one oneDNN
    call that applies the bias and the activation, or the bias and a residual sum (a block without
    activation), while the output is in cache: the ops inductor uses on the CPU. Elsewhere (another
    device, float64) it runs the modules.

    x: Tensor[B, C_in, (D,) H, W] (, residual shaped like the output) -> Tensor[B, C_out, (D',) H', W'],
    channels-last
    """

    def __init__(self, conv: nn.modules.conv._ConvNd, act: nn.Module | None) -> None:
        super().__init__()
        assert not conv.transposed and conv.padding_mode == "zeros", conv
        self.conv, self.act = conv, act
        slope = _activation_slope(act)
        if slope is None:
            self.attr, self.scalars = "none", []
        elif isinstance(act, nn.ReLU):
            self.attr, self.scalars = "relu", []
        else:
            self.attr, self.scalars = "leaky_relu", [slope]

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        c = self.conv
        # Under torch.compile, not for one input channel (the norm-correlation stem, cost_agg): there
        # oneDNN returns a contiguous output where its registration promises channels-last, and
        # inductor's stride check fails.
        one_channel_compiled = c.in_channels == 1 and torch.compiler.is_compiling()
        if x.device.type != "cpu" or c.weight.dtype not in (torch.float32, torch.bfloat16) or one_channel_compiled:
            y = c(x) if residual is None else c(x) + residual
            return y if self.act is None else self.act(y)
        # The op is not on autocast's lists: inputs take the weights' dtype here, as autocast would.
        layout = channels_last_format(x.dim())
        x = x.to(dtype=c.weight.dtype, memory_format=layout)
        conv = (list(c.padding), list(c.stride), list(c.dilation), c.groups)
        if residual is None:
            return torch.ops.mkldnn._convolution_pointwise(x, c.weight, c.bias, *conv, self.attr, self.scalars, "")
        residual = residual.to(dtype=x.dtype, memory_format=layout)
        return torch.ops.mkldnn._convolution_pointwise.binary(x, residual, c.weight, c.bias, *conv, "add", None,
                                                              None, [], None)


def _fuse_conv_activations(net: nn.Module) -> None:
    """In place: every folded ConvBnAct with a plain convolution becomes a `_OneDNNConvAct`."""
    def fused(child):
        if isinstance(child, ConvBnAct) and "bn" not in child._modules and not child.conv.transposed:
            return _OneDNNConvAct(child.conv, child._modules.get("act"))
        return None

    _replace_children(net, fused)


class _WinogradConvAct(nn.Module):
    """A folded 3x3, stride-1 ConvBnAct as `dcvsm_ext.conv3x3_winograd` (a quarter of the multiply-adds
    of direct convolution) with its bias, activation and residual sum, for the CPU in float32: 1.7-1.9x
    faster than oneDNN's direct convolution on the feature extractor's 64- to 320-channel layers on a
    2-core AVX2 EPYC (benchmarks/bench_conv3x3.py, benchmarks/RESULTS.md). Elsewhere (another device or
    dtype) it runs the modules.

    x: Tensor[B, C_in, H, W] (, residual shaped like the output) -> Tensor[B, C_out, H, W], channels-last
    """

    def __init__(self, conv: nn.Conv2d, act: nn.Module | None) -> None:
        super().__init__()
        assert _winograd_applies(conv), conv
        self.conv, self.act, self.negative_slope = conv, act, _activation_slope(act)

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        c = self.conv
        if x.device.type != "cpu" or x.dtype != torch.float32 or c.weight.dtype != torch.float32:
            y = c(x) if residual is None else c(x) + residual
            return y if self.act is None else self.act(y)
        return dcvsm_ext.conv3x3_winograd(x, c.weight, c.bias, residual, self.negative_slope, c.dilation[0])


def _winograd_applies(conv: nn.Module) -> bool:
    """A 2-D 3x3 convolution of stride 1 whose zero padding equals its dilation (same-size output), with a
    bias (a folded BatchNorm's) and no groups."""
    return (isinstance(conv, nn.Conv2d) and conv.kernel_size == (3, 3) and conv.stride == (1, 1)
            and conv.groups == 1 and conv.bias is not None and conv.padding_mode == "zeros"
            and conv.dilation[0] == conv.dilation[1] and tuple(conv.padding) == tuple(conv.dilation))


def _use_winograd(net: nn.Module) -> None:
    """In place: every `_OneDNNConvAct` whose convolution `_winograd_applies` becomes a `_WinogradConvAct`."""
    def replaced(child):
        if isinstance(child, _OneDNNConvAct) and _winograd_applies(child.conv):
            return _WinogradConvAct(child.conv, child.act)
        return None

    _replace_children(net, replaced)


# ---- elsewhere (CUDA, CPU float64): bias, residual and activation in one pass ----------------------

class _ConvEpilogue(nn.Module):
    """A convolution with bias (plain or transposed, folded BatchNorm) and its activation, if any: the
    convolution runs without its bias, then `dcvsm_ext.conv_epilogue` adds the bias (and a residual,
    when given) and applies the activation in one pass. On CUDA PyTorch adds a convolution's bias in a
    separate broadcast kernel that is unvectorised on channels-last tensors: those adds and the
    activations were 1.7 of the 7.6 ms of a 384x1248 forward on an H200 (benchmarks/profile_fast.py).

    x: Tensor[B, C_in, (D,) H, W] (, residual shaped like the output) -> Tensor[B, C_out, (D',) H', W']
    """

    # Class-level defaults, so that a FastDCVSMNet pickled before a flag existed still runs.
    winograd = False  # set by `_use_winograd_on_cuda`
    depth_unrolled = False  # set by `_unroll_depths_on_cuda`

    def __init__(self, conv: nn.modules.conv._ConvNd, negative_slope: float | None) -> None:
        super().__init__()
        assert conv.bias is not None and conv.padding_mode == "zeros", conv
        self.conv, self.negative_slope = conv, negative_slope  # None: no activation; 0.0: ReLU

    def forward(self, x: torch.Tensor, residual: torch.Tensor | None = None) -> torch.Tensor:
        c = self.conv
        # The precision test only where a Winograd form is set: it reads the TF32 switches on every call.
        if ((self.winograd or self.depth_unrolled) and x.dtype == c.weight.dtype == torch.float32
                and not _tf32_convolutions()):
            if self.winograd:
                return dcvsm_ext.conv3x3_winograd(x, c.weight, c.bias, residual, self.negative_slope, c.dilation[0])
            if x.shape[2:].numel() >= _DEPTH_UNROLL_MIN_VOXELS:
                return _depth_unrolled_winograd(x, c.weight, c.bias, residual, self.negative_slope)
        if c.transposed:
            transposed = {4: F.conv_transpose2d, 5: F.conv_transpose3d}[c.weight.dim()]
            y = transposed(x, c.weight, None, c.stride, c.padding, c.output_padding, c.groups, c.dilation)
        else:
            y = c._conv_forward(x, c.weight, None)
        # Under autocast y may be in another dtype than the weights: the epilogue takes one dtype.
        residual = None if residual is None else residual.to(y.dtype)
        return dcvsm_ext.conv_epilogue(y, c.bias.to(y.dtype), residual, self.negative_slope)


def _fuse_conv_epilogues(net: nn.Module) -> None:
    """In place: every convolution with a bias (folded ConvBnAct, with its activation; or bare) becomes
    a `_ConvEpilogue`."""
    def fused(child):
        if isinstance(child, ConvBnAct) and "bn" not in child._modules and child.conv.bias is not None:
            return _ConvEpilogue(child.conv, _activation_slope(child._modules.get("act")))
        if isinstance(child, nn.modules.conv._ConvNd) and child.bias is not None:
            return _ConvEpilogue(child, None)
        return None

    _replace_children(net, fused)


def _cuda_winograd_enabled() -> bool:
    """Unless DCVSM_CUDA_WINOGRAD is 0 (or false, off, no) in the environment: a way back to cuDNN for
    IEEE float32 (for the 3x3 2-D convolutions and the depth-unrolled stems alike), and how
    benchmarks/bench_fast.py times both. Measured on an H100 and an H200 (benchmarks/RESULTS.md, session
    28): with TF32 off the whole fast path 1.5x faster than on cuDNN, and with random weights within
    5e-5 px of the reference."""
    return os.environ.get("DCVSM_CUDA_WINOGRAD", "1").strip().lower() not in ("0", "false", "off", "no")


def _use_winograd_on_cuda(net: nn.Module) -> None:
    """In place: every `_ConvEpilogue` whose convolution `_winograd_applies` runs by Winograd's algorithm
    in float32 while TF32 is off for convolutions."""
    for m in net.modules():
        if isinstance(m, _ConvEpilogue) and _winograd_applies(m.conv):
            m.winograd = True


# ---- CUDA: 3-D convolutions as 2-D ones -----------------------------------------------------------
# An NDHWC tensor [B, C, D, H, W] is, byte for byte, the NHWC tensor [B * D, C, H, W]; and, with P
# neighbouring columns' channels side by side, [B * D, P * C, H, W / P]. The rewrites below run
# 3-D convolutions that cuDNN does slowly as 2-D ones on those views (each layer's times against cuDNN's:
# benchmarks/bench_conv3d_forms.py; the whole network's: benchmarks/RESULTS.md, session 28).

_WIDTH_PACK = 4  # columns folded into the channels: the 8-channel aggregation becomes a 32-channel one


def _width_packed_weight(weight: torch.Tensor, pack: int) -> tuple[torch.Tensor, int]:
    """The weight [pack * O, pack * C, kh, 2 r + 1] and the width padding r of the 2-D convolution on the
    packed view (its channel q * C + c at packed column j is channel c of column j * pack + q) that
    computes the 1 x kh x kw convolution (odd kh, kw; padding (0, kh // 2, kw // 2)) of weight
    [O, C, 1, kh, kw]: output column j * pack + s (packed channel s * O + o) reads, through tap k, input
    column j * pack + s + k - kw // 2 = (j + t) * pack + q, so
    W'[s * O + o, q * C + c, i, t + r] = w[o, c, 0, i, t * pack + q - s + kw // 2] (0 outside 0..kw-1)."""
    out_channels, in_channels, _, kh, kw = weight.shape
    half = kw // 2
    reach = -(-half // pack)  # r: packed columns each side
    packed = weight.new_zeros(pack, out_channels, pack, in_channels, kh, 2 * reach + 1)
    for s in range(pack):
        for q in range(pack):
            for t in range(-reach, reach + 1):
                k = t * pack + q - s + half
                if 0 <= k < kw:
                    packed[s, :, q, :, :, t + reach] = weight[:, :, 0, :, k]
    return packed.reshape(pack * out_channels, pack * in_channels, kh, 2 * reach + 1), reach


def _width_packing_applies(module: nn.Module) -> bool:
    """A folded 1 x kh x kw 3-D convolution (odd kh, kw >= 5, same-size padding, stride 1) with 8 input
    and 8 output channels: the cost branches' 1x5x5 aggregation. Packed 4 columns to 32 channels it runs
    2.3x faster in bf16, 1.3x in TF32 and 1.6x in IEEE float32 on an H100 (benchmarks/bench_conv3d_forms.py).
    (In a first, eager exploration the hourglasses' 1x3x3 ones of 16 and 32 channels and the 1 -> 1 cost
    aggregation were no faster packed.)"""
    c = getattr(module, "conv", None)
    return (isinstance(module, _ConvEpilogue) and isinstance(c, nn.Conv3d)
            and c.in_channels == c.out_channels == 8 and c.groups == 1 and c.kernel_size[0] == 1
            and c.kernel_size[1] % 2 == 1 and c.kernel_size[2] % 2 == 1 and c.kernel_size[2] >= 5
            and c.stride == (1, 1, 1) and c.dilation == (1, 1, 1)
            and tuple(c.padding) == (0, c.kernel_size[1] // 2, c.kernel_size[2] // 2))


class _WidthPacked(nn.Module):
    """A `_ConvEpilogue` whose convolution `_width_packing_applies`, run as the 2-D convolution of
    `_width_packed_weight` on the packed view of an NDHWC input (no copy in or out). An NCDHW input is
    copied to NDHWC first, as cuDNN would copy it for its channels-last weight (the norm-correlation
    stem's output is NCDHW: cuDNN keeps the layout of its one-channel input). A width that is no multiple
    of the pack runs the original module.

    x: Tensor[B, 8, D, H, W] -> Tensor[B, 8, D, H, W], NDHWC (for such a width: as the original returns it)
    """

    def __init__(self, module: _ConvEpilogue, pack: int = _WIDTH_PACK) -> None:
        super().__init__()
        c = module.conv
        weight, reach = _width_packed_weight(c.weight.detach().to("cpu", torch.float64), pack)
        plain = _conv_holding(nn.Conv2d, weight, c.bias.detach().repeat(pack), (c.kernel_size[1] // 2, reach), c.weight)
        self.module, self.pack = module, pack
        self.packed = _ConvEpilogue(plain, module.negative_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, channels, d, h, w = x.shape
        if w % self.pack:
            return self.module(x)
        x = x.contiguous(memory_format=torch.channels_last_3d)
        packed = x.permute(0, 2, 3, 4, 1).view(b * d, h, w // self.pack, self.pack * channels).permute(0, 3, 1, 2)
        y = self.packed(packed)  # [B * D, pack * O, H, W / pack], NHWC
        out_channels = y.shape[1] // self.pack
        return y.permute(0, 2, 3, 1).reshape(b, d, h, w, out_channels).permute(0, 4, 1, 2, 3)


def _pack_widths(net: nn.Module) -> None:
    """In place: every `_ConvEpilogue` whose convolution `_width_packing_applies` becomes a `_WidthPacked`."""
    _replace_children(net, lambda child: _WidthPacked(child) if _width_packing_applies(child) else None)


# A same-size 3x3x3 convolution is the sum over its three depth taps of 3x3 2-D convolutions of the
# depth-batched view: in IEEE float32 those go to conv3x3_winograd. For the gwc stem (20 -> 8) on the
# quarter-resolution cost volume (48x96x312 at 384x1248, 1.44 M voxels) that is 2.1x faster than cuDNN
# on an H100 and 2.5x on an H200 (benchmarks/bench_conv3d_forms.py). That is the one volume measured:
# the threshold below it is a guess (smaller volumes stay on cuDNN), as is the rule of stems only (an
# uncommitted eager exploration found no clear gain for the hourglasses' 3x3x3 layers one level down).
_DEPTH_UNROLL_MIN_VOXELS = 1 << 20
# Depth slices per conv3x3_winograd call: at most this many elements of input and tap outputs (its
# transform buffers take about 2.3x that again), so that the temporaries stay bounded for large
# inputs and batches; 384x1248 at batch 1 is one call.
_DEPTH_UNROLL_CHUNK_ELEMENTS = 1 << 26


def _depth_unroll_applies(conv: nn.Module) -> bool:
    """A 3x3x3 convolution of stride 1 and padding 1 with a bias and no groups that narrows the channels
    (C -> O < C): the stems of the gwc, gwc_subtract and concat volumes (20 or 24 -> 8)."""
    return (isinstance(conv, nn.Conv3d) and conv.kernel_size == (3, 3, 3) and conv.stride == (1, 1, 1)
            and conv.padding == (1, 1, 1) and conv.dilation == (1, 1, 1) and conv.groups == 1
            and conv.bias is not None and conv.out_channels < conv.in_channels and conv.padding_mode == "zeros")


def _depth_unrolled_winograd(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                             residual: torch.Tensor | None, negative_slope: float | None) -> torch.Tensor:
    """act(conv3d(x, weight, padding=1) + bias + residual) for a 3x3x3 weight [O, C, 3, 3, 3], by
    conv3x3_winograd C -> 3 O over the depth slices [n, C, H, W] (the three depth taps' outputs Y_0, Y_1,
    Y_2, tap-major), out[d] = Y_0[d - 1] + Y_1[d] + Y_2[d + 1] (zeros past the ends), then the epilogue.
    The 3 O intermediate channels are cheap where O < C (`_depth_unroll_applies`). The slices go in
    chunks of _DEPTH_UNROLL_CHUNK_ELEMENTS; an NDHWC x is read without a copy, an NCDHW one (CUDA's cost
    volumes) copied a chunk at a time.

    x: Tensor[B, C, D, H, W] (residual: shaped like the output) -> Tensor[B, O, D, H, W], NDHWC
    """
    b, c, d, h, w = x.shape
    o = weight.shape[0]
    taps, no_bias = weight.permute(2, 0, 1, 3, 4).reshape(3 * o, c, 3, 3), weight.new_zeros(3 * o)
    total = x.new_zeros(b, d, h, w, o)
    step = max(1, _DEPTH_UNROLL_CHUNK_ELEMENTS // (h * w * (c + 3 * o)))
    for i in range(b):
        for start in range(0, d, step):
            stop = min(d, start + step)
            slices = x[i, :, start:stop].permute(1, 2, 3, 0).reshape(stop - start, h, w, c).permute(0, 3, 1, 2)
            y = dcvsm_ext.conv3x3_winograd(slices, taps, no_bias).permute(0, 2, 3, 1).view(stop - start, h, w, 3, o)
            total[i, start + 1:stop + 1] += y[:min(stop, d - 1) - start, ..., 0, :]  # Y_0 of slice s -> out[s + 1]
            total[i, start:stop] += y[..., 1, :]
            total[i, max(start - 1, 0):stop - 1] += y[max(1 - start, 0):, ..., 2, :]  # Y_2 of s -> out[s - 1]
    return dcvsm_ext.conv_epilogue(total.permute(0, 4, 1, 2, 3), bias, residual, negative_slope)


def _unroll_depths_on_cuda(net: nn.Module) -> None:
    """In place: every `_ConvEpilogue` whose convolution `_depth_unroll_applies` runs as
    `_depth_unrolled_winograd` in float32 while TF32 is off for convolutions, on volumes of at least
    _DEPTH_UNROLL_MIN_VOXELS voxels."""
    for m in net.modules():
        if isinstance(m, _ConvEpilogue) and _depth_unroll_applies(m.conv):
            m.depth_unrolled = True


# ---- CUDA, 16 bits: the few convolutions that are faster in float32 -------------------------------

class _InFloat32(nn.Module):
    """`module` run in float32 with autocast off (its weights are kept in float32).

    Under bfloat16/float16 the 3-D convolutions with a channel count that is not a multiple of 8 find
    no tensor-core kernel in cuDNN and fall to slow generic ones (the 16 -> 1 transposed convolution
    of each hourglass and the 1- and 20-channel stems: 1.7 ms of a bf16 forward at 384x1248 on an
    H200, against about 0.7 ms for the same layers in float32 with TF32; benchmarks/profile_fast.py).
    `_rewrite_transposed_convolutions` runs first and removes the transposed ones from that list:
    what is left is the two stems and the 1 -> 1 cost aggregation. (Padding the stems' inputs to 24
    and 8 channels so that they run in bf16 was slower: 1.03 against 0.67 ms on an H100,
    benchmarks/profile_fast.py.)
    """

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: torch.Tensor, *args, **kwargs) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return self.module(x.float(), *args, **kwargs)


def _keep_in_float32(net: nn.Module) -> list[_InFloat32]:
    """In place: wraps every 3-D convolution module (folded, fused or bare ConvBnAct) whose input or
    output channel count is not a multiple of 8 in `_InFloat32`; returns the wrappers."""
    def wrapped(child):
        conv = getattr(child, "conv", None)
        if (isinstance(child, (_ConvEpilogue, ConvBnAct)) and isinstance(conv, nn.modules.conv._ConvNd)
                and conv.weight.dim() == 5 and (conv.in_channels % 8 or conv.out_channels % 8)):
            return _InFloat32(child)
        return None

    return _replace_children(net, wrapped)


# ---- both: the residual sums inside the convolutions ----------------------------------------------

class _FusedResidualBlock(nn.Module):
    """A folded ResidualBlock whose shortcut sum happens inside its second convolution (a
    `_OneDNNConvAct`, `_WinogradConvAct` or `_ConvEpilogue`, which take `residual=`) instead of in a separate
    add."""

    def __init__(self, block: ResidualBlock) -> None:
        super().__init__()
        self.conv1, self.conv2, self.downsample = block.conv1, block.conv2, block.downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.conv2(self.conv1(x), residual=shortcut)


def _fuse_residual_sums(net: nn.Module) -> None:
    """In place: every ResidualBlock whose second convolution is a fused one without activation (the sum
    comes after the convolution, before any activation) becomes a `_FusedResidualBlock`."""
    def takes_residual(conv):
        return (isinstance(conv, (_OneDNNConvAct, _WinogradConvAct)) and conv.act is None
                or isinstance(conv, _ConvEpilogue) and conv.negative_slope is None)

    def fused(child):
        if isinstance(child, ResidualBlock) and takes_residual(child.conv2):
            return _FusedResidualBlock(child)
        return None

    _replace_children(net, fused)


# ---- the fast module ------------------------------------------------------------------------------

def _precision_state() -> tuple:
    """The switches cuDNN picks its kernels by: a CUDA graph keeps the kernels of its capture, so a
    change of these (TF32 on or off, say) needs another graph."""
    cudnn = torch.backends.cudnn
    conv = getattr(cudnn, "conv", None)
    if conv is not None and hasattr(conv, "fp32_precision"):  # torch >= 2.9; the legacy flags set these
        tf32 = (getattr(torch.backends, "fp32_precision", None), getattr(cudnn, "fp32_precision", None),
                conv.fp32_precision)
    else:
        tf32 = (cudnn.allow_tf32,)
    return (*tf32, cudnn.enabled, cudnn.deterministic)


def _tf32_convolutions() -> bool:
    """Whether cuDNN may run float32 convolutions in TF32 now (PyTorch's default: yes)."""
    conv = getattr(torch.backends.cudnn, "conv", None)
    if conv is not None and hasattr(conv, "fp32_precision"):  # torch >= 2.9; the legacy flag sets it too
        return conv.fp32_precision == "tf32"
    return torch.backends.cudnn.allow_tf32


_benchmark_lock = threading.Lock()
_benchmark_users = 0  # calls inside _cudnn_benchmark now, in all threads
_benchmark_before = False  # the flag as it was when the first of them came in


@contextlib.contextmanager
def _cudnn_benchmark():
    """cuDNN autotuning for the shapes of this call (the choice is cached per shape by cuDNN). The flag
    is the process's: it is set by the first of overlapping calls (other threads') and given back its
    value by the last, so that it never stays set."""
    global _benchmark_users, _benchmark_before
    with _benchmark_lock:
        if _benchmark_users == 0:
            _benchmark_before = torch.backends.cudnn.benchmark
            torch.backends.cudnn.benchmark = True
        _benchmark_users += 1
    try:
        yield
    finally:
        with _benchmark_lock:
            _benchmark_users -= 1
            if _benchmark_users == 0:
                torch.backends.cudnn.benchmark = _benchmark_before


class _Graph:
    """One CUDA graph of fn(left, right) at one input shape. A call copies the inputs into the
    graph's own input buffers, replays it and returns a copy of its output buffer."""

    WARMUP = 3  # cuDNN autotunes on the first call; capture needs every library loaded

    def __init__(self, fn, left: torch.Tensor, right: torch.Tensor) -> None:
        self.device = left.device
        self.lock = threading.Lock()  # one replay at a time: the buffers are shared by every caller
        # The lock orders the calls on the CPU; this event orders them on the GPU, where a caller on
        # another stream would otherwise overwrite the inputs while an earlier replay still reads them.
        self.done = torch.cuda.Event()
        with torch.cuda.device(self.device):
            self.left, self.right = left.clone(), right.clone()
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):  # warm-up off the current stream, as capture wants
                for _ in range(self.WARMUP):
                    fn(self.left, self.right)
            torch.cuda.current_stream().wait_stream(stream)
            self.graph = torch.cuda.CUDAGraph()
            # thread_local: CUDA calls of other threads (a data loader's pinned memory) don't break it.
            with torch.cuda.graph(self.graph, capture_error_mode="thread_local"):
                self.out = fn(self.left, self.right)

    def __call__(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        with self.lock, torch.cuda.device(self.device):
            stream = torch.cuda.current_stream()
            stream.wait_event(self.done)  # the previous call's copy-out (no wait before the first record)
            self.left.copy_(left)
            self.right.copy_(right)
            self.graph.replay()
            out = self.out.clone()
            self.done.record(stream)
            return out


_graphs_lock = threading.Lock()  # module-level, not an attribute: a FastDCVSMNet pickles (torch.save)


class FastDCVSMNet(nn.Module):
    """An eval-only DCVSMNet for inference, made by `optimize_for_inference`.

    forward(left, right): normalised images Tensor[B, 3, H, W] (any floating dtype) on the model's
    device, H and W multiples of 32 -> disparity Tensor[B, H, W], as `DCVSMNet.eval()`: float32
    (float64 when made with dtype=torch.float64).
    `dcvsmnet.predict` and `dcvsmnet.evaluate` work with it. Attributes: `net` (the transformed
    DCVSMNet), `config` (its variant), `dtype` (the convolutions' precision), `cuda_graphs` (may be
    switched off and on), `max_graphs`. It stays in eval mode (`.train()` warns), saves with
    `torch.save` (a pickled module: read it back with `torch.load(path, weights_only=False)`, from a
    source you trust; or save the original DCVSMNet's checkpoint and optimise it again) and copies with
    `copy.deepcopy` (graphs are captured again), and may be called from several threads and streams
    (one replay of a captured graph at a time). Its output carries no gradient: images that require
    grad are refused while autograd is on.
    """

    def __init__(self, net: DCVSMNet, dtype: torch.dtype, *, cuda_graphs: bool, channels_last: bool,
                 max_graphs: int, compiled: bool) -> None:
        super().__init__()
        self.net = net
        self.dtype = dtype
        self.cuda_graphs = cuda_graphs
        self.max_graphs = max_graphs
        self.channels_last = channels_last
        self.compiled = compiled
        self._forward_net = torch.compile(net.forward, dynamic=False) if compiled else net.forward
        self._graphs: dict[tuple, _Graph | None] = {}  # None: capture failed, that shape runs eagerly
        super().train(False)

    @property
    def _memory_format(self) -> torch.memory_format:
        return torch.channels_last if self.channels_last else torch.contiguous_format

    def __getstate__(self) -> dict:
        # For torch.save and copy.deepcopy: CUDA graphs and compiled code are made again when needed.
        state = dict(self.__dict__)
        state["_graphs"] = {}
        del state["_forward_net"]
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._forward_net = torch.compile(self.net.forward, dynamic=False) if self.compiled else self.net.forward

    def train(self, mode: bool = True) -> "FastDCVSMNet":
        """Stays in eval mode: a parent module's .train() (a frozen teacher inside a model being
        trained) must not fail; a direct .train() warns."""
        if mode:
            warnings.warn("a FastDCVSMNet is for inference only (its BatchNorm is folded away) and stays in "
                          "eval mode; train the original DCVSMNet", UserWarning, stacklevel=2)
        return super().train(False)

    def _apply(self, fn, *args, **kwargs):
        def where() -> list:
            return [(t.data_ptr(), t.dtype, t.device) for t in (*self.net.parameters(), *self.net.buffers())]

        before = where()
        result = super()._apply(fn, *args, **kwargs)
        if where() != before:  # .to() / .cuda() moved the weights the graphs read; a no-op .to() keeps them
            self._graphs.clear()
        return result

    @property
    def config(self):
        """The network's DCVSMNetConfig, as `DCVSMNet.config` (what `dcvsm eval` and `evaluate` read)."""
        return self.net.config

    @property
    def graph_shapes(self) -> list[tuple[int, ...]]:
        """The input shapes [B, 3, H, W] that replay a captured CUDA graph."""
        return [key[0] for key, graph in self._graphs.items() if graph is not None]

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        _check_images(left, right)  # shapes, floating, one dtype and device
        weight = next(self.net.parameters())
        if left.device != weight.device:
            raise ValueError(f"the images must be on the model's device {weight.device}, got {left.device}")
        if torch.is_grad_enabled() and (left.requires_grad or right.requires_grad):
            raise ValueError("a FastDCVSMNet runs without autograd (its output has no gradient): pass images "
                             "that do not require grad, or differentiate the original DCVSMNet")
        left, right = left.to(weight.dtype), right.to(weight.dtype)  # as _run would: one graph per shape
        with torch.inference_mode():
            graph = self._graph(left, right)
            out = self._run(left, right) if graph is None else graph(left, right)
        # Outside inference mode a copy is an ordinary tensor, as DCVSMNet's output: the caller may
        # change it in place or use it as a constant in a graph autograd records (one small [B, H, W] copy).
        return out if torch.is_inference_mode_enabled() else out.clone()

    def _graph(self, left: torch.Tensor, right: torch.Tensor) -> _Graph | None:
        if not (self.cuda_graphs and left.is_cuda) or torch.cuda.is_current_stream_capturing():
            return None
        key = (tuple(left.shape), left.dtype, right.dtype, left.device, _precision_state())
        with _graphs_lock:  # two threads' first calls of one shape capture it once
            if key not in self._graphs:
                if len(self._graphs) >= self.max_graphs:
                    return None  # a small cache: other shapes run eagerly
                try:
                    self._graphs[key] = _Graph(self._run, left, right)
                except RuntimeError as error:
                    warnings.warn(f"dcvsmnet: no CUDA graph for input {tuple(left.shape)}, running eagerly: "
                                  f"{error}", RuntimeWarning, stacklevel=3)
                    self._graphs[key] = None
            return self._graphs[key]

    def _run(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """The network, eagerly: inputs in the weights' dtype and layout, autocast for low precision
        (set either way, so that a caller's autocast does not change the float32 path)."""
        weights_dtype = next(self.net.parameters()).dtype
        left, right = (t.to(dtype=weights_dtype, memory_format=self._memory_format) for t in (left, right))
        low = self.dtype in _LOW_PRECISION
        autocast = torch.autocast(left.device.type, dtype=self.dtype if low else torch.bfloat16, enabled=low)
        tuning = _cudnn_benchmark() if left.is_cuda else contextlib.nullcontext()
        with autocast, tuning:
            return self._forward_net(left, right).to(torch.float64 if self.dtype == torch.float64 else torch.float32)

    def extra_repr(self) -> str:
        layout = "channels_last" if self._memory_format == torch.channels_last else "contiguous"
        return f"dtype={self.dtype}, {layout}, cuda_graphs={self.cuda_graphs}, max_graphs={self.max_graphs}"


def _transform(net: DCVSMNet, target: str, dtype: torch.dtype, channels_last: bool) -> None:
    """In place: every rewrite of `optimize_for_inference` for the device type `target` ("cpu" or
    "cuda") and the precision `dtype`, in order. `target` is given, not read from the weights, so
    that the CUDA sequence can be checked on the CPU in float64 (tests/test_fast.py)."""
    net.ops = get_ops("ext")
    fold_batchnorm(net)  # in the model's own precision, before any cast (the fold is computed in float64)
    net.batch_views = True
    _rewrite_transposed_convolutions(net)  # first: its plain convolutions then get the oneDNN / epilogue fusion
    net.use_onednn(target == "cpu" and dtype == torch.float32)  # oneDNN takes bfloat16 by itself
    if target == "cpu" and dtype in (torch.float32, torch.bfloat16) and _has_onednn_fusion():
        _fuse_conv_activations(net)
        if dtype == torch.float32:
            _use_winograd(net)
    elif target == "cuda" or dtype in (torch.float32, torch.float64):  # the CPU epilogue: float32/64
        _fuse_conv_epilogues(net)
        # Winograd's output is channels-last; DCVSM_CUDA_WINOGRAD=0 turns it off (_cuda_winograd_enabled).
        if target == "cuda" and dtype == torch.float32 and channels_last and _cuda_winograd_enabled():
            _use_winograd_on_cuda(net)
            _unroll_depths_on_cuda(net)
        if target == "cuda" and channels_last:
            _pack_widths(net)
    _fuse_residual_sums(net)
    cuda_16_bits = target == "cuda" and dtype in _LOW_PRECISION
    in_float32 = _keep_in_float32(net) if cuda_16_bits else []
    float32_weights = [[p.data.float() for p in m.parameters()] for m in in_float32]
    net.to(dtype)  # bfloat16/float16 weights too: autocast then casts only activations that enter as float32
    for m, weights in zip(in_float32, float32_weights):
        for p, weight in zip(m.parameters(), weights):
            p.data = weight
    for m in net.modules():
        if isinstance(m, (nn.LeakyReLU, nn.ReLU)):
            m.inplace = True  # each activation follows a convolution whose output nothing else reads
    net.requires_grad_(False)
    if channels_last:
        to_channels_last(net)


def bfloat16_supported(device: torch.device | str) -> bool:
    """Whether `optimize_for_inference(..., dtype=torch.bfloat16)` runs on `device`: a CUDA card with
    bfloat16, or a CPU on which oneDNN has bfloat16 convolutions (AMX, avx512bw/vl/dq or avx_ne_convert;
    an AVX2-only CPU has none, and PyTorch's fallback there is slower than float32)."""
    device = torch.device(device)
    if device.type == "cuda":  # this card's, not the current one's (torch.cuda.is_bf16_supported)
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device) >= (8, 0)
    return device.type == "cpu" and _has_onednn_fusion() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def no_bfloat16_reason(device: torch.device) -> str | None:
    """None where `bfloat16_supported(device)`, else the reason, for the refusals of
    `optimize_for_inference` and of the CLI's --bf16."""
    if bfloat16_supported(device):
        return None
    what = torch.cuda.get_device_name(device) if device.type == "cuda" else "this CPU"
    return f"{what} has no bfloat16 convolutions (a CPU needs AMX, avx512bw/vl/dq or avx_ne_convert for oneDNN's)"


def optimize_for_inference(model: DCVSMNet, *, dtype: torch.dtype = torch.float32, height: int | None = None,
                           width: int | None = None, batch_size: int | None = None, cuda_graphs: bool = True,
                           channels_last: bool = True, max_graphs: int = 4,
                           compile: bool = False) -> FastDCVSMNet:
    """A fast, eval-only copy of `model` on its device (see the module docstring); `model` is untouched.

    dtype: the convolutions' precision: torch.float32 (default; the eager network's result up to
      rounding), torch.float64 (for checks), torch.bfloat16 (where `bfloat16_supported(device)`: CUDA,
      or a CPU with AMX/avx512-bf16; elsewhere a ValueError), torch.float16 (CUDA). The output is
      float32 (float64 for float64).
    height, width, batch_size: a static input shape (batch_size defaults to 1): on CUDA its graph is
      captured now rather than on the first call.
    cuda_graphs: replay one CUDA graph per input shape, up to `max_graphs` shapes (others run eagerly).
    channels_last: NHWC / NDHWC layouts (default); False keeps PyTorch's NCHW (CUDA; on the CPU
      oneDNN runs NHWC either way).
    compile: also `torch.compile` the network (fuses the remaining element-wise work around the
      convolutions and the fused ops; the first call of each shape compiles, which takes minutes).
      Off by default; not yet measured against the default path.
    """
    if not isinstance(model, DCVSMNet):
        raise ValueError(f"model must be a DCVSMNet, got {type(model).__name__}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(map(str, DTYPES))}, got {dtype!r}")
    device = next(model.parameters()).device
    if dtype == torch.float16 and device.type != "cuda":
        raise ValueError(f"dtype=torch.float16 needs a model on a CUDA device, got {device}")
    if dtype == torch.bfloat16 and (reason := no_bfloat16_reason(device)):
        raise ValueError(f"dtype=torch.bfloat16: {reason}; use torch.float32")
    if (height is None) != (width is None):
        raise ValueError(f"height and width go together, got height={height!r}, width={width!r}")
    if batch_size is not None and height is None:
        raise ValueError("batch_size needs height and width")
    if height is not None:
        check_size("height", height, INPUT_STRIDE)
        check_size("width", width, INPUT_STRIDE)
        check_size("batch_size", 1 if batch_size is None else batch_size)
    for name, flag in (("cuda_graphs", cuda_graphs), ("channels_last", channels_last), ("compile", compile)):
        if not isinstance(flag, bool):
            raise ValueError(f"{name} must be a bool, got {flag!r}")
    if isinstance(max_graphs, bool) or not isinstance(max_graphs, int) or max_graphs < 0:
        raise ValueError(f"max_graphs must be an int >= 0, got {max_graphs!r}")

    net = copy.deepcopy(model).eval()
    _transform(net, device.type, dtype, channels_last)
    fast = FastDCVSMNet(net, dtype, cuda_graphs=cuda_graphs, channels_last=channels_last,
                        max_graphs=max_graphs, compiled=compile)
    if height is not None and device.type == "cuda" and cuda_graphs:
        images = torch.zeros(batch_size or 1, 3, height, width, device=device)
        fast(images, images)
    return fast
