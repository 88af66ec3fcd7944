"""numpy's global RNG state in a training state file, read without unpickling numpy objects.

A training state stores `np.random.get_state()` with its key array as a list of ints, so that
`torch.load(weights_only=True)` reads it. States written before that held the array itself. Allowing
numpy's own `_reconstruct`, `ndarray` and `dtype` to read them would let a crafted file build arrays of
any dtype (an object field over raw bytes reads arbitrary memory), so those names are mapped to the
stand-ins below, which accept exactly the pickle of a 624-word little-endian uint32 array (MT19937's
keys) and nothing else.
"""

from __future__ import annotations

import numpy as np
import torch

_KEYS = 624  # MT19937's state words
_UINT32_ARGS = ("u4", False, True)  # how numpy pickles dtype('<u4'): dtype(*args), then its state
_UINT32_STATE = (3, "<", None, None, None, -1, -1, 0)


def rng_state() -> tuple:
    """np.random.get_state() with the key array as a list of ints."""
    name, keys, *rest = np.random.get_state()
    return (name, keys.tolist(), *rest)


def set_rng_state(state) -> None:
    """The inverse of `rng_state`; takes the old layout (an array of keys) too."""
    name, keys, *rest = state
    keys = keys.values if isinstance(keys, _Keys) else keys
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))


class _Refused(ValueError):
    pass


class _UInt32:
    """Stands for numpy.dtype while an old state loads: uint32, little endian, only."""

    def __init__(self, *args):
        if args != _UINT32_ARGS:
            raise _Refused(f"a numpy dtype other than uint32 ({args!r})")

    def __setstate__(self, state):
        if tuple(state) != _UINT32_STATE:
            raise _Refused(f"a numpy dtype state other than little-endian uint32's ({state!r})")


class _Keys:
    """Stands for numpy.ndarray while an old state loads: MT19937's 624 uint32 keys, only."""

    values: list[int]

    def __setstate__(self, state):
        version, shape, dtype, fortran, data = state
        if not (isinstance(dtype, _UInt32) and tuple(shape) == (_KEYS,) and not fortran
                and isinstance(data, bytes) and len(data) == 4 * _KEYS):
            raise _Refused("a numpy array other than the 624 uint32 keys of numpy's RNG")
        self.values = np.frombuffer(data, "<u4").tolist()


def _reconstruct(cls, shape, code):
    if cls is not _Keys or tuple(shape) != (0,) or code != b"b":
        raise _Refused("a numpy array other than the 624 uint32 keys of numpy's RNG")
    return _Keys()


def old_layout():
    """A context in which torch.load(weights_only=True) reads states of the old layout (numpy 1 and 2
    names); anything else numpy in the file fails the load."""
    names = [(_reconstruct, f"{module}.multiarray._reconstruct") for module in ("numpy.core", "numpy._core")]
    return torch.serialization.safe_globals(names + [(_Keys, "numpy.ndarray"), (_UInt32, "numpy.dtype")])
