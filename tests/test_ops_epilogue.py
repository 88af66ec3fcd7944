"""conv_epilogue (bias + residual + LeakyReLU after a convolution, one pass) against its reference:
values bit for bit in float32/float64, the memory layout it returns, gradients, opcheck, torch.compile,
and its argument checks, on every device this build and machine have."""

import pytest
import torch
from hypothesis import given, settings, strategies as st

import dcvsm_ext
from dcvsm_ext import reference

from conftest import devices

LAYOUTS = {4: torch.channels_last, 5: torch.channels_last_3d}


def inputs(shape, dtype, device, seed, layout="contiguous", residual=True):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(shape, dtype=torch.float64, generator=gen)
    bias = torch.randn(shape[1], dtype=torch.float64, generator=gen)
    res = torch.randn(shape, dtype=torch.float64, generator=gen) if residual else None
    x, bias = x.to(device, dtype), bias.to(device, dtype)
    res = None if res is None else res.to(device, dtype)
    if layout == "channels_last":
        x = x.contiguous(memory_format=LAYOUTS[x.dim()])
    elif layout == "strided":  # every other column of a wider tensor: neither layout
        x = torch.cat((x, x), dim=-1)[..., ::2]
    return x, bias, res


@st.composite
def cases(draw):
    dims = draw(st.sampled_from([2, 3, 4, 5]))
    shape = [draw(st.integers(1, 3)), draw(st.integers(1, 9))] + [draw(st.integers(1, 7)) for _ in range(dims - 2)]
    layout = draw(st.sampled_from(["contiguous", "channels_last", "strided"] if dims >= 4 else ["contiguous", "strided"]))
    slope = draw(st.sampled_from([None, 0.0, 0.01, 0.2]))
    return shape, layout, slope, draw(st.booleans()), draw(st.integers(0, 2**31 - 1))


@pytest.mark.parametrize("device", devices())
@settings(max_examples=60, deadline=None, database=None)
@given(case=cases())
def test_matches_reference_bit_for_bit(device, case):
    shape, layout, slope, with_residual, seed = case
    for dtype in (torch.float64, torch.float32):
        x, bias, residual = inputs(shape, dtype, device, seed, layout, with_residual)
        out = dcvsm_ext.conv_epilogue(x, bias, residual, slope)
        expected = reference.conv_epilogue(x, bias, residual, slope)
        assert out.dtype == dtype and out.shape == x.shape
        assert torch.equal(out, expected), (shape, layout, slope, dtype, (out - expected).abs().max())


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
def test_large_tensors_split_across_threads(device, layout):
    """Large enough to be split over threads (the CPU kernel hands out runs of rows of ~16384 elements:
    pixels for channels-last, (batch, channel) planes for contiguous)."""
    x, bias, residual = inputs((3, 5, 37, 61), torch.float32, device, 5, layout)
    threads = torch.get_num_threads()
    torch.set_num_threads(3)  # several chunks even on a one-core machine
    try:
        out = dcvsm_ext.conv_epilogue(x, bias, residual, 0.01)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(out, reference.conv_epilogue(x, bias, residual, 0.01))


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_residual_in_another_layout(device, layout):
    """The residual is read in x's layout whatever its own (a copy when they differ)."""
    x, bias, residual = inputs((2, 6, 5, 7), torch.float32, device, 6, "channels_last")
    other = {"contiguous": residual.contiguous(), "channels_last": residual.contiguous(memory_format=torch.channels_last),
             "strided": residual.new_zeros(2, 6, 5, 14)[..., ::2].copy_(residual)}[layout]
    assert torch.equal(dcvsm_ext.conv_epilogue(x, bias, other, 0.1), reference.conv_epilogue(x, bias, residual, 0.1))


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("slope", [None, 0.0, 0.1])
def test_special_values(device, slope):
    """NaN stays NaN; ReLU (slope 0) of -inf is 0 as nn.ReLU gives (v * 0 would be NaN); LeakyReLU of
    -inf is -inf; infinities pass without activation."""
    x = torch.tensor([[float("-inf"), float("nan"), -1.0, 0.0, 2.0, float("inf")]], device=device)
    out = dcvsm_ext.conv_epilogue(x.view(1, 1, 6), torch.zeros(1, device=device), None, slope).view(-1)
    expected = {None: [float("-inf"), float("nan"), -1.0, 0.0, 2.0, float("inf")],
                0.0: [0.0, float("nan"), 0.0, 0.0, 2.0, float("inf")],
                0.1: [float("-inf"), float("nan"), -0.1, 0.0, 2.0, float("inf")]}[slope]
    torch.testing.assert_close(out.cpu(), torch.tensor(expected), equal_nan=True)
    if slope == 0.0:
        torch.testing.assert_close(out.cpu(), torch.relu(x.view(-1)).cpu(), equal_nan=True)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("shape", [(2, 8, 5, 7), (1, 6, 3, 4, 5)], ids=["4d", "5d"])
def test_layout_of_the_output(device, shape):
    """Dense channels-last x keeps its layout (no copy in, none out); any other x gives contiguous."""
    fmt = LAYOUTS[len(shape)]
    x, bias, residual = inputs(shape, torch.float32, device, 0, "channels_last")
    assert dcvsm_ext.conv_epilogue(x, bias, residual.contiguous(), 0.01).is_contiguous(memory_format=fmt)
    assert dcvsm_ext.conv_epilogue(x.contiguous(), bias).is_contiguous()
    strided, _, _ = inputs(shape, torch.float32, device, 0, "strided")
    out = dcvsm_ext.conv_epilogue(strided, bias, None, 0.0)
    assert out.is_contiguous() and torch.equal(out, reference.conv_epilogue(strided, bias, None, 0.0))


@pytest.mark.parametrize("device", devices())
def test_known_values(device):
    """Hand-computed: channel 0 has bias 1, channel 1 has bias -2; LeakyReLU(0.5) after the residual."""
    x = torch.tensor([[[1.0, -3.0], [4.0, 0.5]]], device=device)  # [1, 2, 2]
    bias = torch.tensor([1.0, -2.0], device=device)
    residual = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]], device=device)
    out = dcvsm_ext.conv_epilogue(x, bias, residual, 0.5)
    assert out.tolist() == [[[2.0, -0.5], [1.0, -0.75]]]
    assert dcvsm_ext.conv_epilogue(x, bias).tolist() == [[[2.0, -2.0], [2.0, -1.5]]]


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("slope", [None, 0.0, 0.1])
@pytest.mark.parametrize("with_residual", [False, True])
def test_gradcheck(device, slope, with_residual):
    x, bias, residual = inputs((2, 3, 4, 5), torch.float64, device, 1, "channels_last", with_residual)
    x = x + 0.1 * torch.sign(x)  # keep clear of the activation's kink at 0
    args = [t.requires_grad_(True) for t in (x, bias, residual) if t is not None]

    def fn(*tensors):
        return dcvsm_ext.conv_epilogue(tensors[0], tensors[1], tensors[2] if with_residual else None, slope)

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("slope", [None, 0.0, 0.1])
@pytest.mark.parametrize("op", ["conv_epilogue", "conv3x3_winograd"])
def test_the_output_may_be_changed_in_place(device, slope, op):
    """`out += skip` after the fused op, as after a convolution and F.leaky_relu (which saves its input,
    not its output): autograd neither refuses it (a saved output, an output that is a view) nor gets a
    gradient other than the reference's without the in-place add."""
    x, bias, skip = inputs((2, 4, 5, 6), torch.float64, device, 3, "channels_last")
    weight = torch.randn(4, 4, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4)).to(device)
    leaves = [t.requires_grad_(True) for t in (x, weight, bias)]

    def forward(impl, in_place):
        args = (x, weight, bias) if op == "conv3x3_winograd" else (x, bias)
        out = getattr(impl, op)(*args, None, slope)
        out = out.add_(skip) if in_place else out + skip
        return torch.autograd.grad((out * out).sum(), leaves, allow_unused=True)

    for ours, theirs in zip(forward(dcvsm_ext, True), forward(reference, False)):
        if theirs is None:  # conv_epilogue takes no weight
            assert ours is None
        else:
            torch.testing.assert_close(ours, theirs)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "strided"])
def test_opcheck(device, layout):
    x, bias, residual = inputs((2, 3, 4, 5), torch.float64, device, 2, layout)
    for args in ((x, bias, residual, 0.01), (x, bias, None, None)):
        torch.library.opcheck(torch.ops.dcvsm_ext.conv_epilogue.default, args)


@pytest.mark.parametrize("device", devices())
def test_compile_matches_eager(device):
    x, bias, residual = inputs((1, 4, 3, 5, 6), torch.float32, device, 3, "channels_last")
    compiled = torch.compile(dcvsm_ext.conv_epilogue, fullgraph=True, dynamic=False)
    assert torch.equal(compiled(x, bias, residual, 0.01), dcvsm_ext.conv_epilogue(x, bias, residual, 0.01))


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and dcvsm_ext.has_cuda()), reason="needs a CUDA build and GPU")
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
@pytest.mark.parametrize("offset", [0, 1], ids=["aligned", "unaligned"])
@pytest.mark.parametrize("layout", ["contiguous", "channels_last"])
@pytest.mark.parametrize("slope", [None, 0.0, 0.01])
def test_vector_and_scalar_paths_on_cuda(dtype, offset, layout, slope):
    """Aligned storage takes the vector accesses, storage offset by one element the scalar ones, on
    sizes that are not a multiple of the vectors; 16-bit types are summed in float32 and rounded
    once (within one rounding of the exact result), float32 is the torch ops' exactly."""
    x, bias, residual = inputs((2, 5, 3, 7), torch.float64, "cuda", 4, "contiguous")
    flat = torch.zeros(offset + x.numel(), dtype=dtype, device="cuda")
    xs = flat[offset:].view(x.shape).copy_(x)
    if layout == "channels_last":  # a dense NHWC tensor on the offset storage
        xs = flat[offset:].view(2, 3, 7, 5).copy_(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
    out = dcvsm_ext.conv_epilogue(xs, bias.to(dtype), residual.to(dtype), slope)
    exact = reference.conv_epilogue(xs.double(), bias.to(dtype).double(), residual.to(dtype).double(), slope)
    assert out.dtype == dtype and out.shape == x.shape
    if dtype == torch.float32:
        assert torch.equal(out, reference.conv_epilogue(xs, bias.to(dtype), residual.to(dtype), slope))
    else:
        eps = torch.finfo(dtype).eps
        assert ((out.double() - exact).abs() <= eps * exact.abs() + 1e-6).all()


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and dcvsm_ext.has_cuda()), reason="needs a CUDA build and GPU")
def test_unaligned_residual_on_cuda():
    x, bias, residual = inputs((2, 5, 3, 8), torch.float32, "cuda", 7, "contiguous")
    flat = torch.zeros(1 + residual.numel(), device="cuda")
    shifted = flat[1:].view(residual.shape).copy_(residual)
    assert torch.equal(dcvsm_ext.conv_epilogue(x, bias, shifted, 0.01), reference.conv_epilogue(x, bias, residual, 0.01))


@pytest.mark.parametrize("args,error,match", [
    (lambda x, b: (x.long(), b), TypeError, "x must be a floating tensor"),
    (lambda x, b: (x[0, 0, 0], b), ValueError, "x must be \\[B, C, ...\\] \\(at least 2-D\\), got shape \\(5,\\)"),
    (lambda x, b: (x, b[:2]), ValueError, "bias must have one value per channel of x \\(3\\)"),
    (lambda x, b: (x, b.view(1, 3)), ValueError, "bias must be a 1-D tensor"),
    (lambda x, b: (x, b.double()), TypeError, "x and bias must have the same dtype"),
    (lambda x, b: (x, b, x[:, :2]), ValueError, "residual must be shaped like x"),
    (lambda x, b: (x, b, None, -0.1), ValueError, "negative_slope must be >= 0"),
    (lambda x, b: (x, b, None, "0.1"), TypeError, "negative_slope must be a float or None"),
    # float32 would round it to 0 (then taken for ReLU) or to inf
    (lambda x, b: (x, b, None, 1e-50), ValueError, "negative_slope 1e-50 is outside float32's normal range"),
    (lambda x, b: (x, b, None, 1e39), ValueError, "negative_slope 1e.39 is outside float32's normal range"),
])
def test_bad_arguments(args, error, match):
    x, bias = torch.randn(2, 3, 4, 5), torch.randn(3)
    with pytest.raises(error, match=match):
        dcvsm_ext.conv_epilogue(*args(x, bias))
    with pytest.raises(error, match=match):
        reference.conv_epilogue(*args(x, bias))


def test_a_slope_float32_cannot_hold_is_fine_in_float64():
    x, bias = torch.randn(2, 3, 4, 5, dtype=torch.float64), torch.randn(3, dtype=torch.float64)
    x[0, 0, 0, 0] = -float("inf")
    got, expected = dcvsm_ext.conv_epilogue(x, bias, None, 1e-50), reference.conv_epilogue(x, bias, None, 1e-50)
    torch.testing.assert_close(got, expected, rtol=0, atol=0, equal_nan=True)


def test_raw_op_checks_its_arguments():
    """Called directly (no Python checks), the kernel still refuses what it cannot index."""
    with pytest.raises(ValueError, match="negative_slope 1e-50 is outside float32's normal range"):
        torch.ops.dcvsm_ext.conv_epilogue(torch.randn(2, 3, 4), torch.randn(3), None, 1e-50)
    with pytest.raises(ValueError, match="bias must have C = 3 elements"):
        torch.ops.dcvsm_ext.conv_epilogue(torch.randn(2, 3, 4), torch.randn(4), None, None)
    with pytest.raises(ValueError, match="residual must be shaped like x"):
        torch.ops.dcvsm_ext.conv_epilogue(torch.randn(2, 3, 4), torch.randn(3), torch.randn(2, 3, 5), 0.1)
