"""Depth from disparity for a rectified pair: depth = focal * baseline / (disparity + doffs).

focal is in pixels (of the images the disparity was computed on), baseline in any unit (the depth
comes in the same unit), doffs the x-difference of the two principal points in pixels (Middlebury's
calib.txt field; 0 for most rigs, whose rectification aligns them).
"""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass

import numpy as np
import torch


def _finite_number(value) -> bool:
    """numbers.Real takes numpy scalars too (a focal read from a float32 matrix); bools are no numbers here."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and math.isfinite(value)


@dataclass(frozen=True)
class StereoGeometry:
    """What turns disparity into depth: focal length (px), baseline (the depth's unit), doffs (px)."""

    focal: float
    baseline: float
    doffs: float = 0.0

    def __post_init__(self) -> None:
        for name in ("focal", "baseline"):
            if not (_finite_number(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        if not _finite_number(self.doffs):
            raise ValueError(f"doffs must be a finite number, got {self.doffs!r}")
        for name in ("focal", "baseline", "doffs"):
            object.__setattr__(self, name, float(getattr(self, name)))  # plain floats in the arithmetic and the repr

    @classmethod
    def from_calib(cls, path) -> "StereoGeometry":
        """From a Middlebury / ETH3D calib.txt: the focal length of cam0=[f 0 cx; 0 f cy; 0 0 1], baseline
        (Middlebury: mm, so depths in mm) and doffs (0 when absent)."""
        from .datasets import read_calib  # the one reader of that format (its errors name the file)
        from .io import UnreadableFileError

        values = read_calib(path)
        numbers = re.findall(r"[-+0-9.eE]+", str(values.get("cam0", "")))
        if "baseline" not in values or not numbers:
            raise UnreadableFileError(f"{path}: a calib.txt needs cam0=[f 0 cx; ...] and baseline=...")
        try:
            return cls(float(numbers[0]), values["baseline"], values.get("doffs", 0.0))
        except ValueError as error:
            raise UnreadableFileError(f"{path}: {error}") from None


def disparity_to_depth(disparity, geometry: StereoGeometry):
    """Depth maps of disparity maps (numpy array or tensor of any shape, floating, in pixels): same
    type, shape and device, float32 (float64 for float64). Where disparity + doffs <= 0, the
    disparity is not finite, or the depth overflows the dtype (a disparity near 0) there is no depth: NaN."""
    if not isinstance(geometry, StereoGeometry):
        raise ValueError(f"geometry must be a StereoGeometry, got {type(geometry).__name__}")
    if isinstance(disparity, np.ma.MaskedArray):  # np.where would read the values behind the mask
        raise ValueError("disparity is a masked array: fill it first, e.g. np.ma.filled(disparity, np.nan)")
    if isinstance(disparity, np.ndarray):
        if not np.issubdtype(disparity.dtype, np.floating):
            raise ValueError(f"disparity must be a floating array, got {disparity.dtype}")
        d = disparity.astype(np.float64 if disparity.dtype == np.float64 else np.float32) + geometry.doffs
        with np.errstate(all="ignore"):
            depth = (geometry.focal * geometry.baseline / d).astype(d.dtype)
        return np.where(np.isfinite(d) & np.isfinite(depth) & (d > 0), depth, np.nan).astype(d.dtype)
    if isinstance(disparity, torch.Tensor):
        if not disparity.is_floating_point():
            raise ValueError(f"disparity must be a floating tensor, got {disparity.dtype}")
        d = disparity.to(torch.float64 if disparity.dtype == torch.float64 else torch.float32) + geometry.doffs
        depth = (geometry.focal * geometry.baseline) / d
        ok = torch.isfinite(d) & torch.isfinite(depth) & (d > 0)
        return torch.where(ok, depth, torch.full_like(d, float("nan")))
    raise ValueError(f"disparity must be a numpy array or a tensor, got {type(disparity).__name__}")
