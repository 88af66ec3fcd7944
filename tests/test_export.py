"""ONNX export: the export formulations of the six ops against the references and the authors'
vectors; an exported small network run in onnxruntime (CPU) against the PyTorch eval output; the
graph's checker, inputs, outputs and operator types; argument errors; atomic writes.

The op and error tests run without onnx; the export tests skip themselves when onnx, onnxscript or
onnxruntime is missing.
"""

from __future__ import annotations

import dataclasses
import sys

import pytest
import torch

import dcvsmnet
from dcvsm_ext import reference
from dcvsm_ext.testing import OPS, make_inputs
from dcvsmnet import export
from dcvsmnet.export import EXPORT_OPS, OnnxUnavailableError, export_onnx
from dcvsmnet.head import TOP_K

from test_ops import UPSTREAM, assert_matches

H, W = 64, 128
MAX_DISP = 32

# The only operator types the network may export to; every one is in onnx-tensorrt's support matrix
# (docs/operators.md, TensorRT 8.5 and later). A new formulation that needs another (ScatterND for an
# indexed write, Resize, Loop, a custom domain) must be a deliberate change of this list.
ALLOWED_OPS = {
    "Add", "BatchNormalization", "Cast", "Concat", "ConstantOfShape", "Conv", "ConvTranspose", "Div",
    "Expand", "LeakyRelu", "Mul", "Pad", "ReduceL2", "ReduceMean", "ReduceSum", "Relu", "Reshape",
    "Slice", "Softmax", "Squeeze", "TopK", "Unsqueeze",
}
# Inputs TensorRT needs as build-time constants (K of TopK, Slice bounds, Pad sizes, weights, axes).
CONSTANT_INPUTS = {
    "TopK": (1,), "Slice": (1, 2, 3, 4), "Pad": (1, 2), "Unsqueeze": (1,), "Squeeze": (1,),
    "ReduceMean": (1,), "ReduceSum": (1,), "ReduceL2": (1,), "Reshape": (1,), "Expand": (1,),
    "Conv": (1, 2), "ConvTranspose": (1, 2), "BatchNormalization": (1, 2, 3, 4),
}


# ---- the export formulations of the six ops -------------------------------------------------------

# Shapes around the edges: D > W (volumes with no overlap at large d), W = 1, D = 1, k = D.
SHAPES = {
    "gwc_volume": [dict(b=2, c=12, g=3, d=7, h=3, w=9), dict(b=1, c=8, g=8, d=11, h=2, w=4),
                   dict(b=1, c=4, g=1, d=1, h=2, w=1)],
    "gwc_subtract_volume": [dict(b=2, c=12, g=3, d=7, h=3, w=9), dict(b=1, c=8, g=4, d=11, h=2, w=4)],
    "norm_correlation_volume": [dict(b=2, c=12, d=7, h=3, w=9), dict(b=1, c=1, d=6, h=2, w=3)],
    "concat_volume": [dict(b=2, c=5, d=7, h=3, w=9), dict(b=1, c=3, d=6, h=2, w=2)],
    "topk_regression": [dict(b=2, d=9, h=3, w=5, k=2), dict(b=1, d=4, h=2, w=3, k=4),
                        dict(b=1, d=1, h=2, w=2, k=1)],
    "context_upsample": [dict(b=2, h=3, w=5), dict(b=1, h=1, w=1)],
}


@pytest.mark.parametrize("contiguous", [True, False])
@pytest.mark.parametrize("op", OPS)
def test_export_ops_match_reference(op, contiguous):
    for i, shape in enumerate(SHAPES[op]):
        args, _ = make_inputs(op, shape, torch.float64, "cpu", seed=10 + i, contiguous=contiguous)
        actual = getattr(EXPORT_OPS, op)(*args)
        assert_matches(actual, getattr(reference, op)(*args), 1e-12, f"{op} {shape}")


@pytest.mark.parametrize("key,op,arg_names,out_name,grad_names", UPSTREAM, ids=[u[0] for u in UPSTREAM])
def test_export_ops_reproduce_authors_vectors(upstream, key, op, arg_names, out_name, grad_names):
    vectors = upstream["ops"][key]
    out = getattr(EXPORT_OPS, op)(*(vectors[n] for n in arg_names))
    assert_matches(out, vectors[out_name], 1e-10, f"{key} forward")


def test_export_ops_check_arguments_as_the_reference_does():
    left = torch.randn(1, 6, 2, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"num_groups \(4\) must divide the channel count C \(6\)"):
        EXPORT_OPS.gwc_volume(left, left, 4, 4)
    with pytest.raises(ValueError, match=r"k \(4\) must be at most the number of disparities D \(3\)"):
        EXPORT_OPS.topk_regression(torch.randn(1, 3, 2, 2), 4)
    with pytest.raises(ValueError, match=r"weights must be \[B, 9, 4h, 4w\] = \[1, 9, 8, 8\]"):
        EXPORT_OPS.context_upsample(torch.randn(1, 1, 2, 2), torch.randn(1, 9, 8, 7))


# ---- the exported network -------------------------------------------------------------------------

def _eval_ops() -> str:
    """What a user's model runs: the compiled ops where built, else the reference."""
    try:
        dcvsmnet.get_ops("ext")
    except ImportError:
        return "reference"
    return "ext"


def _small_model(upstream) -> dcvsmnet.DCVSMNet:
    """The authors' weights (random, BatchNorm statistics randomised) in a max_disp = 32 network:
    the volumes' depth does not change the parameters, and it keeps the export fast."""
    authors = dcvsmnet.load_checkpoint(upstream["checkpoint"], ops="reference")
    model = dcvsmnet.DCVSMNet(authors.config.cost_volumes, MAX_DISP, ops=_eval_ops())
    model.load_state_dict(authors.state_dict())
    return model.eval()


def _images(batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch, 3, H, W, generator=g) for _ in range(2))


def _run_onnx(path, left, right):
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return torch.from_numpy(session.run(None, {"left": left.numpy(), "right": right.numpy()})[0])


def _topk_margin(model, left, right) -> float:
    """The smallest gap between the k-th and (k+1)-th largest cost of any pixel: float32 rounding
    of another runtime (~1e-6 here) can swap two costs closer than that, which moves the pixel's
    disparity by whole levels. The comparisons below are only meaningful when it is larger."""
    costs = []

    def recording(cost, k=TOP_K):
        costs.append(cost)
        return EXPORT_OPS.topk_regression(cost, k)

    probe = export.exportable_copy(model)
    probe.ops = dataclasses.replace(EXPORT_OPS, topk_regression=recording)
    with torch.no_grad():
        probe(left, right)
    top = costs[0].topk(TOP_K + 1, dim=1).values
    return (top[:, TOP_K - 1] - top[:, TOP_K]).min().item()


def _requires_onnx():
    for name in ("onnx", "onnxscript", "onnxruntime"):
        pytest.importorskip(name)


BATCH = 2  # one export for every test below (exports take seconds): batch 2 also tests that option


@pytest.fixture(scope="module")
def exported(tmp_path_factory, upstream):
    """(model, path): the small network, handed over in train mode, exported at batch 2 with the
    default opset; the model must come back unchanged."""
    _requires_onnx()
    model = _small_model(upstream).train()
    ops = model.ops
    path = tmp_path_factory.mktemp("onnx") / "dcvsmnet.onnx"
    assert export_onnx(model, path, H, W, batch=BATCH) == path
    assert model.training and model.ops is ops, "export_onnx changed the model it was given"
    return model.eval(), path


def test_onnxruntime_matches_pytorch_eval(exported):
    model, path = exported
    left, right = _images(BATCH, seed=5)
    assert _topk_margin(model, left, right) > 1e-5, "near-tie in the top-k choice: pick another seed"
    with torch.no_grad():
        expected = model(left, right)
        with_export_ops = export.exportable_copy(model)(left, right)
    actual = _run_onnx(path, left, right)
    assert actual.shape == expected.shape == (BATCH, H, W)
    assert actual.dtype == torch.float32
    assert (actual - expected).abs().max().item() <= 1e-3  # the bound, in pixels
    # The export formulations in PyTorch itself: the same float32 operations as the fused ops.
    assert (with_export_ops - expected).abs().max().item() <= 1e-4
    assert expected.std() > 0.1, "a constant disparity map would not test much"
    assert (expected[0] - expected[1]).abs().max() > 0.1, "the two pairs should give different maps"


def test_exported_topk_ranks_equal_costs_as_the_reference(tmp_path):
    """ONNX's TopK puts the lower index first among equal values, as the reference's stable sort does;
    torch.topk in PyTorch itself promises no order, so the exported graph is what is checked here."""
    _requires_onnx()
    ort = pytest.importorskip("onnxruntime")

    class TopK(torch.nn.Module):
        def forward(self, cost):
            return EXPORT_OPS.topk_regression(cost, TOP_K)

    tied = torch.randint(0, 3, (2, 48, 5, 7), generator=torch.Generator().manual_seed(3)).float()
    path = tmp_path / "topk.onnx"
    with torch.no_grad(), export._quiet_exporter():
        torch.onnx.export(TopK().eval(), (tied,), dynamo=True, opset_version=export.DEFAULT_OPSET,
                          external_data=False, input_names=["cost"]).save(str(path))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    actual = torch.from_numpy(session.run(None, {"cost": tied.numpy()})[0])
    expected = reference.topk_regression(tied, TOP_K)
    assert expected.unique().numel() > 10, "the ties should pick many different disparities"
    torch.testing.assert_close(actual, expected, rtol=0, atol=1e-5)


def test_exportable_copy_is_an_eval_copy(exported):
    model, _ = exported
    probe = export.exportable_copy(model.train())
    model.eval()
    assert not probe.training and probe.ops is EXPORT_OPS
    assert probe.state_dict().keys() == model.state_dict().keys()
    assert all(probe.state_dict()[k].data_ptr() != v.data_ptr() for k, v in model.state_dict().items())


def test_graph_passes_checker_and_has_the_documented_interface(exported):
    onnx = pytest.importorskip("onnx")
    _, path = exported
    onnx.checker.check_model(str(path), full_check=True)
    proto = onnx.load(str(path))
    assert [o.version for o in proto.opset_import if o.domain == ""] == [export.DEFAULT_OPSET]

    def signature(values):
        return [(v.name, v.type.tensor_type.elem_type, [d.dim_value for d in v.type.tensor_type.shape.dim])
                for v in values]

    f32, shape = onnx.TensorProto.FLOAT, [BATCH, 3, H, W]
    assert signature(proto.graph.input) == [("left", f32, shape), ("right", f32, shape)]
    assert signature(proto.graph.output) == [("disparity", f32, [BATCH, H, W])]


def test_graph_uses_only_plain_onnx_operators(exported):
    onnx = pytest.importorskip("onnx")
    _, path = exported
    graph = onnx.load(str(path)).graph
    assert {node.domain for node in graph.node} == {""}  # ai.onnx only: no dcvsm_ext, no functions
    types = {node.op_type for node in graph.node}
    assert types <= ALLOWED_OPS, f"unexpected operators {sorted(types - ALLOWED_OPS)}"
    assert [node.op_type for node in graph.node].count("TopK") == 1
    constants = {i.name for i in graph.initializer}
    constants |= {out for node in graph.node if node.op_type == "Constant" for out in node.output}
    variable = [(node.op_type, i) for node in graph.node for i in CONSTANT_INPUTS.get(node.op_type, ())
                if i < len(node.input) and node.input[i] and node.input[i] not in constants]
    assert not variable, f"inputs that should be constants: {variable[:5]}"


# ---- errors and atomic writes ---------------------------------------------------------------------

@pytest.fixture
def tiny_model():
    return dcvsmnet.DCVSMNet(max_disp=MAX_DISP, ops="reference")


@pytest.mark.parametrize("kwargs,message", [
    (dict(height=70), r"height must be a positive multiple of 32, got 70"),
    (dict(width=0), r"width must be a positive multiple of 32, got 0"),
    (dict(width=-64), r"width must be a positive multiple of 32, got -64"),
    (dict(height=64.0), r"height must be an int, got float"),
    (dict(height=True), r"height must be an int, got bool"),
    (dict(batch=0), r"batch must be a positive int, got 0"),
    (dict(opset="18"), r"opset must be an int, got str"),
    (dict(opset=17), r"opset must be >= 18"),
])
def test_bad_arguments(tiny_model, tmp_path, kwargs, message):
    args = dict(height=H, width=W) | kwargs
    height, width = args.pop("height"), args.pop("width")
    with pytest.raises(ValueError, match=message):
        export_onnx(tiny_model, tmp_path / "m.onnx", height, width, **args)
    assert list(tmp_path.iterdir()) == []


def test_bad_model_and_paths(tiny_model, tmp_path):
    with pytest.raises(ValueError, match="model must be a DCVSMNet, got Linear"):
        export_onnx(torch.nn.Linear(2, 2), tmp_path / "m.onnx", H, W)
    with pytest.raises(ValueError, match="opset must be >= 18"):  # a compiled DCVSMNet passes the model check
        export_onnx(torch.compile(tiny_model), tmp_path / "m.onnx", H, W, opset=17)
    (tmp_path / "a file").write_text("")
    with pytest.raises(ValueError, match="a file is a file, not a folder"):
        export_onnx(tiny_model, tmp_path / "a file" / "m.onnx", H, W)
    with pytest.raises(ValueError, match="is a directory"):
        export_onnx(tiny_model, tmp_path, H, W)
    with pytest.raises(ValueError, match="path must be a str or os.PathLike, got int"):
        export_onnx(tiny_model, 3, H, W)


def test_too_new_opset_names_the_limit(tiny_model, tmp_path):
    onnx = pytest.importorskip("onnx")
    newest = onnx.defs.onnx_opset_version()
    with pytest.raises(ValueError, match=f"opset must be <= {newest}"):
        export_onnx(tiny_model, tmp_path / "m.onnx", H, W, opset=newest + 1)


@pytest.mark.parametrize("module,named", [("onnx", "onnx"), ("onnxscript", "onnxscript, ")])
def test_missing_onnx_says_how_to_install(tiny_model, tmp_path, monkeypatch, module, named):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import <module>` raise ImportError
    with pytest.raises(OnnxUnavailableError, match=r'ONNX export needs .*' + named) as info:
        export_onnx(tiny_model, tmp_path / "m.onnx", H, W)
    assert str(info.value).endswith('not installed: pip install "onnx>=1.23" "onnxscript>=0.7" "onnxruntime>=1.32"')
    assert isinstance(info.value, ImportError)
    assert list(tmp_path.iterdir()) == []


class _FakeProgram:
    def __init__(self, proto):
        self.model_proto = proto


def test_failed_check_keeps_the_old_file(tiny_model, tmp_path, monkeypatch):
    onnx = pytest.importorskip("onnx")
    target = tmp_path / "m.onnx"
    target.write_bytes(b"previous export")
    # A graph the checker rejects: a node reading a tensor that nothing defines.
    node = onnx.helper.make_node("Relu", ["undefined"], ["disparity"])
    graph = onnx.helper.make_graph([node], "broken", [], [onnx.helper.make_tensor_value_info(
        "disparity", onnx.TensorProto.FLOAT, [1])])
    broken = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 18)])
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: _FakeProgram(broken))
    with pytest.raises(onnx.checker.ValidationError):
        export_onnx(tiny_model, target, H, W)
    assert target.read_bytes() == b"previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]  # no temporary file left


def _identity_model(onnx, opset: int):
    value = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    output = onnx.helper.make_tensor_value_info("disparity", onnx.TensorProto.FLOAT, [1])
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["disparity"])], "identity",
                                   [value], [output])
    return onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", opset)])


def test_export_makes_missing_folders(tiny_model, tmp_path, monkeypatch):
    onnx = pytest.importorskip("onnx")
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: _FakeProgram(_identity_model(onnx, 18)))
    target = tmp_path / "new" / "folder" / "m.onnx"
    assert export_onnx(tiny_model, target, H, W) == target and onnx.load(target).graph.name == "identity"


def test_a_file_onnxruntime_cannot_load_is_not_written(tiny_model, tmp_path, monkeypatch):
    """onnx knows newer opsets than onnxruntime runs: such a file would pass onnx's checker unrun."""
    onnx = pytest.importorskip("onnx")
    onnxruntime = pytest.importorskip("onnxruntime")
    with pytest.raises(ValueError, match=f"opset 99: onnxruntime {onnxruntime.__version__} cannot load the "
                                         r"exported file \(.*\); choose an older opset"):
        export.check_onnxruntime_loads(_identity_model(onnx, 99).SerializeToString(), 99)
    export.check_onnxruntime_loads(_identity_model(onnx, 18).SerializeToString(), 18)
    broken = _identity_model(onnx, 18)
    broken.graph.node[0].op_type = "NoSuchOperator"  # passes neither: an operator no runtime has
    monkeypatch.setattr(onnx.checker, "check_model", lambda *args, **kwargs: None)
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: _FakeProgram(broken))
    with pytest.raises(ValueError, match="opset 18: onnxruntime .* cannot load the exported file"):
        export_onnx(tiny_model, tmp_path / "m.onnx", H, W)
    assert list(tmp_path.iterdir()) == []


def test_opset_the_exporter_did_not_write_is_an_error(tiny_model, tmp_path, monkeypatch):
    onnx = pytest.importorskip("onnx")
    graph = onnx.helper.make_graph([], "empty", [], [])
    older = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 18)])
    monkeypatch.setattr(torch.onnx, "export", lambda *args, **kwargs: _FakeProgram(older))
    with pytest.raises(ValueError, match="opset 20: .* wrote opset 18 instead"):
        export_onnx(tiny_model, tmp_path / "m.onnx", H, W, opset=20)
    assert list(tmp_path.iterdir()) == []
