"""Which implementation of the fused ops the network calls.

`"ext"` is the compiled extension (`import dcvsm_ext`), `"reference"` its pure-PyTorch twin
(`dcvsm_ext.reference`, the authors' numerics). Both expose the same six functions; the network
only ever calls them through an `OpSet`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from typing import Callable

_MODULES = {"ext": "dcvsm_ext", "reference": "dcvsm_ext.reference"}


@dataclass(frozen=True)
class OpSet:
    """The six ops of one implementation (a plain record, so models holding it deep-copy)."""

    name: str
    gwc_volume: Callable
    gwc_subtract_volume: Callable
    norm_correlation_volume: Callable
    concat_volume: Callable
    topk_regression: Callable
    context_upsample: Callable


OP_NAMES = tuple(f.name for f in fields(OpSet) if f.name != "name")


def get_ops(ops: str | OpSet = "ext") -> OpSet:
    """`"ext"` or `"reference"` (or an `OpSet`, returned as is) -> OpSet."""
    if isinstance(ops, OpSet):
        return ops
    if ops not in _MODULES:
        raise ValueError(f"ops must be one of {sorted(_MODULES)}, got {ops!r}")
    try:
        module = importlib.import_module(_MODULES[ops])
    except ImportError as exc:
        raise ImportError(f"ops={ops!r} needs the module {_MODULES[ops]!r}, which failed to import: {exc}") from exc
    missing = [name for name in OP_NAMES if not callable(getattr(module, name, None))]
    if missing:
        raise ImportError(
            f"ops={ops!r}: {_MODULES[ops]!r} lacks {', '.join(missing)} "
            "(is the extension built? see the README's install step)"
        )
    return OpSet(ops, *(getattr(module, name) for name in OP_NAMES))
