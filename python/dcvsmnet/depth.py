"""Depth from disparity for a rectified pair: depth = focal * baseline / (disparity + doffs), and the
3-D points of a depth map.

focal is in pixels (of the images the disparity was computed on), baseline in any unit (the depth
comes in the same unit), doffs the x-difference of the two principal points in pixels (Middlebury's
calib.txt field; 0 for most rigs, whose rectification aligns them), (cx, cy) the left image's principal
point in pixels (only the points need it).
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
    """What turns disparity into depth: focal length (px), baseline (the depth's unit), doffs (px); and
    depth into points: the left image's principal point (cx, cy) in px, None for the image centre."""

    focal: float
    baseline: float
    doffs: float = 0.0
    cx: float | None = None
    cy: float | None = None

    def __post_init__(self) -> None:
        for name in ("focal", "baseline"):
            if not (_finite_number(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)!r}")
        for name in ("doffs", "cx", "cy"):
            value = getattr(self, name)
            if not (_finite_number(value) or (value is None and name != "doffs")):  # cx, cy may be left out
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("focal", "baseline", "doffs", "cx", "cy"):
            if getattr(self, name) is not None:  # plain floats in the arithmetic and the repr
                object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_calib(cls, path) -> "StereoGeometry":
        """From a Middlebury / ETH3D calib.txt: the focal length and principal point of
        cam0=[f 0 cx; 0 f cy; 0 0 1], baseline (Middlebury: mm, so depths in mm) and doffs (0 when absent)."""
        from .datasets import read_calib  # the one reader of that format (its errors name the file)
        from .io import UnreadableFileError

        values = read_calib(path)
        numbers = re.findall(r"[-+0-9.eE]+", str(values.get("cam0", "")))
        if "baseline" not in values or not numbers:
            raise UnreadableFileError(f"{path}: a calib.txt needs cam0=[f 0 cx; ...] and baseline=...")
        try:
            cx, cy = (float(numbers[2]), float(numbers[5])) if len(numbers) >= 6 else (None, None)
            return cls(float(numbers[0]), values["baseline"], values.get("doffs", 0.0), cx, cy)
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


def point_cloud(disparity: np.ndarray, geometry: StereoGeometry, image: np.ndarray | None = None):
    """The 3-D points of a disparity map's pixels that have a depth, in the left camera's frame (OpenCV's:
    x right, y down, z forward; the baseline's unit): float32 [N, 3] in row-major pixel order, and their
    colours uint8 [N, 3] from `image` (the left view, uint8 [H, W, 3]), or None without one.
    x = (u - cx) * z / focal, y = (v - cy) * z / focal at pixel column u, row v."""
    if not isinstance(disparity, np.ndarray):
        raise ValueError(f"disparity must be a numpy array, got {type(disparity).__name__}")
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be [H, W], got shape {disparity.shape}")
    if image is not None and (not isinstance(image, np.ndarray) or image.dtype != np.uint8
                              or image.shape != (*disparity.shape, 3)):
        raise ValueError(f"image must be uint8 [H, W, 3] of the disparity's size {disparity.shape}, got "
                         f"{getattr(image, 'dtype', type(image).__name__)} {getattr(image, 'shape', '')}")
    depth = disparity_to_depth(disparity, geometry)  # checks the dtype; NaN where there is no depth
    height, width = depth.shape
    cx = (width - 1) / 2 if geometry.cx is None else geometry.cx
    cy = (height - 1) / 2 if geometry.cy is None else geometry.cy
    v, u = np.nonzero(np.isfinite(depth))
    z = depth[v, u].astype(np.float64)
    points = np.stack([(u - cx) * z / geometry.focal, (v - cy) * z / geometry.focal, z], axis=1).astype(np.float32)
    kept = np.isfinite(points).all(axis=1)  # x or y past float32's range, beside a depth near it
    return points[kept], None if image is None else image[v[kept], u[kept]]
