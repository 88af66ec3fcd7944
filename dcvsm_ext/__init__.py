"""Fused cost-volume ops for stereo networks (DCVSMNet, GwcNet, CoEx, ACVNet...), CPU and CUDA.

    import dcvsm_ext
    volume = dcvsm_ext.gwc_volume(left, right, max_disp=48, num_groups=20)

Every op has a pure-PyTorch twin of the same name in `dcvsm_ext.reference` that defines its numbers.
"""

import importlib.machinery
import os

import torch  # noqa: F401  (loads libtorch, which _C links against)


def _missing_library_hint() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    in_place = "`python setup.py build_ext --inplace`"
    reinstall = "`pip install --no-build-isolation .` from the source folder"
    source = os.path.isfile(os.path.join(here, os.pardir, "setup.py"))
    if any(os.path.isfile(os.path.join(here, "_C" + s)) for s in importlib.machinery.EXTENSION_SUFFIXES):
        return f"{here}'s copy does not load with this torch: rebuild it with {in_place if source else reinstall}"
    if source:
        # numpy's rule too: the clone's root on sys.path (the current folder for `python -m` and
        # `python -c`) puts this source folder before an installed package.
        return (f"{here} is a source folder without it, which Python imports before an installed copy "
                f"when it is the current folder: run from another folder, or build it in place with {in_place}")
    return f"it is missing: reinstall with {reinstall}"


try:
    from . import _C  # noqa: F401  (loading the library registers the ops with torch)
except ImportError as error:  # pragma: no cover - only without a built extension
    raise ImportError(f"dcvsm_ext's compiled library: {_missing_library_hint()}") from error

from . import _registrations  # noqa: F401,E402  (fake kernels and autograd)
from . import reference  # noqa: E402
from .ops import (  # noqa: E402
    CUDA_BUILT,
    concat_volume,
    context_upsample,
    conv3x3_winograd,
    conv_epilogue,
    gwc_subtract_volume,
    gwc_volume,
    norm_correlation_volume,
    topk_regression,
)


def has_cuda() -> bool:
    """True when the CUDA kernels were compiled into this build."""
    return CUDA_BUILT


__all__ = [
    "gwc_volume",
    "gwc_subtract_volume",
    "norm_correlation_volume",
    "concat_volume",
    "topk_regression",
    "context_upsample",
    "conv_epilogue",
    "conv3x3_winograd",
    "has_cuda",
    "reference",
]
