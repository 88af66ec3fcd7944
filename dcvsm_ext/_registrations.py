"""Fake (meta) kernels and autograd formulas of the ops, registered with torch.library.

The fake kernels give torch.compile and opcheck the output shapes; the autograd formulas call the
backward ops, which have kernels of their own (csrc/cpu, csrc/cuda).
"""

from __future__ import annotations

import functools

import torch
from torch._prims_common import suggest_memory_format

_ops = torch.ops.dcvsm_ext


def _register_fake(name: str):
    """torch.library.register_fake plus the device check of the real kernels: a raw call that mixes a
    meta tensor with others is dispatched here, and would return uninitialised memory."""
    def register(fn):
        @functools.wraps(fn)
        def fake(*args):
            devices = {a.device for a in args if isinstance(a, torch.Tensor)}
            if len(devices) > 1:
                listed = ", ".join(sorted(map(str, devices)))
                raise RuntimeError(f"{name}: all tensors must be on one device, got {listed}")
            return fn(*args)

        return torch.library.register_fake(name)(fake)

    return register


def _channels_last_pair(left, right):
    """Whether the CPU group-wise volumes compute straight from NHWC into a channels_last_3d volume:
    the rule of channels_last_pair in csrc/cpu/shifted_volume.h (suggest_memory_format is its Python twin)."""
    _, c, h, w = left.shape
    return (left.device.type == "cpu" and c > 1 and h * w > 1
            and all(suggest_memory_format(t) == torch.channels_last for t in (left, right)))


def _volume_fake(channels_of, keeps_channels_last=False):
    def fake(left, right, max_disp, *groups):
        b, c, h, w = left.shape
        nhwc = keeps_channels_last and _channels_last_pair(left, right)
        return torch.empty([b, channels_of(c, *groups), max_disp, h, w], dtype=left.dtype, device=left.device,
                           memory_format=torch.channels_last_3d if nhwc else torch.contiguous_format)

    return fake


def _pair_fake(grad_volume, left, right, *args):
    # The backward kernels make their inputs contiguous, so the gradients are contiguous in any layout.
    return (torch.empty(left.shape, dtype=left.dtype, device=left.device),
            torch.empty(right.shape, dtype=right.dtype, device=right.device))


_register_fake("dcvsm_ext::gwc_volume")(_volume_fake(lambda c, g: g, keeps_channels_last=True))
_register_fake("dcvsm_ext::gwc_subtract_volume")(_volume_fake(lambda c, g: g, keeps_channels_last=True))
_register_fake("dcvsm_ext::norm_correlation_volume")(_volume_fake(lambda c: 1))
_register_fake("dcvsm_ext::concat_volume")(_volume_fake(lambda c: 2 * c))
for _name in ("gwc_volume", "gwc_subtract_volume", "norm_correlation_volume"):
    _register_fake(f"dcvsm_ext::{_name}_backward")(_pair_fake)


@_register_fake("dcvsm_ext::concat_volume_backward")
def _(grad_volume):
    b, c2, _, h, w = grad_volume.shape
    return grad_volume.new_empty([b, c2 // 2, h, w]), grad_volume.new_empty([b, c2 // 2, h, w])


@_register_fake("dcvsm_ext::topk_regression")
def _(cost, k):
    b, _, h, w = cost.shape
    return cost.new_empty([b, 1, h, w]), cost.new_empty([b, k, h, w], dtype=torch.long), cost.new_empty([b, k, h, w])


@_register_fake("dcvsm_ext::topk_regression_backward")
def _(grad_disparity, indices, probs, max_disp):
    b, _, h, w = probs.shape
    return probs.new_empty([b, max_disp, h, w])


@_register_fake("dcvsm_ext::context_upsample")
def _(disparity, weights):
    b, _, h, w = disparity.shape
    return disparity.new_empty([b, 4 * h, 4 * w])


@_register_fake("dcvsm_ext::context_upsample_backward")
def _(grad_upsampled, disparity, weights):
    # Contiguous, as the kernels return them (empty_like would keep a channels-last weights' strides).
    return (torch.empty(disparity.shape, dtype=disparity.dtype, device=disparity.device),
            torch.empty(weights.shape, dtype=weights.dtype, device=weights.device))


# Autograd. Each formula saves what its backward op takes; the volumes save their inputs.
def _save_inputs(ctx, inputs, output):
    ctx.save_for_backward(inputs[0], inputs[1])
    ctx.args = inputs[2:]


def _volume_backward(name):
    backward_op = getattr(_ops, f"{name}_backward")

    def backward(ctx, grad_volume):
        left, right = ctx.saved_tensors
        grad_left, grad_right = backward_op(grad_volume, left, right, *ctx.args)
        return (grad_left, grad_right) + (None,) * len(ctx.args)

    return backward


for _name in ("gwc_volume", "gwc_subtract_volume", "norm_correlation_volume"):
    torch.library.register_autograd(f"dcvsm_ext::{_name}", _volume_backward(_name), setup_context=_save_inputs)


def _concat_backward(ctx, grad_volume):
    grad_left, grad_right = _ops.concat_volume_backward(grad_volume)
    return grad_left, grad_right, None


def _no_context(ctx, inputs, output):
    pass


torch.library.register_autograd("dcvsm_ext::concat_volume", _concat_backward, setup_context=_no_context)


def _topk_setup(ctx, inputs, output):
    cost, _ = inputs
    _, indices, probs = output
    ctx.mark_non_differentiable(indices, probs)
    ctx.save_for_backward(indices, probs)
    ctx.max_disp = cost.shape[1]


def _topk_backward(ctx, grad_disparity, _grad_indices, _grad_probs):
    indices, probs = ctx.saved_tensors
    return _ops.topk_regression_backward(grad_disparity, indices, probs, ctx.max_disp), None


torch.library.register_autograd("dcvsm_ext::topk_regression", _topk_backward, setup_context=_topk_setup)


def _upsample_setup(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _upsample_backward(ctx, grad_upsampled):
    disparity, weights = ctx.saved_tensors
    return tuple(_ops.context_upsample_backward(grad_upsampled, disparity, weights))


torch.library.register_autograd("dcvsm_ext::context_upsample", _upsample_backward, setup_context=_upsample_setup)


def _no_double_backward(name):
    def backward(ctx, *grads):
        raise RuntimeError(f"dcvsm_ext.{name}: the gradient of its gradient (double backward) is not implemented; "
                           f"dcvsm_ext.reference.{name} has it")

    return backward


# Differentiating a backward op (create_graph=True, then a second grad) raises instead of giving zeros.
for _name in ("gwc_volume", "gwc_subtract_volume", "norm_correlation_volume", "concat_volume", "topk_regression",
              "context_upsample"):
    torch.library.register_autograd(f"dcvsm_ext::{_name}_backward", _no_double_backward(_name),
                                    setup_context=_no_context)


@_register_fake("dcvsm_ext::conv_epilogue")
def _(x, bias, residual, negative_slope):
    # The layout rule of epilogue_args (csrc/epilogue.h): x's own if dense channels-last, else contiguous.
    fmt = suggest_memory_format(x)
    if fmt == torch.contiguous_format or not x.is_contiguous(memory_format=fmt):
        fmt = torch.contiguous_format
    return torch.empty(x.shape, dtype=x.dtype, device=x.device, memory_format=fmt)


def _epilogue_setup(ctx, inputs, output):
    _, _, residual, negative_slope = inputs
    ctx.negative_slope, ctx.has_residual = negative_slope, residual is not None
    ctx.save_for_backward(_activation_passes(output, negative_slope))


def _activation_passes(out, negative_slope):
    """Where the activation passed its input on (None without one), from the output: with a slope >= 0 it
    is > 0 exactly where the input is. At NaN, as torch: relu passes the gradient, leaky_relu scales it.
    A bool mask, not the output, is saved: a quarter of the memory, and the output may be changed in place
    (`out += skip`, as after F.leaky_relu, which saves its input)."""
    if negative_slope is None:
        return None
    return ~(out <= 0) if negative_slope == 0 else out > 0


def _activation_backward(grad, passes, negative_slope):
    """The gradient through F.relu (slope 0) or F.leaky_relu, given `_activation_passes`."""
    if negative_slope is None:
        return grad
    return torch.where(passes, grad, grad * negative_slope if negative_slope else torch.zeros_like(grad))


def _epilogue_backward(ctx, grad):
    (passes,) = ctx.saved_tensors
    grad = _activation_backward(grad, passes, ctx.negative_slope)
    grad_bias = grad.sum(dim=[0, *range(2, grad.dim())])
    return grad, grad_bias, grad if ctx.has_residual else None, None


torch.library.register_autograd("dcvsm_ext::conv_epilogue", _epilogue_backward, setup_context=_epilogue_setup)


@_register_fake("dcvsm_ext::conv3x3_winograd")
def _(x, weight, bias, residual, negative_slope, dilation):
    b, _, h, w = x.shape
    return torch.empty([b, weight.shape[0], h, w], dtype=x.dtype, device=x.device, memory_format=torch.channels_last)


def _winograd_setup(ctx, inputs, output):
    x, weight, _, residual, negative_slope, dilation = inputs
    ctx.negative_slope, ctx.has_residual, ctx.dilation = negative_slope, residual is not None, dilation
    ctx.save_for_backward(x, weight, _activation_passes(output, negative_slope))


def _winograd_backward(ctx, grad):
    # The activation's mask as in conv_epilogue's backward, then PyTorch's own convolution backward.
    x, weight, passes = ctx.saved_tensors
    grad = _activation_backward(grad, passes, ctx.negative_slope)
    d = min(ctx.dilation, max(*x.shape[-2:], 1))  # as the kernel: beyond max(H, W) it reaches only padding
    if grad.numel() == 0 or x.numel() == 0:  # aten's backward refuses empty images
        grad_x, grad_weight = torch.zeros_like(x), torch.zeros_like(weight)
    else:
        grad_x, grad_weight, _ = torch.ops.aten.convolution_backward(
            grad, x, weight, None, [1, 1], [d, d], [d, d], False, [0, 0], 1, [True, True, False])
    return grad_x, grad_weight, grad.sum(dim=[0, 2, 3]), grad if ctx.has_residual else None, None, None


torch.library.register_autograd("dcvsm_ext::conv3x3_winograd", _winograd_backward, setup_context=_winograd_setup)
