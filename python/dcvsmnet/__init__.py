"""DCVSMNet, the Double Cost Volume Stereo Matching Network, on the fused ops of `dcvsm_ext`."""

from .backend import OpSet, get_ops
from .checkpoint import load_checkpoint, save_checkpoint
from .config import VARIANTS, DCVSMNetConfig, get_variant
from .inference import predict
from .losses import disparity_loss
from .metrics import bad_pixel_rate, d1_error, end_point_error, valid_mask
from .model import DCVSMNet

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
    "disparity_loss",
    "valid_mask",
    "end_point_error",
    "d1_error",
    "bad_pixel_rate",
]
