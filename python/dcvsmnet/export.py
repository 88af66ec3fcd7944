"""ONNX export: the network at one fixed input size, its six fused ops as plain ONNX operators.

The compiled ops of `dcvsm_ext` are opaque to ONNX, and the reference ops fill volumes by indexed
assignment and sort whole cost vectors. `EXPORT_OPS` computes the same numbers from operators every
ONNX runtime knows: each volume is D zero-padded slices stacked along the disparity axis (D and the
width are fixed at export, so the loop unrolls into a static graph), top-k is `TopK`, and the
context upsampling reads the 3x3 neighbourhood with nine slices of a padded map and repeats it with
Expand + Reshape (no Unfold, no Resize). `export_onnx` swaps them in on a copy of the model.

The file's inputs are `left` and `right`, float32 [batch, 3, height, width], ImageNet-normalised
as `dcvsmnet.inference.normalize` does; its output `disparity` is float32 [batch, height, width] in
full-resolution pixels (the model's eval output).
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import logging
import os
import pathlib
import warnings

import torch
import torch.nn.functional as F

from dcvsm_ext import _checks

from . import io
from .backend import OpSet
from .model import INPUT_STRIDE, DCVSMNet, check_size

INSTALL_HINT = 'pip install "onnx>=1.23" "onnxscript>=0.7" "onnxruntime>=1.32"'  # setup.py's onnx extra
DEFAULT_OPSET = 18
MIN_OPSET = 18  # the torch.export-based exporter writes opset 18 and later
INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "disparity"


class OnnxUnavailableError(ImportError):
    """The optional ONNX packages are not installed; the message says how to install them."""


def require_onnx():
    """-> the onnx module, once onnx and onnxscript (torch's exporter needs it) import; else
    `OnnxUnavailableError` naming the missing ones and the pip command."""
    loaded, missing = {}, []
    for name in ("onnx", "onnxscript"):
        try:
            loaded[name] = importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise OnnxUnavailableError(f"ONNX export needs {' and '.join(missing)}, not installed: {INSTALL_HINT}")
    return loaded["onnx"]


# ---- the six ops in ONNX-friendly form ----------------------------------------------------------

def _shifted_planes(left: torch.Tensor, right: torch.Tensor, max_disp: int, cost) -> torch.Tensor:
    """volume[:, :, d, :, x] = cost(left[..., x], right[..., x - d]) for x >= d, else 0.

    One cost per disparity on the overlapping slices, zero-padded on the left back to W: D static
    Slice/Pad nodes and one Concat, no indexed writes. -> Tensor[B, C', D, H, W]
    """
    w = left.shape[-1]
    planes = [cost(left, right)]
    for d in range(1, max_disp):
        # d >= W: no overlap at all (only for tiny widths); the shapes are fixed, so this branch is too.
        planes.append(F.pad(cost(left[..., d:], right[..., :-d]), (d, 0)) if d < w else torch.zeros_like(planes[0]))
    return torch.stack(planes, dim=2)


def _group_view(t: torch.Tensor, num_groups: int) -> torch.Tensor:
    b, c, h, w = t.shape
    return t.reshape(b, num_groups, c // num_groups, h, w)


def gwc_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """As `dcvsm_ext.reference.gwc_volume`. left, right: Tensor[B, C, H, W] -> Tensor[B, G, D, H, W]"""
    _checks.check_feature_pair(left, right, max_disp)
    _checks.check_groups(left.shape[1], num_groups)
    return _shifted_planes(left, right, max_disp, lambda fl, fr: _group_view(fl * fr, num_groups).mean(dim=2))


def gwc_subtract_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int, num_groups: int) -> torch.Tensor:
    """As `dcvsm_ext.reference.gwc_subtract_volume`. left, right: Tensor[B, C, H, W] -> Tensor[B, G, D, H, W]"""
    _checks.check_feature_pair(left, right, max_disp)
    _checks.check_groups(left.shape[1], num_groups)
    return _shifted_planes(left, right, max_disp, lambda fl, fr: _group_view((fl - fr).pow(2), num_groups).sum(dim=2))


def norm_correlation_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """As `dcvsm_ext.reference.norm_correlation_volume`. left, right: Tensor[B, C, H, W] -> Tensor[B, 1, D, H, W]"""
    _checks.check_feature_pair(left, right, max_disp)
    # The norms are per pixel, so normalising once before slicing gives the reference's numbers.
    ln = left / (torch.norm(left, 2, 1, True) + 1e-05)
    rn = right / (torch.norm(right, 2, 1, True) + 1e-05)
    return _shifted_planes(ln, rn, max_disp, lambda fl, fr: torch.mean(fl * fr, dim=1, keepdim=True))


def concat_volume(left: torch.Tensor, right: torch.Tensor, max_disp: int) -> torch.Tensor:
    """As `dcvsm_ext.reference.concat_volume`. left, right: Tensor[B, C, H, W] -> Tensor[B, 2C, D, H, W]"""
    _checks.check_feature_pair(left, right, max_disp)
    shifted = _shifted_planes(left, right, max_disp, lambda fl, fr: fr)
    return torch.cat((left.unsqueeze(2).expand_as(shifted), shifted), dim=1)


def topk_regression(cost: torch.Tensor, k: int = 2) -> torch.Tensor:
    """As `dcvsm_ext.reference.topk_regression`, through `TopK` instead of a full sort: ONNX's TopK
    takes the lower index first among equal values, as the reference does (run in PyTorch itself,
    torch.topk's order among equal costs is unspecified). cost: Tensor[B, D, H, W] -> Tensor[B, 1, H, W]"""
    _checks.check_topk(cost, k)
    values, indices = torch.topk(cost, k, dim=1)
    return torch.sum(indices.to(cost.dtype) * F.softmax(values, 1), dim=1, keepdim=True)


def context_upsample(disparity: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """As `dcvsm_ext.reference.context_upsample`: the 3x3 neighbourhood as nine slices of the
    zero-padded map (unfold's order), repeated 4x4 by Expand + Reshape (nearest upsampling).

    disparity: Tensor[B, 1, h, w], weights: Tensor[B, 9, 4h, 4w] -> Tensor[B, 4h, 4w]
    """
    _checks.check_upsample(disparity, weights)
    b, _, h, w = disparity.shape
    padded = F.pad(disparity, (1, 1, 1, 1))
    neighbours = torch.cat([padded[:, :, i:i + h, j:j + w] for i in range(3) for j in range(3)], dim=1)
    repeated = neighbours[:, :, :, None, :, None].expand(b, 9, h, 4, w, 4).reshape(b, 9, 4 * h, 4 * w)
    return (repeated * weights).sum(1)


EXPORT_OPS = OpSet("onnx", gwc_volume, gwc_subtract_volume, norm_correlation_volume, concat_volume,
                   topk_regression, context_upsample)


# ---- export ---------------------------------------------------------------------------------------

def _check_path(path) -> pathlib.Path:
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    path = pathlib.Path(path)
    if path.is_dir():
        raise ValueError(f"path {path} is a directory; name the .onnx file to write")
    try:
        io.check_parent_folders(path)  # missing folders are made when the file is written
    except NotADirectoryError as error:
        raise ValueError(str(error)) from None
    return path


def check_onnxruntime_loads(model_bytes: bytes, opset: int) -> None:
    """ValueError when the installed onnxruntime (if any) cannot load the file: onnx knows newer opsets
    than onnxruntime runs, and a file no runtime here loads was never checked."""
    try:
        import onnxruntime
    except ImportError:
        return
    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3  # errors only: the exception below says what failed
    try:
        onnxruntime.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own Fail / InvalidGraph classes
        detail = str(error).splitlines()[0][:200]
        hint = "; choose an older opset" if "opset" in str(error).lower() else ""
        raise ValueError(f"opset {opset}: onnxruntime {onnxruntime.__version__} cannot load the exported file "
                         f"({detail}){hint}") from None


def exportable_copy(model: DCVSMNet) -> DCVSMNet:
    """A float32 CPU eval copy of `model` running `EXPORT_OPS` (the original is left untouched)."""
    exported = copy.deepcopy(model).float().cpu().eval()
    exported.use_onednn(False)  # aten.mkldnn_convolution has no ONNX translation; plain Conv does
    exported.ops = EXPORT_OPS
    return exported


@contextlib.contextmanager
def _quiet_exporter():
    """Hides two messages of torch's exporter that say nothing about this model: a warning per
    torchvision op it cannot register (we use none) and a FutureWarning from its own pytree code."""
    logger = logging.getLogger("torch.onnx._internal.exporter._registration")

    def drop_torchvision(record: logging.LogRecord) -> bool:
        return "torchvision" not in record.getMessage()

    logger.addFilter(drop_torchvision)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", r".*isinstance\(treespec, LeafSpec\)", FutureWarning)
            yield
    finally:
        logger.removeFilter(drop_torchvision)


def export_onnx(model: DCVSMNet, path, height: int, width: int, *, batch: int = 1,
                opset: int = DEFAULT_OPSET) -> pathlib.Path:
    """Writes `model` as an ONNX file for inputs of one fixed size.

    model: a DCVSMNet (any variant, device, dtype, mode, or torch.compile'd; it is copied, not changed); path: the .onnx
    file (missing folders are made; an existing file is replaced atomically, and only on success);
    height, width: positive multiples of 32; batch: the fixed batch size; opset: the ai.onnx opset,
    18 up to the newest that the installed onnx knows and the installed onnxruntime (if any) loads.
    The graph: inputs `left`, `right` float32 [batch, 3, height, width] (normalised images), output
    `disparity` float32 [batch, height, width], the eval-mode disparity. It passes `onnx.checker`
    (full check, with shape inference) before it is written. Returns the path.
    Raises ValueError for bad arguments, `OnnxUnavailableError` without onnx / onnxscript.
    """
    model = getattr(model, "_orig_mod", model)  # torch.compile's wrapper, as save_checkpoint takes it
    if not isinstance(model, DCVSMNet):
        raise ValueError(f"model must be a DCVSMNet, got {type(model).__name__}")
    path = _check_path(path)
    check_size("height", height, INPUT_STRIDE)
    check_size("width", width, INPUT_STRIDE)
    check_size("batch", batch)
    check_size("opset", opset)
    if opset < MIN_OPSET:
        raise ValueError(f"opset must be >= {MIN_OPSET} (torch's ONNX exporter writes no older one), got {opset}")
    onnx = require_onnx()
    if opset > onnx.defs.onnx_opset_version():
        raise ValueError(f"opset must be <= {onnx.defs.onnx_opset_version()} (the newest this onnx "
                         f"{onnx.__version__} knows), got {opset}")

    net = exportable_copy(model)
    example = tuple(torch.zeros(batch, 3, height, width) for _ in INPUT_NAMES)
    with torch.no_grad(), _quiet_exporter():
        program = torch.onnx.export(net, example, dynamo=True, opset_version=opset, external_data=False,
                                    input_names=list(INPUT_NAMES), output_names=[OUTPUT_NAME],
                                    optimize=True, verbose=False)
    proto = program.model_proto
    written = {o.domain: o.version for o in proto.opset_import}.get("", None)
    if written != opset:  # the exporter falls back to its own opset when it cannot convert
        raise ValueError(f"opset {opset}: torch {torch.__version__}'s exporter wrote opset {written} instead")
    onnx.checker.check_model(proto, full_check=True)
    data = proto.SerializeToString()
    check_onnxruntime_loads(data, opset)
    with io.atomic_output(path) as f:
        f.write(data)
    return path
