"""The weights shipped in the package: `load_pretrained()`.

`weights/dcvsmnet_procedural.pt` is DCVSMNet (gwc + norm correlation, 192 disparities) trained from
scratch on our procedural scenes alone (`dcvsm train --dataset procedural`; the README says how, with
its validation curve), stored in float16 and loaded as float32.
"""

from __future__ import annotations

import pathlib

from .backend import OpSet
from .checkpoint import load_checkpoint
from .inference import parse_device
from .model import DCVSMNet

WEIGHTS = pathlib.Path(__file__).parent / "weights" / "dcvsmnet_procedural.pt"


def has_pretrained() -> bool:
    return WEIGHTS.is_file()


def load_pretrained(max_disp: int = 192, ops: str | OpSet = "ext", device="cpu") -> DCVSMNet:
    """The default network with the shipped weights, in eval mode, ready for `dcvsmnet.predict`.

    max_disp: the disparity range to search (a multiple of 32). The weights do not depend on it (the
    3-D convolutions slide along the disparity axis), so a smaller range is faster on small scenes.
    """
    device = parse_device(device, name="device")
    if not has_pretrained():
        raise FileNotFoundError(f"no pretrained weights in this installation ({WEIGHTS} is missing)")
    return load_checkpoint(WEIGHTS, ops=ops, max_disp=max_disp).to(device)
