"""`predict`: disparity for images of any size, normalised and padded as the authors' KITTI test does
(or with the edge pixels repeated)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from . import io
from .model import INPUT_STRIDE, DCVSMNet

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FLOAT_RANGE_SLACK = 0.05
# How predict fills the rows above and the columns right of an image whose size is no multiple of 32.
# "zeros" (0 after normalising) is the authors' KITTI test, and so reproduces their KITTI numbers;
# "replicate" repeats the edge pixels: a network trained on whole crops has never seen a flat band
# (0 is the mean colour), and with the shipped weights it scores a little better on held-out generated
# scenes (README, "Pretrained weights").
PADDINGS = ("zeros", "replicate")


def check_padding(pad) -> None:
    if pad not in PADDINGS:
        raise ValueError(f"pad must be one of {', '.join(PADDINGS)}, got {pad!r}")


def _as_batch(name: str, image) -> tuple[torch.Tensor, bool]:
    """uint8 [H, W, 3] / [B, H, W, 3], or floating [3, H, W] / [B, 3, H, W] in [0, 1]
    -> (float32 Tensor[B, 3, H, W] in [0, 1], whether a batch dimension was given)."""
    if isinstance(image, np.ndarray):
        if image.dtype.kind not in "biuf":  # torch.from_numpy's own error names no argument
            raise ValueError(f"{name} must be uint8 (0..255) or floating (0..1), got {image.dtype}")
        image = io.torch_ready(image)
    t = torch.from_numpy(image) if isinstance(image, np.ndarray) else image
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a numpy array or a torch.Tensor, got {type(image).__name__}")
    if 0 in t.shape:
        raise ValueError(f"{name} is empty: {tuple(t.shape)}")
    if t.dtype == torch.uint8:
        if t.dim() not in (3, 4) or t.shape[-1] != 3:
            raise ValueError(f"{name}: a uint8 image must be [H, W, 3] or [B, H, W, 3], got {tuple(t.shape)}")
        batched = t.dim() == 4
        t = t.reshape(-1, *t.shape[-3:]).permute(0, 3, 1, 2).contiguous().float().div(255)  # as ToTensor
    elif t.is_floating_point():
        if t.dim() not in (3, 4) or t.shape[-3] != 3:
            raise ValueError(f"{name}: a floating image must be [3, H, W] or [B, 3, H, W], got {tuple(t.shape)}")
        batched = t.dim() == 4
        t = t.reshape(-1, *t.shape[-3:]).contiguous().float()
        low, high = torch.stack(t.aminmax()).tolist()  # one read back from the device
        if not (math.isfinite(low) and math.isfinite(high)):
            raise ValueError(f"{name} holds NaN or infinite values")
        # A little outside [0, 1] is resampling overshoot; 0..255 values would be a wrong scale.
        if not (low >= -FLOAT_RANGE_SLACK and high <= 1 + FLOAT_RANGE_SLACK):
            raise ValueError(f"{name}: a floating image must hold values in [0, 1], got {low:g} to "
                             f"{high:g} (divide 0..255 images by 255, or pass them as uint8)")
    else:
        raise ValueError(f"{name} must be uint8 (0..255) or floating (0..1), got {t.dtype}")
    return t, batched


def parse_device(text, name: str = "--device") -> torch.device:
    """'cpu', 'cuda', 'cuda:1' (or a torch.device) -> torch.device, with a ValueError naming `name`
    (the option, or the argument of a library call) for anything else or a missing GPU."""
    try:
        device = torch.device(text)
    except (RuntimeError, TypeError):
        raise ValueError(f"{name} must be cpu or cuda (or cuda:N), got {text!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} must be cpu or cuda (or cuda:N), got {text!r}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"{name} {text}: no CUDA GPU is available")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"{name} {text}: this machine has {torch.cuda.device_count()} CUDA GPU(s), "
                         f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return device


def normalize(images: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation, as the authors' transforms.Normalize. images: Tensor[B, 3, H, W] in [0, 1]."""
    mean = images.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = images.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (images - mean) / std


@torch.no_grad()
def predict(model: DCVSMNet, left, right, *, pad: str = "zeros"):
    """Full-resolution disparity of a rectified stereo pair of any size.

    left, right: uint8 arrays or tensors [H, W, 3] or [B, H, W, 3] (as images are read), or floating
    tensors/arrays [3, H, W] or [B, 3, H, W] with values in [0, 1]. They are ImageNet-normalised,
    padded at the top and right to multiples of 32, run through `model` in eval mode (each module's
    mode is restored after, so a model in train mode is not to be shared by threads: call .eval()
    first) and cropped back. pad: one of `PADDINGS`; "zeros" is the authors' KITTI test.
    Returns [H, W] or [B, H, W] float32: a numpy array for numpy input, else a tensor on left's device.
    """
    if not isinstance(model, torch.nn.Module) or next(model.parameters(), None) is None:
        raise ValueError(f"model must be a DCVSMNet (or one from optimize_for_inference), got {type(model).__name__}")
    check_padding(pad)
    lt, batched = _as_batch("left", left)
    rt, _ = _as_batch("right", right)
    if lt.shape != rt.shape:
        raise ValueError(f"left and right must have the same shape, got {tuple(lt.shape)} and {tuple(rt.shape)}")
    h, w = lt.shape[-2:]
    pad_h, pad_w = -h % INPUT_STRIDE, -w % INPUT_STRIDE
    param = next(model.parameters())
    # Pad after normalising: "zeros" is 0 in network units, as in their KITTI loader.
    mode = "constant" if pad == "zeros" else pad
    lt, rt = (F.pad(normalize(t.to(param.device)), (0, pad_w, pad_h, 0), mode=mode) for t in (lt, rt))
    modes = [(m, m.training) for m in model.modules()]  # each: a frozen BatchNorm stays in eval mode
    model.eval()
    try:
        disparity = model(lt.to(param.dtype), rt.to(param.dtype))
    finally:
        for module, training in modes:
            module.training = training
    disparity = disparity[:, pad_h:, :w]
    disparity = disparity if batched else disparity[0]
    if isinstance(left, np.ndarray):
        return disparity.float().cpu().numpy()
    return disparity.float().to(left.device)
