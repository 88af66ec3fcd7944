"""The CPU group-wise volumes on channels-last (NHWC) inputs: they compute straight from NHWC into a
channels_last_3d volume, with the same bits as the NCHW path and as an in-order sum over channels
written out here, forward and backward, and agree with the reference."""

import pytest
import torch

import dcvsm_ext
from dcvsm_ext import reference

OPS = ("gwc_volume", "gwc_subtract_volume")
CL3D = torch.channels_last_3d

# (b, c, g, d, h, w): batch 2, W < D, D not a multiple of 4 (the kernel blocks 4 disparities), one group
# and one channel per group, odd widths, and rows long enough (W * G elements) for full 16-wide blocks.
SHAPES = [
    (2, 8, 4, 5, 3, 7),
    (1, 6, 1, 9, 2, 5),
    (2, 6, 6, 7, 4, 11),
    (1, 12, 3, 12, 2, 33),
    (1, 40, 20, 10, 2, 13),
]


def nhwc(t):
    return t.contiguous(memory_format=torch.channels_last)


def features(shape, dtype, seed):
    """Two random NCHW feature maps [B, C, H, W]."""
    b, c, _, _, h, w = shape
    gen = torch.Generator().manual_seed(seed)
    return (torch.randn(b, c, h, w, dtype=dtype, generator=gen), torch.randn(b, c, h, w, dtype=dtype, generator=gen))


def run(op, left, right, d, g):
    """The op, after freeing a NaN-filled block of the output's size: the allocator tends to hand that
    memory to the output, so an element the kernel forgets to write shows up as NaN, not as a lucky 0."""
    b, _, h, w = left.shape
    poison = torch.full([b * g * d * h * w], float("nan"), dtype=left.dtype)
    del poison
    return getattr(dcvsm_ext, op)(left, right, d, g)


def in_order(op, left, right, max_disp, g):
    """The volume as the kernels define it, bit for bit: for each group, the terms of its channels added
    one at a time in channel order starting from 0 (one rounding per product, difference and sum), then
    divided by the channel count for gwc; 0 where x < d. (torch's mean in the reference reduces in
    another order at some small shapes, so the reference is compared to a tolerance only.)"""
    b, c, h, w = left.shape
    cpg = c // g
    out = left.new_zeros(b, g, max_disp, h, w)
    for d in range(min(max_disp, w)):
        l, r = left[..., d:], right[..., :w - d]
        acc = left.new_zeros(b, g, h, w - d)
        for k in range(cpg):  # channel k of every group: g * cpg + k
            lk, rk = l[:, k::cpg], r[:, k::cpg]
            acc = acc + (lk * rk if op == "gwc_volume" else (lk - rk) * (lk - rk))
        out[:, :, d, :, d:] = acc / cpg if op == "gwc_volume" else acc
    return out


def assert_exact(actual, expected, what):
    assert torch.equal(actual, expected), f"{what}: max diff {(actual - expected).abs().max()}"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "b{}c{}g{}d{}h{}w{}".format(*s))
@pytest.mark.parametrize("op", OPS)
def test_channels_last_is_bit_identical(op, shape, dtype):
    _, _, g, d, _, _ = shape
    left, right = features(shape, dtype, seed=sum(shape))
    out = run(op, nhwc(left), nhwc(right), d, g)
    contiguous = run(op, left, right, d, g)
    assert out.is_contiguous(memory_format=CL3D) and (g == 1 or not out.is_contiguous())  # G = 1: the same memory
    assert contiguous.is_contiguous()
    assert_exact(out, contiguous, "NHWC vs NCHW")
    assert_exact(out, in_order(op, left, right, d, g), "NHWC vs the in-order sum")
    expected = getattr(reference, op)(left.double(), right.double(), d, g)
    torch.testing.assert_close(out.double(), expected, rtol=1e-5 if dtype == torch.float32 else 1e-12, atol=1e-5)


@pytest.mark.parametrize("op", OPS)
def test_mixed_layouts_take_the_contiguous_path(op):
    shape = (2, 8, 2, 6, 3, 9)
    left, right = features(shape, torch.float32, seed=1)
    expected = in_order(op, left, right, 6, 2)
    for a, b in ((nhwc(left), right), (left, nhwc(right))):
        out = run(op, a, b, 6, 2)
        assert out.is_contiguous()
        assert_exact(out, expected, "mixed layouts")


@pytest.mark.parametrize("op", OPS)
def test_strided_slices_of_nhwc_tensors(op):
    """Views of NHWC tensors (every other channel, an offset window, every other column) are read in
    place through their strides; the result is that of their contiguous copies."""
    gen = torch.Generator().manual_seed(2)
    b, c, h, w, d, g = 2, 6, 3, 9, 5, 3
    base_l = nhwc(torch.randn(b, 2 * c, h + 2, 2 * w + 3, generator=gen))
    base_r = nhwc(torch.randn(b, 2 * c, h + 2, 2 * w + 3, generator=gen))
    for view in (lambda t: t[:, ::2, 1:h + 1, 2:w + 2], lambda t: t[:, c:, :h, 1::2][..., :w]):
        left, right = view(base_l), view(base_r)
        assert not left.is_contiguous(memory_format=torch.channels_last)
        out = run(op, left, right, d, g)
        assert out.is_contiguous(memory_format=CL3D)  # the NHWC path ran, on the views themselves
        assert_exact(out, run(op, left.contiguous(), right.contiguous(), d, g), "NHWC views vs NCHW copies")
        assert_exact(out, in_order(op, left, right, d, g), "NHWC views vs the in-order sum")


@pytest.mark.parametrize("op", OPS)
def test_ambiguous_layouts_keep_contiguous_volumes(op):
    """For C = 1 or H = W = 1 NHWC and NCHW are the same memory: the volume stays contiguous."""
    gen = torch.Generator().manual_seed(3)
    for b, c, h, w, g in ((2, 1, 3, 5, 1), (2, 4, 1, 1, 2)):
        left, right = (nhwc(torch.randn(b, c, h, w, generator=gen)) for _ in range(2))
        out = run(op, left, right, 3, g)
        assert out.is_contiguous()
        assert_exact(out, in_order(op, left, right, 3, g), "ambiguous layout")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("op", OPS)
def test_backward_with_channels_last_inputs(op, dtype):
    """The gradients do not depend on the inputs' layout nor on that of the upstream gradient."""
    shape = (2, 8, 4, 5, 3, 7)
    _, _, g, d, _, _ = shape
    left, right = features(shape, dtype, seed=4)
    out_shape = (2, g, d, 3, 7)
    grad_out = torch.randn(out_shape, dtype=dtype, generator=torch.Generator().manual_seed(5))

    def grads(a, b, upstream):
        a, b = a.detach().clone().requires_grad_(True), b.detach().clone().requires_grad_(True)
        return torch.autograd.grad(getattr(dcvsm_ext, op)(a, b, d, g), [a, b], upstream)

    expected = grads(left, right, grad_out)
    for upstream in (grad_out, grad_out.contiguous(memory_format=CL3D)):
        for actual, want in zip(grads(nhwc(left), nhwc(right), upstream), expected):
            assert torch.equal(actual, want)


@pytest.mark.parametrize("op", OPS)
def test_opcheck_channels_last(op):
    """opcheck compares the fake kernel's strides with the real ones (channels_last_3d for two NHWC
    inputs, contiguous for mixed layouts and for C = 1)."""
    left, right = features((2, 4, 2, 4, 3, 5), torch.float64, seed=6)
    mono_l, mono_r = features((2, 1, 1, 4, 3, 5), torch.float64, seed=7)
    for args in ((nhwc(left), nhwc(right), 4, 2), (nhwc(left), right, 4, 2), (nhwc(mono_l), nhwc(mono_r), 4, 1)):
        torch.library.opcheck(getattr(torch.ops.dcvsm_ext, op).default, args)


@pytest.mark.parametrize("op", OPS)
def test_opcheck_backward_of_channels_last_inputs(op):
    """The backward ops make their inputs contiguous and return contiguous gradients: the fake kernel
    must say so for NHWC inputs too (else compiled training graphs assert on strides)."""
    left, right = (nhwc(t) for t in features((2, 4, 2, 4, 3, 5), torch.float64, seed=8))
    grad = torch.randn(2, 2, 4, 3, 5, dtype=torch.float64).contiguous(memory_format=CL3D)
    torch.library.opcheck(getattr(torch.ops.dcvsm_ext, f"{op}_backward").default, (grad, left, right, 4, 2))


@pytest.mark.parametrize("op", OPS)
def test_compiled_backward_on_channels_last_inputs(op):
    left, right = (nhwc(t).requires_grad_(True) for t in features((1, 6, 3, 5, 3, 7), torch.float64, seed=9))

    def loss(l, r):
        return (getattr(dcvsm_ext, op)(l, r, 5, 3) ** 2).sum()

    compiled = torch.autograd.grad(torch.compile(loss, fullgraph=True, dynamic=False)(left, right), (left, right))
    eager = torch.autograd.grad(loss(left, right), (left, right))
    for c, e in zip(compiled, eager):
        torch.testing.assert_close(c, e, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("op", OPS)
def test_compile_channels_last_matches_eager(op):
    """The op on NHWC inputs inside a compiled graph, followed by a slice and pointwise ops (which
    compiled and eager code round alike)."""
    left, right = (nhwc(t) for t in features((1, 6, 3, 5, 3, 7), torch.float32, seed=7))

    def fn(a, b):
        return getattr(dcvsm_ext, op)(a, b, 5, 3)[:, :, 1:] * 2.0 + 1.0

    compiled = torch.compile(fn, fullgraph=True, dynamic=False)
    assert torch.equal(compiled(left, right), fn(left, right))
