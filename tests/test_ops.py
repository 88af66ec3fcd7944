"""The fused ops against their pure-PyTorch references and the authors' vectors: forward, gradients,
gradcheck, opcheck and torch.compile, on every device this build and machine have."""

import functools

import pytest
import torch
from hypothesis import given, settings, strategies as st

import dcvsm_ext
from dcvsm_ext import reference
from dcvsm_ext.testing import KITTI_SHAPES, OPS, make_inputs

from conftest import devices

# float64 must match the float64 reference to 1e-10; float32 must match the exact answer (the float64
# reference on the same float32 inputs) to 1e-5 relative. Comparing float32 with a float32 reference
# would measure the reference's rounding too (its norm-correlation gradient cancels badly for C = 1).
TOLERANCE = {torch.float64: 1e-10, torch.float32: 1e-5}


def assert_matches(actual, expected, tol, what):
    """max |actual - expected| <= tol * max(1, max |expected|), and every element written (no NaN)."""
    assert actual.shape == expected.shape, f"{what}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    assert actual.dtype == expected.dtype, f"{what}: dtype {actual.dtype} != {expected.dtype}"
    assert not actual.isnan().any(), f"{what}: NaN in the output"
    error = (actual - expected).abs().max().item() if actual.numel() else 0.0
    scale = max(1.0, expected.abs().max().item() if expected.numel() else 0.0)
    assert error <= tol * scale, f"{what}: max error {error:.3g} > {tol:.1g} x {scale:.3g}"


def forward_and_grads(fn, args, differentiable, grad_out=None, seed=1):
    """Runs fn, then backpropagates a random upstream gradient; returns (output, gradients)."""
    args = list(args)
    for i in differentiable:
        args[i] = args[i].detach().clone().requires_grad_(True)
    out = fn(*args)
    if grad_out is None:
        gen = torch.Generator().manual_seed(seed)
        grad_out = torch.randn(out.shape, dtype=out.dtype, generator=gen).to(out.device)
    grads = torch.autograd.grad(out, [args[i] for i in differentiable], grad_out)
    return out.detach(), grads


def upcast(args):
    return [a.double() if torch.is_tensor(a) else a for a in args]


def check_parity(op, shape, dtype, device, seed, contiguous):
    args, differentiable = make_inputs(op, shape, dtype, device, seed, contiguous)
    out_shape = getattr(dcvsm_ext, op)(*args).shape
    grad_out = torch.randn(out_shape, dtype=dtype, generator=torch.Generator().manual_seed(seed + 1))
    actual, actual_grads = forward_and_grads(getattr(dcvsm_ext, op), args, differentiable, grad_out.to(device))
    expected, expected_grads = forward_and_grads(getattr(reference, op), upcast(args), differentiable,
                                                 grad_out.double().to(device))
    tol = TOLERANCE[dtype]
    assert actual.dtype == dtype
    assert_matches(actual.double(), expected, tol, f"{op} {dtype} forward {shape}")
    for i, a, e in zip(differentiable, actual_grads, expected_grads):
        assert a.dtype == dtype
        assert_matches(a.double(), e, tol, f"{op} {dtype} grad of argument {i} {shape}")


@st.composite
def shapes(draw, op):
    """The issue's ranges: B 1-3, C 1-64 with G dividing C, D 1-64 (D > W included), H and W 1-40."""
    b = draw(st.integers(1, 3))
    if op == "context_upsample":  # the output is 4h x 4w, so h and w are drawn up to 10
        return dict(b=b, h=draw(st.integers(1, 10)), w=draw(st.integers(1, 10)))
    d, h, w = draw(st.integers(1, 64)), draw(st.integers(1, 40)), draw(st.integers(1, 40))
    if op == "topk_regression":
        return dict(b=b, d=d, h=h, w=w, k=draw(st.integers(1, min(d, 8))))
    c = draw(st.integers(1, 64))
    g = draw(st.sampled_from([n for n in range(1, c + 1) if c % n == 0]))
    return dict(b=b, c=c, g=g, d=d, h=h, w=w)


def parity_test(op):
    @settings(max_examples=50, deadline=None, database=None)
    @given(shape=shapes(op), seed=st.integers(0, 2**31 - 1), contiguous=st.booleans())
    def test(device, shape, seed, contiguous):
        for dtype in (torch.float64, torch.float32):
            check_parity(op, shape, dtype, device, seed, contiguous)

    return pytest.mark.parametrize("device", devices())(test)


test_gwc_volume_parity = parity_test("gwc_volume")
test_gwc_subtract_volume_parity = parity_test("gwc_subtract_volume")
test_norm_correlation_volume_parity = parity_test("norm_correlation_volume")
test_concat_volume_parity = parity_test("concat_volume")
test_topk_regression_parity = parity_test("topk_regression")
test_context_upsample_parity = parity_test("context_upsample")


# The authors' own vectors: (key in upstream["ops"], our op, argument names, output name, gradient names).
UPSTREAM = [
    ("gwc", "gwc_volume", ("left", "right", "maxdisp", "num_groups"), "volume", ("left", "right")),
    ("gwc_subtract", "gwc_subtract_volume", ("left", "right", "maxdisp", "num_groups"), "volume", ("left", "right")),
    ("norm_correlation", "norm_correlation_volume", ("left", "right", "maxdisp"), "volume", ("left", "right")),
    ("concat", "concat_volume", ("left", "right", "maxdisp"), "volume", ("left", "right")),
    ("topk_regression", "topk_regression", ("cost", "k"), "disparity", ("cost",)),
    ("context_upsample", "context_upsample", ("disparity", "weights"), "upsampled", ("disparity", "weights")),
]


@pytest.mark.parametrize("impl", ["ext", "reference"])
@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("key,op,arg_names,out_name,grad_names", UPSTREAM, ids=[u[0] for u in UPSTREAM])
def test_reproduces_authors_vectors(upstream, impl, device, key, op, arg_names, out_name, grad_names):
    vectors = upstream["ops"][key]
    args = [vectors[n].to(device) if torch.is_tensor(vectors[n]) else vectors[n] for n in arg_names]
    differentiable = [arg_names.index(n) for n in grad_names]
    grad_key = "grad_volume" if out_name == "volume" else f"grad_{out_name}"
    fn = getattr(dcvsm_ext if impl == "ext" else reference, op)
    out, grads = forward_and_grads(fn, args, differentiable, vectors[grad_key].to(device))
    assert out.dtype == torch.float64
    assert_matches(out.cpu(), vectors[out_name], 1e-10, f"{key} forward")
    for name, grad in zip(grad_names, grads):
        assert_matches(grad.cpu(), vectors[f"grad_{name}"], 1e-10, f"{key} grad_{name}")


TINY = {
    "gwc_volume": dict(b=2, c=4, g=2, d=4, h=3, w=5),
    "gwc_subtract_volume": dict(b=2, c=4, g=2, d=4, h=3, w=5),
    "norm_correlation_volume": dict(b=2, c=3, d=6, h=2, w=5),
    "concat_volume": dict(b=1, c=2, d=4, h=2, w=3),
    "topk_regression": dict(b=2, d=5, h=2, w=3, k=3),
    "context_upsample": dict(b=2, h=2, w=3),
}


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("op", OPS)
def test_gradcheck(op, seed, device):
    args, differentiable = make_inputs(op, TINY[op], torch.float64, device, seed)
    args = [a.requires_grad_(True) if i in differentiable else a for i, a in enumerate(args)]
    assert torch.autograd.gradcheck(getattr(dcvsm_ext, op), args, eps=1e-6, atol=1e-7)


def raw_op_args(op, args):
    """The wrappers drop the extra outputs of topk_regression; opcheck tests the raw ops."""
    return getattr(torch.ops.dcvsm_ext, op).default, args


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("requires_grad", [False, True])
@pytest.mark.parametrize("op", OPS)
def test_opcheck(op, requires_grad, device):
    args, differentiable = make_inputs(op, TINY[op], torch.float64, device, seed=3)
    args = [a.requires_grad_(requires_grad) if i in differentiable else a for i, a in enumerate(args)]
    raw, args = raw_op_args(op, args)
    torch.library.opcheck(raw, tuple(args))


@functools.cache
def compiled(op):
    return torch.compile(getattr(dcvsm_ext, op), fullgraph=True, dynamic=False)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("op", OPS)
def test_compile_matches_eager(op, device):
    args, differentiable = make_inputs(op, TINY[op], torch.float32, device, seed=4)
    eager, eager_grads = forward_and_grads(getattr(dcvsm_ext, op), args, differentiable)
    out, grads = forward_and_grads(compiled(op), args, differentiable)
    torch.testing.assert_close(out, eager, rtol=0, atol=0)
    for g, e in zip(grads, eager_grads):
        torch.testing.assert_close(g, e, rtol=0, atol=0)


def test_max_disp_larger_than_width_is_zero_beyond_width():
    args, _ = make_inputs("gwc_volume", dict(b=1, c=4, g=2, d=9, h=2, w=5), torch.float64, "cpu", seed=5)
    volume = dcvsm_ext.gwc_volume(*args)
    assert volume.shape == (1, 2, 9, 2, 5)
    assert volume[:, :, 5:].abs().max() == 0
    x = torch.arange(5)
    for d in range(5):  # zero exactly where x < d, nonzero elsewhere (random features)
        assert (volume[:, :, d, :, x < d] == 0).all() and (volume[:, :, d, :, x >= d] != 0).all()


def test_outputs_are_fresh_tensors():
    args, _ = make_inputs("concat_volume", dict(b=1, c=2, d=1, h=2, w=3), torch.float64, "cpu", seed=6)
    volume = dcvsm_ext.concat_volume(*args)
    assert volume.data_ptr() not in (args[0].data_ptr(), args[1].data_ptr())
    before = volume.clone()
    args[0].add_(1.0)
    assert torch.equal(volume, before)


def test_topk_regression_prefers_smaller_disparity_at_ties():
    cost = torch.zeros(1, 4, 1, 1, dtype=torch.float64)
    cost[0, [1, 3], 0, 0] = 1.0  # two equal maxima: k=1 takes the first
    assert dcvsm_ext.topk_regression(cost, k=1).item() == 1.0
    # A displaced cost moving down a rank keeps disparity order among equals: [0, 0, 1] -> 2, 0, 1.
    _, indices, _ = torch.ops.dcvsm_ext.topk_regression(torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1), 3)
    assert indices.flatten().tolist() == [2, 0, 1]


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("d", [4, 17, 48, 200])  # an unstable sort keeps index order only for short rows
def test_topk_regression_ties_match_the_reference(device, d):
    """Exactly equal costs (textureless or zero-padded regions): fused and reference both take the
    smaller disparity first, for flat rows and for random ties."""
    flat = torch.zeros(1, d, 2, 3, dtype=torch.float64, device=device)
    assert dcvsm_ext.topk_regression(flat, 2).eq(0.5).all() and reference.topk_regression(flat, 2).eq(0.5).all()
    cost = torch.randint(0, 3, (2, d, 4, 5), generator=torch.Generator().manual_seed(d)).double().to(device)
    got, expected = dcvsm_ext.topk_regression(cost, 3), reference.topk_regression(cost, 3)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("k", [1, 2, 12])  # on CUDA: the register lists (k <= 8) and the selection passes
def test_topk_regression_ranks_nan_first_as_the_reference(device, k):
    """A NaN cost ranks above every other (as torch.topk): that pixel's disparity is NaN, as the
    reference's, and the other pixels are untouched."""
    cost = torch.randn(2, 16, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(8)).to(device)
    cost[0, 5, 1, 2] = float("nan")
    cost[1, 0, 0, 0] = cost[1, 15, 0, 0] = float("nan")
    cost[1, :, 2, 3] = float("nan")
    got, expected = dcvsm_ext.topk_regression(cost, k), reference.topk_regression(cost, k)
    nan = torch.zeros_like(got, dtype=torch.bool)
    nan[0, 0, 1, 2] = nan[1, 0, 0, 0] = nan[1, 0, 2, 3] = True
    assert torch.equal(got.isnan(), nan) and torch.equal(expected.isnan(), nan)
    torch.testing.assert_close(got[~nan], expected[~nan], rtol=0, atol=1e-12)
    _, indices, _ = torch.ops.dcvsm_ext.topk_regression(cost, k)
    assert indices[0, 0, 1, 2] == 5 and indices[1, 0, 0, 0] == 0  # the NaN first, the smaller index at ties
    assert indices[1, :, 2, 3].tolist() == list(range(k))


@pytest.mark.parametrize("device", devices())
@pytest.mark.parametrize("k", [2, 3, 12])
def test_topk_regression_with_fewer_than_k_finite_costs_as_the_reference(device, k):
    """-inf costs (masked disparities) rank in disparity order like any other equal costs: the indices
    are distinct, and an all -inf pixel's NaN gradient falls where the reference's does."""
    cost = torch.randn(1, 16, 1, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)).to(device)
    cost[0, :, 0, 0] = -float("inf")
    cost[0, :14, 0, 1] = -float("inf")  # two finite costs, at 14 and 15
    fused, ref = cost.clone().requires_grad_(), cost.clone().requires_grad_()
    got, expected = dcvsm_ext.topk_regression(fused, k), reference.topk_regression(ref, k)
    assert torch.equal(got.isnan(), expected.isnan()) and got[0, 0, 0, 0].isnan()
    torch.testing.assert_close(got[~got.isnan()], expected[~expected.isnan()], rtol=0, atol=1e-12)
    got.sum().backward()
    expected.sum().backward()
    assert torch.equal(fused.grad.isnan(), ref.grad.isnan())
    _, indices, _ = torch.ops.dcvsm_ext.topk_regression(cost, k)
    assert indices[0, :, 0, 0].tolist() == list(range(k))
    first = [14, 15] if cost[0, 14, 0, 1] >= cost[0, 15, 0, 1] else [15, 14]  # the finite ones, larger first
    assert indices[0, :, 0, 1].tolist() == [*first, *range(k - 2)]


def test_compiled_context_upsample_backward_with_channels_last_weights():
    disparity = torch.rand(1, 1, 2, 3, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(1, 9, 8, 12, dtype=torch.float64).contiguous(memory_format=torch.channels_last)
    weights.requires_grad_()
    f = torch.compile(lambda d, w: dcvsm_ext.context_upsample(d, w).pow(2).sum(), fullgraph=True, backend="aot_eager")
    got = torch.autograd.grad(f(disparity, weights), (disparity, weights))
    expected = torch.autograd.grad(dcvsm_ext.context_upsample(disparity, weights).pow(2).sum(), (disparity, weights))
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=0, atol=0)


@pytest.mark.parametrize("op, shapes", [
    ("context_upsample", [(0, 1, 2, 3), (0, 9, 8, 12)]),
    ("context_upsample", [(1, 1, 0, 3), (1, 9, 0, 12)]),
    ("conv3x3_winograd", [(1, 2, 0, 4), (3, 2, 3, 3), (3,)]),
    ("conv3x3_winograd", [(0, 2, 4, 4), (3, 2, 3, 3), (3,)]),
    ("conv3x3_winograd", [(1, 2, 4, 4), (0, 2, 3, 3), (0,)]),
])
def test_empty_sizes_agree_with_the_reference(op, shapes):
    args = [torch.rand(shape, dtype=torch.float64, requires_grad=True) for shape in shapes]
    got, expected = getattr(dcvsm_ext, op)(*args), getattr(reference, op)(*args)
    assert got.shape == expected.shape and got.numel() == 0
    for out in (got, expected):  # a graph to the inputs, as for any other size
        assert all(g is not None and g.eq(0).all() for g in torch.autograd.grad(out.sum(), args))


def test_conv3x3_reference_under_autocast_computes_in_the_input_dtype():
    x, weight, bias = torch.rand(1, 2, 5, 6), torch.rand(3, 2, 3, 3), torch.rand(3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = dcvsm_ext.conv3x3_winograd(x, weight, bias, None, 0.1)
        expected = reference.conv3x3_winograd(x, weight, bias, None, 0.1)
    assert got.dtype == expected.dtype == torch.float32
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("call", [
    lambda cpu, meta: torch.ops.dcvsm_ext.gwc_volume(cpu, meta, 3, 2),
    lambda cpu, meta: torch.ops.dcvsm_ext.concat_volume(meta, cpu, 3),
])
def test_raw_ops_refuse_a_meta_tensor_beside_a_real_one(call):
    # The dispatcher sends such a call to the fake kernel, which must not hand back uninitialised memory.
    cpu = torch.rand(1, 4, 3, 5)
    with pytest.raises(RuntimeError, match="all tensors must be on one device, got cpu, meta"):
        call(cpu, cpu.to("meta"))


def raw_calls(op, args):
    """(forward, backward) calling the raw ops: forward() -> outputs; backward(outputs, grad) -> the
    gradients, grad being the upstream gradient of the (first) output."""
    ops = torch.ops.dcvsm_ext
    fwd = getattr(ops, op)
    if op == "topk_regression":
        cost, k = args
        return lambda: fwd(cost, k), lambda out, g: ops.topk_regression_backward(g, out[1], out[2], cost.shape[1])
    if op == "context_upsample":
        return lambda: fwd(*args), lambda out, g: ops.context_upsample_backward(g, *args)
    if op == "concat_volume":
        return lambda: fwd(*args), lambda out, g: ops.concat_volume_backward(g)
    return lambda: fwd(*args), lambda out, g: getattr(ops, f"{op}_backward")(g, *args)


def as_tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


@pytest.fixture
def unwritten_memory_is_poisoned():
    """torch's deterministic mode fills every new tensor (the kernels' at::empty too) with NaN, or
    the integer dtype's largest value: an output element a kernel does not write shows up."""
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
              torch.utils.deterministic.fill_uninitialized_memory)
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = True
    try:
        assert torch.empty(3).isnan().all()
        yield
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
        torch.utils.deterministic.fill_uninitialized_memory = before[2]


@pytest.mark.parametrize("op", OPS)
def test_every_output_element_is_written_on_the_cpu(op, unwritten_memory_is_poisoned):
    """At the KITTI working size (volumes of 115 MB: large blocks come from the OS zeroed, so a missed
    x < d zero would pass the parity tests)."""
    args, _ = make_inputs(op, KITTI_SHAPES[op], torch.float32, "cpu", seed=18)
    forward, backward = raw_calls(op, args)
    out = forward()
    for t in as_tuple(out):
        poison = t.isnan() if t.is_floating_point() else t == torch.iinfo(t.dtype).max
        assert not poison.any(), f"{op}: unwritten forward output"
    for t in as_tuple(backward(out, torch.randn_like(as_tuple(out)[0]))):
        assert not t.isnan().any(), f"{op}: unwritten gradient"


def test_empty_batch():
    args, _ = make_inputs("gwc_volume", dict(b=1, c=4, g=2, d=3, h=2, w=5), torch.float32, "cpu")
    left, right = args[0][:0], args[1][:0]
    assert dcvsm_ext.gwc_volume(left, right, 3, 2).shape == (0, 2, 3, 2, 5)


def test_every_raw_op_has_a_cpu_kernel_and_a_cuda_one_exactly_when_has_cuda():
    """has_cuda() looks at one op: every other one must agree, and a CPU-only torch has none."""
    names = sorted(n for n in torch._C._dispatch_get_all_op_names() if n.startswith("dcvsm_ext::"))
    ops = [*OPS, *(f"{op}_backward" for op in OPS), "conv_epilogue", "conv3x3_winograd"]
    assert names == sorted(f"dcvsm_ext::{op}" for op in ops)
    for name in names:
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CPU"), name
        assert torch._C._dispatch_has_kernel_for_dispatch_key(name, "CUDA") == dcvsm_ext.has_cuda(), name
    if torch.version.cuda is None:
        assert not dcvsm_ext.has_cuda()
