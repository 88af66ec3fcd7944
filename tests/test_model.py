"""The network: structure of every variant, the authors' vectors, ext vs reference, compile, errors.

`upstream` (tests/conftest.py) holds the authors' checkpoint and outputs, tests/data/upstream_vectors.pt.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

import dcvsmnet
from dcvsmnet import VARIANTS, DCVSMNet, DCVSMNetConfig, get_ops
from dcvsmnet.checkpoint import _AUTHORS_DEAD

_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


def _has_ext() -> bool:
    try:
        get_ops("ext")
    except ImportError:
        return False
    return True


HAS_EXT = _has_ext()
requires_ext = pytest.mark.skipif(not HAS_EXT, reason="dcvsm_ext's compiled ops are not built")
OPS = ["reference", pytest.param("ext", marks=requires_ext)]


def _images(batch: int, h: int, w: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, h, w, generator=g), torch.randn(batch, 3, h, w, generator=g)


def _randomize_batchnorm(model: torch.nn.Module, seed: int) -> None:
    """Random BatchNorm affine parameters and running statistics, so eval mode is not a no-op."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.weight.data = 0.5 + torch.rand(m.weight.shape, generator=g)
            m.bias.data = 0.2 * torch.randn(m.bias.shape, generator=g)
            m.running_mean = 0.2 * torch.randn(m.running_mean.shape, generator=g)
            m.running_var = 0.5 + torch.rand(m.running_var.shape, generator=g)


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts(upstream):
    model = DCVSMNet(ops="reference")
    assert _count(model.features) == 3_320_352
    # The authors' count includes a BatchNorm3d(1) in each hourglass's last transposed conv that their
    # BasicConv(bn=False) creates and never calls; we build no such layer.
    authors = upstream["checkpoint"]["model"]
    authors_params = {k: v.numel() for k, v in authors.items() if not k.endswith(_BUFFERS)}
    assert sum(authors_params.values()) == upstream["num_parameters"] == 4_287_072
    dead = sum(n for k, n in authors_params.items() if _AUTHORS_DEAD.match(k.removeprefix("module.")))
    assert dead == 4
    assert _count(model) == 4_287_072 - dead


# The vectors are the authors' float32 results from random weights, which amplify float32 rounding: a
# 1-ulp change in one volume moves the train-mode quarter output by ~1e-4 px, and the eval output sits
# on a near-tie of the top-2 selection (two costs 3e-8 apart at one quarter-resolution pixel, whose
# flip moves 144 full-resolution pixels by 1.1 px). So two checks:
# - bit for bit in float32 (1e-4 px), where the CPU's float32 convolutions round as on the machine that
#   made the vectors: Intel's AVX512 kernels (every Intel machine of the sessions up to 2026-12-13).
#   AMD's EPYCs round otherwise, so the check is skipped there: on an AVX2-only one the reference ops
#   are 1.1 px off at those 144 pixels and up to 1.9e-3 px off in train mode (measured 2026-12-17); on
#   an AVX512 one (avx512_bf16, 2026-12-20) 1.1 px at the same 144 pixels, 1.3e-4 px (train full) and
#   2.9e-4 px (train quarter), the capability torch reports being the same "AVX512" as Intel's; there
#   the fused ops are 3.3 px off at those pixels (2026-12-21: the pixel's 2nd to 4th costs lie within
#   2 ulp, ties in float32 at 0.2023409605, and each rounding picks another second). The
#   fused volumes sum each group's channels in order, as torch does for most elements, but torch's
#   reduction changes order on the tail of each slice (an internal, machine-dependent blocking), so they
#   differ by an ulp on a few elements; measured on AVX512: eval 2.3e-5 px, train full 5.3e-5 px, train
#   quarter 1.45e-4 px at 2 of 512 pixels, against the 1e-4 px target. That check is kept, strict: it
#   fails loudly (XPASS) the day it passes.
# - on every machine, in float64: eval within 1e-4 px except where a top-2 choice is within rounding of
#   a tie, train mode within the vectors' own float32 error (1.5e-3 px from the float64 result).
_AUTHORS_VECTORS_OPS = [
    "reference",
    pytest.param("ext", marks=pytest.mark.xfail(
        strict=True, reason="float32 rounding order vs torch's reduction; quarter output off by 1.45e-4 px")),
]


def _cpu_vendor() -> str:
    """The x86 vendor string (GenuineIntel, AuthenticAMD) from /proc/cpuinfo; "" where there is none."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


_ROUNDS_LIKE_THE_VECTORS = _cpu_vendor() == "GenuineIntel" and torch.backends.cpu.get_cpu_capability() == "AVX512"


@pytest.mark.skipif(not _ROUNDS_LIKE_THE_VECTORS, reason="float32 kernels other than Intel's AVX512 ones round "
                    "otherwise; test_reproduces_authors_vectors_in_float64 runs instead")
@pytest.mark.parametrize("ops", _AUTHORS_VECTORS_OPS)
def test_reproduces_authors_vectors(upstream, ops):
    model = dcvsmnet.load_checkpoint(upstream["checkpoint"], ops=ops)
    assert model.config == VARIANTS[upstream["cost_volumes"]]
    assert model.config.max_disp == upstream["maxdisp"]
    with torch.no_grad():
        disp = model(upstream["left"], upstream["right"])
        torch.testing.assert_close(disp, upstream["disp_eval"], rtol=0, atol=1e-4)
        model.train()  # BatchNorm on batch statistics, as the vectors were made
        full, quarter = model(upstream["left"], upstream["right"])
    torch.testing.assert_close(full, upstream["disp_train_full"], rtol=0, atol=1e-4)
    torch.testing.assert_close(quarter, upstream["disp_train_quarter"], rtol=0, atol=1e-4)


def _record_costs(model: DCVSMNet) -> list:
    """Makes `model` append each cost its top-k regression receives to the returned list."""
    costs, ops = [], model.ops

    def topk_regression(cost, k):
        costs.append(cost)
        return ops.topk_regression(cost, k)

    recording = dataclasses.replace(ops, topk_regression=topk_regression)
    for m in model.modules():
        if getattr(m, "ops", None) is ops:
            m.ops = recording
    return costs


@pytest.mark.parametrize("ops", OPS)
def test_reproduces_authors_vectors_in_float64(upstream, ops):
    model = dcvsmnet.load_checkpoint(upstream["checkpoint"], ops=ops).double()
    left, right = upstream["left"].double(), upstream["right"].double()
    costs = _record_costs(model)
    with torch.no_grad():
        disp = model(left, right)
        model.train()
        full, quarter = model(left, right)
    # Near-ties: the 2nd and 3rd largest costs closer than float32 rounding (costs are ~0.2-0.5, an ulp
    # 3e-8); each quarter-resolution pixel feeds the 3x3 context neighbourhood of 4x4 full ones.
    top = costs[0].topk(3, dim=1).values
    near_tie = (top[:, 1] - top[:, 2] < 1e-6).double().unsqueeze(1)
    assert near_tie.sum() <= 16, near_tie.sum()  # measured: 11 of 512
    spread = torch.nn.functional.max_pool2d(near_tie, 3, stride=1, padding=1)
    decided = torch.nn.functional.interpolate(spread, scale_factor=4).squeeze(1) == 0
    error = (disp - upstream["disp_eval"].double()).abs()
    assert error[decided].max() <= 1e-4, error[decided].max()  # measured: 3.0e-5
    assert decided.float().mean() > 0.7, decided.float().mean()  # measured: 0.83
    torch.testing.assert_close(full, upstream["disp_train_full"].double(), rtol=0, atol=3e-3)  # measured: 6.0e-4
    torch.testing.assert_close(quarter, upstream["disp_train_quarter"].double(), rtol=0, atol=3e-3)  # 1.5e-3


# Stem input channels of each volume kind (320 features in 20 groups; 12 compressed channels).
_STEM_CHANNELS = {"gwc": 20, "gwc_subtract": 20, "norm_correlation": 1, "concat": 24}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_builds_and_runs(name):
    config = VARIANTS[name]
    torch.manual_seed(0)
    model = DCVSMNet.from_config(config, ops="reference")
    assert model.config == config and model.config.name == name
    assert [b.stem.conv.in_channels for b in model.branches] == [_STEM_CHANNELS[v] for v in config.cost_volumes]
    assert [len(b.hourglass.coupling) for b in model.branches] == [0, config.coupling_scales][: len(config.cost_volumes)]
    left, right = _images(2, 32, 64, seed=1)
    with torch.no_grad():
        disp = model.eval()(left, right)
        full, quarter = model.train()(left, right)
    assert disp.shape == full.shape == (2, 32, 64) and quarter.shape == (2, 8, 16)
    for t in (disp, full, quarter):
        assert torch.isfinite(t).all()
        assert t.min() >= 0 and t.max() <= config.max_disp - 4 + 1e-4  # convex combinations of 0..D/4-1, times 4


def test_variants_differ_in_the_documented_way():
    volumes = {name: c.cost_volumes for name, c in VARIANTS.items()}
    assert len({(c.cost_volumes, c.coupling_scales) for c in VARIANTS.values()}) == len(VARIANTS)
    assert volumes["baseline"] == volumes["gwc_and_norm_correlation"] and VARIANTS["baseline"].coupling_scales == 0
    assert [VARIANTS[f"gwc_and_norm_correlation_coupling_{n}"].coupling_scales for n in (1, 2)] == [1, 2]
    assert volumes["single_gwc"] == ("gwc",) and volumes["single_norm_correlation"] == ("norm_correlation",)
    assert dcvsmnet.get_variant("gwc_substract_and_concat") is VARIANTS["gwc_subtract_and_concat"]


def test_coupling_scales_change_the_output():
    """Coupling at 1, 2, 3 scales adds modules coarsest first, each of which changes the result. In
    float64: the coarsest module moves this random network's disparity by only 1.7e-4 px (then 15 and
    71 px), which float32 rounding can hide or mimic."""
    left, right = (t.double() for t in _images(1, 32, 64, seed=2))
    torch.manual_seed(0)
    full = DCVSMNet(ops="reference").eval()
    _randomize_batchnorm(full, seed=3)
    outputs = []
    for n in range(4):
        model = DCVSMNet(coupling_scales=n, ops="reference").eval()
        own = model.state_dict()
        model.load_state_dict({k: v for k, v in full.state_dict().items() if k in own}, strict=True)
        widths = [c.lower[1].in_channels for c in model.branches[1].hourglass.coupling]
        assert widths == [48, 32, 16][:n]
        with torch.no_grad():
            outputs.append(model.double()(left, right))
    for a, b in zip(outputs, outputs[1:]):
        assert (a - b).abs().max() > 1e-5  # far above float64 rounding


def _ext_and_reference_models(config: DCVSMNetConfig, seed: int):
    """The same random float64 weights on both op sets.

    float64 because the network amplifies rounding: the float32 reference is itself ~1e-3 px from
    the float64 result in train mode, and a last-bit change in a cost can flip a top-2 choice.
    In float64 the two implementations must agree to ~1e-12, so any real difference shows.
    """
    torch.manual_seed(seed)
    reference = DCVSMNet.from_config(config, ops="reference")
    _randomize_batchnorm(reference, seed)
    reference.double()
    ext = DCVSMNet.from_config(config, ops="ext").double()
    ext.load_state_dict(reference.state_dict())
    return reference, ext


@requires_ext
@pytest.mark.parametrize("name, size", [("gwc_and_norm_correlation", (32, 128)), ("gwc_subtract_and_concat", (32, 64))])
def test_ext_matches_reference_eval_and_train(name, size):
    reference, ext = _ext_and_reference_models(VARIANTS[name], seed=4)
    left, right = (t.double() for t in _images(2, *size, seed=5))
    with torch.no_grad():
        torch.testing.assert_close(ext.eval()(left, right), reference.eval()(left, right), rtol=0, atol=1e-9)
        for a, b in zip(ext.train()(left, right), reference.train()(left, right)):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


@requires_ext
def test_ext_matches_reference_gradients():
    reference, ext = _ext_and_reference_models(VARIANTS["gwc_and_norm_correlation"], seed=6)
    left, right = (t.double() for t in _images(2, 32, 64, seed=7))
    g = torch.Generator().manual_seed(8)
    grad_full = torch.randn(2, 32, 64, generator=g, dtype=torch.float64)
    grad_quarter = torch.randn(2, 8, 16, generator=g, dtype=torch.float64)
    for model in (reference, ext):
        model.train()
        full, quarter = model(left, right)
        ((full * grad_full).sum() + (quarter * grad_quarter).sum()).backward()
    ext_params = dict(ext.named_parameters())
    for name, p in reference.named_parameters():
        assert p.grad is not None and ext_params[name].grad is not None, name
        assert p.grad.abs().max() > 0, name
        torch.testing.assert_close(ext_params[name].grad, p.grad, rtol=1e-8, atol=1e-8 * p.grad.abs().max().item(),
                                   msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.parametrize("ops", [pytest.param("ext", marks=requires_ext)])
def test_compile_matches_eager(ops):
    torch.manual_seed(0)
    model = DCVSMNet(ops=ops).eval()
    _randomize_batchnorm(model, seed=9)
    left, right = _images(1, 32, 64, seed=10)
    with torch.no_grad():
        eager = model(left, right)
        compiled = torch.compile(model)(left, right)
    torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-4)


def test_deepcopy_keeps_ops():
    model = DCVSMNet(ops="reference")
    clone = copy.deepcopy(model)
    assert clone.ops == model.ops and clone.config == model.config


@pytest.mark.parametrize(
    "left_shape, right_shape, match",
    [
        ((1, 3, 64, 128), (1, 3, 64, 96), "same shape"),
        ((3, 64, 128), (3, 64, 128), r"Tensor\[B, 3, H, W\]"),
        ((1, 1, 64, 128), (1, 1, 64, 128), r"Tensor\[B, 3, H, W\]"),
        ((1, 3, 48, 128), (1, 3, 48, 128), "multiples of 32.*48x128"),
        ((1, 3, 64, 100), (1, 3, 64, 100), "multiples of 32.*predict"),
    ],
)
def test_forward_rejects_bad_images(left_shape, right_shape, match):
    model = DCVSMNet(ops="reference").eval()
    with pytest.raises(ValueError, match=match):
        model(torch.zeros(left_shape), torch.zeros(right_shape))


@pytest.mark.parametrize("left, right, match", [
    (torch.zeros(1, 3, 64, 128, dtype=torch.uint8), torch.zeros(1, 3, 64, 128, dtype=torch.uint8),
     "left must be a floating tensor of normalised images, got torch.uint8 .*predict"),
    (torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 128, dtype=torch.float64), "share dtype and device"),
    (torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 128, device="meta"), "share dtype and device"),
    (torch.zeros(1, 3, 0, 64), torch.zeros(1, 3, 0, 64), "positive multiples of 32, got 0x64"),
])
def test_forward_rejects_images_of_the_wrong_kind(left, right, match):
    with pytest.raises(ValueError, match=match):
        DCVSMNet(ops="reference").eval()(left, right)


@pytest.mark.parametrize("weights, images, match", [
    (torch.float32, torch.float64, "images are float64 but the network's weights float32"),
    (torch.float64, torch.float32, "images are float32 but the network's weights float64"),
    (torch.bfloat16, torch.bfloat16, "a bfloat16 network on the CPU: .*optimize_for_inference"),
    (torch.float16, torch.float16, "a float16 network on the CPU"),
])
def test_forward_rejects_images_unlike_the_weights(weights, images, match):
    # These used to end deep inside a convolution ("expected scalar type Float but found Half").
    model = DCVSMNet(max_disp=32, ops="reference").eval().to(weights)
    x = torch.zeros(1, 3, 64, 128, dtype=images)
    with pytest.raises(ValueError, match=match):
        model(x, x)


def test_forward_rejects_images_on_another_device():
    x = torch.zeros(1, 3, 64, 128, device="meta")
    with pytest.raises(ValueError, match="images are on meta but the network's weights on cpu"):
        DCVSMNet(max_disp=32, ops="reference").eval()(x, x)


def test_forward_under_autocast_takes_float32_images_and_16_bit_weights():
    # As the fast path runs its bfloat16 network: autocast casts the images and the cost volumes.
    model = DCVSMNet(max_disp=32, ops="reference").eval().to(torch.bfloat16)
    x = torch.zeros(1, 3, 64, 128)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert model(x, x).shape == (1, 64, 128)


def test_forward_runs_on_meta_and_in_data_parallel_replicas():
    # Shape and FLOP counting runs on "meta", which has no autocast; DataParallel's replicas hold their
    # weights as attributes, so that parameters() is empty.
    meta = DCVSMNet(max_disp=32, ops="reference").eval().to("meta")
    assert meta(*(torch.zeros(1, 3, 64, 128, device="meta"),) * 2).shape == (1, 64, 128)
    replica = DCVSMNet(max_disp=32, ops="reference").eval()
    replica.parameters = lambda recurse=True: iter(())
    assert replica(torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 64, 128)).shape == (1, 64, 128)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cost_volumes=("gwc", "census")), "census"),
        (dict(cost_volumes=("gwc", "concat", "norm_correlation")), "one or two"),
        (dict(cost_volumes=()), "one or two"),
        (dict(coupling_scales=4), "coupling_scales.*0..3"),
        (dict(cost_volumes=("gwc",), coupling_scales=1), "coupling_scales.*0..0"),
        (dict(max_disp=100), "max_disp.*multiple of 32"),
        (dict(max_disp=0), "max_disp"),
        (dict(ops="cuda"), "ops must be one of"),
        (dict(cost_volumes=("gwc", "gwc")), "two different volumes"),
        (dict(cost_volumes=None), "cost_volumes must be a name or a tuple / list of names, got None"),
        (dict(cost_volumes=[["gwc"]]), "cost_volumes must be a name or a tuple / list of names"),
        (dict(cost_volumes={"gwc": 1}), "cost_volumes must be a name or a tuple / list of names"),
        (dict(max_disp=192.0), "max_disp must be an int, got float 192.0"),
    ],
)
def test_constructor_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DCVSMNet(**{"ops": "reference", **kwargs})


def test_config_errors_point_the_way():
    with pytest.raises(TypeError, match="DCVSMNet.from_config"):
        DCVSMNet(dcvsmnet.VARIANTS["baseline"])
    config = dcvsmnet.VARIANTS["baseline"].to_dict()
    with pytest.raises(ValueError, match=r"unknown config entries \['name'\]"):
        dcvsmnet.DCVSMNetConfig.from_dict({**config, "name": "x"})
    assert dcvsmnet.DCVSMNetConfig.from_dict(config) == dcvsmnet.VARIANTS["baseline"]
    assert DCVSMNet.from_config("baseline", ops="reference").config == dcvsmnet.VARIANTS["baseline"]
    held = dcvsmnet.DCVSMNetConfig(max_disp=np.int64(96))  # a range computed with numpy
    assert held.max_disp == 96 and type(held.max_disp) is int


def test_unknown_variant_name():
    with pytest.raises(ValueError, match="unknown variant 'gwc_and_census'.*baseline"):
        dcvsmnet.get_variant("gwc_and_census")


def test_onednn_conv3d_runs_onednn_and_agrees():
    from dcvsmnet.blocks import Conv3d

    torch.manual_seed(0)
    conv = Conv3d(16, 16, 3, padding=1, bias=False)
    x = torch.randn(1, 16, 6, 8, 16)  # small: PyTorch's own choice is its slow im2col path
    expected = torch.nn.functional.conv3d(x, conv.weight, None, 1, 1)
    conv.onednn = True
    with torch.autograd.profiler.profile() as prof:
        got = conv(x)
    assert "aten::mkldnn_convolution" in {e.key for e in prof.key_averages()}
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    double = copy.deepcopy(conv).double()  # float64: PyTorch's own path, unchanged
    assert torch.equal(double(x.double()), torch.nn.functional.conv3d(x.double(), double.weight, None, 1, 1))


def test_use_onednn_switches_every_3d_conv():
    from dcvsmnet.blocks import Conv3d

    model = DCVSMNet(ops="reference").use_onednn()
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv3d) and not isinstance(m, torch.nn.ConvTranspose3d)]
    assert convs and all(isinstance(m, Conv3d) and m.onednn for m in convs)
    assert not any(m.onednn for m in model.use_onednn(False).modules() if isinstance(m, Conv3d))


def test_use_onednn_stays_close_to_the_authors_vectors(upstream):
    """oneDNN rounds differently; on this random network that flips the top-2 choice at a few pixels."""
    model = dcvsmnet.load_checkpoint(upstream["checkpoint"], ops="reference").use_onednn()
    with torch.no_grad():
        error = (model(upstream["left"], upstream["right"]) - upstream["disp_eval"]).abs()
    assert error.median() < 1e-4 and (error < 1e-3).float().mean() > 0.9
