"""DCVSMNet, the Double Cost Volume Stereo Matching Network, on the fused ops of `dcvsm_ext`."""

from .backend import OpSet, get_ops
from .checkpoint import load_checkpoint, save_checkpoint
from .config import VARIANTS, DCVSMNetConfig, get_variant
from .datasets import list_samples, load_sample
from .depth import StereoGeometry, disparity_to_depth, point_cloud
from .evaluate import evaluate
from .export import export_onnx
from .fast import FastDCVSMNet, bfloat16_supported, optimize_for_inference
from .inference import predict
from .losses import disparity_loss
from .metrics import bad_pixel_rate, d1_error, end_point_error, valid_mask
from .model import DCVSMNet
from .pretrained import has_pretrained, load_pretrained
from .train import TrainConfig, train

__all__ = [
    "DCVSMNet",
    "DCVSMNetConfig",
    "VARIANTS",
    "get_variant",
    "OpSet",
    "get_ops",
    "load_checkpoint",
    "save_checkpoint",
    "predict",
    "disparity_to_depth",
    "point_cloud",
    "StereoGeometry",
    "load_pretrained",
    "has_pretrained",
    "list_samples",
    "load_sample",
    "evaluate",
    "export_onnx",
    "optimize_for_inference",
    "FastDCVSMNet",
    "bfloat16_supported",
    "TrainConfig",
    "train",
    "disparity_loss",
    "valid_mask",
    "end_point_error",
    "d1_error",
    "bad_pixel_rate",
]
