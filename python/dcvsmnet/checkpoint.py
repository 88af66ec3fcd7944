"""Reading and writing checkpoints: ours (config + state dict) and the authors'.

Ours: `{"format": "dcvsmnet", "version": 1, "config": {...}, "model": state_dict, ...extra}`; the
file alone rebuilds the model. The authors': `{"model": state_dict, ...}` with keys prefixed
"module." (DataParallel) and their module names, which differ by variant. Following timm's
`checkpoint_filter_fn`, `authors_to_ours` renames their keys onto our module tree, then the load
is strict: a checkpoint of another variant is refused with the variant it holds and the keys
that differ, never half loaded.
"""

from __future__ import annotations

import dataclasses
import io
import os
import pickle
import re

import torch

from .backend import OpSet
from .config import AUTHORS_PAIRS, VARIANTS, DCVSMNetConfig, get_variant
from .io import atomic_output
from .model import DCVSMNet

FORMAT = "dcvsmnet"
VERSION = 1
STATE_FILE = "train_state.pt"  # what `dcvsm train` resumes from: weights and optimiser, not a checkpoint

# Their `BasicConv` creates a BatchNorm even with bn=False; the last transposed conv of each
# hourglass never calls it. We build no such layer and drop its 2 x 2 parameters and buffers.
_AUTHORS_DEAD = re.compile(r"^hourglass_[12]\.conv1_up\.bn\.")

_HOURGLASS_RENAMES = [
    (r"\.conv([123])\.", lambda m: f".down.{int(m[1]) - 1}."),
    (r"\.conv([123])_up\.", lambda m: f".up.{3 - int(m[1])}."),
    (r"\.agg_([01])\.", r".merge.\1."),
    (r"\.coupling([123])\.", lambda m: f".coupling.{3 - int(m[1])}."),
    (r"\.branch_1\.", ".lower."),
    (r"\.branch_2\.", ".fuse."),
]
_TOP_RENAMES = [
    (r"^feature_extraction\.firstconv\.", "features.stem."),
    (r"^feature_extraction\.lastconv\.", "features.compress."),
    (r"^feature_extraction\.", "features."),
    (r"^hourglass_([12])\.", lambda m: f"branches.{int(m[1]) - 1}.hourglass."),
    (r"^cat_agg\.", "cost_agg."),
    # nn.Sequential(BasicConv, Conv2d, BatchNorm2d, ReLU) -> (ConvBnAct, ConvBnAct)
    (r"^(stem_2|stem_4|spx_4)\.0\.", lambda m: f"context.{_CONTEXT[m[1]]}.0."),
    (r"^(stem_2|stem_4|spx_4)\.1\.", lambda m: f"context.{_CONTEXT[m[1]]}.1.conv."),
    (r"^(stem_2|stem_4|spx_4)\.2\.", lambda m: f"context.{_CONTEXT[m[1]]}.1.bn."),
    (r"^spx_2\.conv1\.", "context.up_2."),
    (r"^spx_2\.conv2\.", "context.fuse_2."),
    (r"^spx\.0\.", "context.up_1."),
]
_CONTEXT = {"stem_2": "down_2", "stem_4": "down_4", "spx_4": "merge_4"}


def _authors_branch_names(config: DCVSMNetConfig) -> tuple[tuple[str, str], tuple[str, str]]:
    """(stem, agg) module names of the upper and lower branch in the authors' model of `config`."""
    if config.cost_volumes == ("gwc", "norm_correlation"):
        return ("group_stem", "agg_group"), ("corr_stem", "agg")
    return ("v1_stem", "v1_agg"), ("v2_stem", "v2_agg")


def authors_to_ours(state_dict: dict, config: DCVSMNetConfig) -> dict:
    """The authors' state dict of variant `config` ("module." prefix optional) -> our key names.

    Keys no rule renames keep their name, so a mismatch shows up in the strict comparison.
    """
    branch_renames = [
        (rf"^{old}\.", f"branches.{i}.{new}.")
        for i, names in enumerate(_authors_branch_names(config))
        for old, new in zip(names, ("stem", "agg"))
    ]
    out = {}
    for key, value in state_dict.items():
        key = key.removeprefix("module.")
        if _AUTHORS_DEAD.match(key):
            continue
        for pattern, repl in _TOP_RENAMES + branch_renames:
            key, n = re.subn(pattern, repl, key)
            if n:
                break
        if key.startswith("branches."):
            for pattern, repl in _HOURGLASS_RENAMES:
                key = re.sub(pattern, repl, key)
        out[key] = value
    return out


def _expected(config: DCVSMNetConfig) -> dict[str, torch.Tensor]:
    """Key -> meta tensor (shape, dtype) of the state dict of `config`, built on the meta device (no
    memory, no init)."""
    with torch.device("meta"):
        model = DCVSMNet.from_config(config, ops="reference")
    return model.state_dict()


def _kind(t: torch.Tensor) -> str:
    """What load_state_dict's copy keeps exactly: floating tensors take any floating dtype, counters
    (BatchNorm's num_batches_tracked) any integer one; a complex or bool tensor fits neither."""
    if t.is_complex() or t.dtype == torch.bool:
        return str(t.dtype).removeprefix("torch.")
    return "floating" if t.is_floating_point() else "integer"


def _mismatches(state_dict: dict, config: DCVSMNetConfig) -> tuple[set, set, list, list]:
    """(missing keys, unexpected keys, "key shape (expected ...)" lines, "key dtype (expected ...)" lines)
    of `state_dict` against the model of `config`."""
    expected = _expected(config)
    common = sorted(expected.keys() & state_dict.keys())
    shapes = [f"{k} {tuple(state_dict[k].shape)} (expected {tuple(expected[k].shape)})"
              for k in common if state_dict[k].shape != expected[k].shape]
    dtypes = [f"{k} {state_dict[k].dtype} (expected {_kind(expected[k])})"
              for k in common if _kind(state_dict[k]) != _kind(expected[k])]
    return expected.keys() - state_dict.keys(), state_dict.keys() - expected.keys(), shapes, dtypes


def _differences(state_dict: dict, config: DCVSMNetConfig) -> str:
    """'' when `state_dict` fits `config` exactly, else what is missing, unexpected, misshapen or of
    another kind of dtype."""
    missing, unexpected, shapes, dtypes = _mismatches(state_dict, config)
    everything = missing | state_dict.keys()  # the keys of both
    parts = [f"{label}: {text}" for label, text in (
        ("missing keys", _summarize(missing, everything)), ("unexpected keys", _summarize(unexpected, everything)),
        ("wrong shapes", ", ".join(shapes)), ("wrong dtypes", _first(dtypes))) if text]
    return "; ".join(parts)


def _first(items: list[str], most: int = 12) -> str:
    return ", ".join(items[:most]) + (f" (+{len(items) - most} more)" if len(items) > most else "")


def _prefixes(key: str) -> list[str]:
    parts = key.split(".")
    return [".".join(parts[:n]) for n in range(1, len(parts) + 1)]


def _summarize(keys: set[str], everything: set[str], most: int = 12) -> str:
    """Keys shortened to the shortest prefix all of whose keys are listed: 'branches.1.*, stem.bn.bias'."""
    counts: dict[str, int] = {}
    for key in everything:
        for prefix in _prefixes(key):
            counts[prefix] = counts.get(prefix, 0) + 1
    listed: dict[str, int] = {}
    for key in keys:
        for prefix in _prefixes(key):
            listed[prefix] = listed.get(prefix, 0) + 1
    items = sorted({next((p if p == key else p + ".*") for p in _prefixes(key) if listed[p] == counts[p])
                    for key in keys})
    return _first(items, most)


def _distance(state_dict: dict, config: DCVSMNetConfig) -> int:
    """How many keys of the authors' `state_dict` do not fit the model of `config`."""
    return sum(map(len, _mismatches(authors_to_ours(state_dict, config), config)))


def authors_variants(state_dict: dict) -> list[str]:
    """The authors' variants whose model matches this (their-format) state dict exactly.

    Their files cannot tell gwc_and_concat from gwc_subtract_and_concat (same names and shapes).
    """
    return [name for name in AUTHORS_PAIRS
            if not _differences(authors_to_ours(state_dict, VARIANTS[name]), VARIANTS[name])]


_RESERVED = ("format", "version", "config", "model")


def save_checkpoint(model: DCVSMNet, path: str | os.PathLike, **extra) -> None:
    """Write `model` (its config and state dict, plus `extra` entries such as the epoch) to `path`.

    Atomic: written to a temporary file beside `path`, then renamed over it. A `torch.compile`d
    DCVSMNet is saved as the network it wraps. `extra` values must be what `torch.load(weights_only=True)`
    reads back (plain Python values, tensors, and dicts / lists / tuples of them), as `load_checkpoint`
    reads files that way.
    """
    model = getattr(model, "_orig_mod", model)  # torch.compile's wrapper
    if not isinstance(model, DCVSMNet):
        hint = (": save the DCVSMNet given to optimize_for_inference (its BatchNorm is folded away here)"
                if hasattr(model, "net") and isinstance(model.net, DCVSMNet) else "")
        raise ValueError(f"save_checkpoint writes a DCVSMNet, got {type(model).__name__}{hint}")
    reserved = sorted(set(extra) & set(_RESERVED))
    if reserved:
        raise ValueError(f"save_checkpoint: {', '.join(reserved)} name entries the checkpoint writes itself; "
                         "give the extra entries other names")
    for name, value in extra.items():
        buffer = io.BytesIO()
        torch.save(value, buffer)
        buffer.seek(0)
        unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(buffer)
        if unsafe:
            raise ValueError(f"save_checkpoint: extra entry {name!r} holds {', '.join(unsafe)}, which a safe "
                             "load (torch.load(weights_only=True)) refuses; pass plain Python values, tensors, "
                             "and dicts / lists / tuples of them (e.g. int(x) for a numpy integer)")
    # CPU tensors: a file written during GPU training loads anywhere with a plain torch.load.
    state_dict = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    payload = {**extra, "format": FORMAT, "version": VERSION, "config": model.config.to_dict(), "model": state_dict}
    with atomic_output(path) as f:
        torch.save(payload, f)


def _name(source) -> str:
    """How messages name a checkpoint source."""
    if isinstance(source, dict):
        return "the given dict"
    if isinstance(source, (str, os.PathLike)):
        return repr(os.fspath(source))
    return repr(getattr(source, "name", f"<{type(source).__name__}>"))


def _read(source) -> dict:
    if isinstance(source, dict):
        return source
    if not isinstance(source, (str, os.PathLike)) and not hasattr(source, "read"):
        raise TypeError(f"a checkpoint is a path, a file object or a loaded dict, got {type(source).__name__}")
    name = _name(source)
    try:
        data = torch.load(source, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:
        hint = (f"; {STATE_FILE} is a training state, for dcvsm train --resume: load best.pt or final.pt "
                "from its folder" if os.path.basename(str(getattr(source, "name", source))) == STATE_FILE else "")
        raise ValueError(f"cannot read checkpoint {name}: {load_error(exc)}{hint}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"checkpoint {name} holds a {type(data).__name__}, not a dict")
    return data


def _with_model_entry(data: dict) -> dict:
    """Plain state dicts in the checkpoint layout, under "model"."""
    if "model" not in data:
        if isinstance(data.get("state_dict"), dict):  # another common layout: {"state_dict": ..., "epoch": ...}
            return {**data, "model": data["state_dict"]}
        if data and all(isinstance(v, torch.Tensor) for v in data.values()):  # torch.save(model.state_dict())
            return {"model": data}
    return data


def load_error(exc: Exception) -> str:
    """What a failed torch.load means, in one line (its own message is a page, with advice to load unsafely)."""
    # "Unsupported global: GLOBAL x.y was not an allowed global" or, for os, subprocess and the like,
    # "Trying to load unsupported GLOBAL posix.system whose module posix is blocked".
    unsafe = re.findall(r"unsupported (?:global: )?GLOBAL ([\w.]+)", str(exc), re.IGNORECASE)
    if unsafe:
        return (f"it holds Python objects that a safe load (torch.load(weights_only=True)) refuses "
                f"({', '.join(unsafe)}); checkpoints are only read that way")
    if isinstance(exc, (EOFError, IndexError, KeyError, pickle.UnpicklingError)) or not str(exc):
        return f"not a PyTorch checkpoint (empty, truncated or another kind of file; {type(exc).__name__})"
    return f"{type(exc).__name__}: {str(exc).splitlines()[0]}"


def load_checkpoint(source, variant: str | DCVSMNetConfig | None = None,
                    ops: str | OpSet = "ext", max_disp: int | None = None) -> DCVSMNet:
    """Build the model a checkpoint holds and load its weights (strictly).

    source: a path, or the already loaded dict: our checkpoint, the authors', or a plain state dict in
    either's names (`torch.save(model.state_dict())`, or under a "state_dict" entry). variant: the
    expected variant (a `VARIANTS` name or a config; its cost volumes and coupling are checked, not its
    max_disp). Our files store theirs, so
    it is optional; the authors' files do not, so without it the variant is inferred from the keys
    where that is unambiguous. max_disp: the disparity range of the network built (default: the one
    the checkpoint was saved with; 192 for the authors'): the weights do not depend on it, the 3-D
    convolutions slide along the disparity axis. Floating tensors are cast to float32 (the authors'
    test vectors store float16). Returns the model in eval mode.
    """
    data = _with_model_entry(_read(source))
    if not isinstance(data.get("model"), dict):
        raise ValueError(f"{_name(source)} is not a DCVSMNet checkpoint: expected a state dict, or a dict with a "
                         "'model' or 'state_dict' entry holding one")
    odd_keys = [k for k in data["model"] if not isinstance(k, str)]
    if odd_keys:
        raise ValueError(f"{_name(source)} is not a DCVSMNet checkpoint: its state dict has keys that are not "
                         f"parameter names ({', '.join(map(repr, odd_keys[:5]))})")
    odd = sorted(k for k, v in data["model"].items() if not isinstance(v, torch.Tensor))
    if odd:
        raise ValueError(f"{_name(source)} is not a DCVSMNet checkpoint: its state dict holds non-tensors "
                         f"({_summarize(set(odd), set(data['model']))})")
    # torch.compile's wrapper saves its network under _orig_mod (DataParallel's "module." is the authors').
    state_dict = {k.replace("_orig_mod.", ""): v.float() if v.is_floating_point() else v
                  for k, v in data["model"].items()}
    not_finite = {k for k, v in state_dict.items() if v.is_floating_point() and not torch.isfinite(v).all()}
    if not_finite:  # its disparities would be NaN everywhere
        raise ValueError(f"checkpoint holds NaN or infinite weights ({_summarize(not_finite, set(state_dict))}): "
                         "the run that saved it had diverged")
    wanted = None if variant is None else get_variant(variant)

    if data.get("format") == FORMAT:
        if data.get("version") != VERSION:
            raise ValueError(f"checkpoint is of format version {data.get('version')!r}; this dcvsmnet reads "
                             f"version {VERSION}")
        try:
            held = DCVSMNetConfig.from_dict(data["config"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"checkpoint has an invalid 'config' entry: {exc}") from exc
        if wanted is not None and dataclasses.replace(wanted, max_disp=held.max_disp) != held:
            raise ValueError(f"checkpoint holds variant {held.name!r}, not {wanted.name!r}: "
                             f"{_differences(state_dict, wanted) or 'same keys, other config'}")
        config = held
    else:  # the authors' format
        if wanted is None:
            found = authors_variants(state_dict)
            if len(found) > 1:
                raise ValueError(f"cannot tell the variant of this checkpoint: it fits {' and '.join(found)} "
                                 "alike; name one (variant=..., or dcvsm's --cost-volumes)")
            if not found:
                closest = min(AUTHORS_PAIRS, key=lambda name: _distance(state_dict, VARIANTS[name]))
                raise ValueError(
                    "checkpoint fits none of the authors' variants (nor is it one of ours); the closest is "
                    f"{closest!r}: {_differences(authors_to_ours(state_dict, VARIANTS[closest]), VARIANTS[closest])} "
                    "(keys as this library names them)")
            wanted = VARIANTS[found[0]]
        config = dataclasses.replace(wanted, max_disp=192)  # the authors' code fixes it
        state_dict = authors_to_ours(state_dict, config)

    problems = _differences(state_dict, config)
    if problems:
        held = authors_variants(data["model"]) if data.get("format") != FORMAT else []
        holds = f"it holds {' or '.join(held)}; " if held else ""
        raise ValueError(f"checkpoint does not fit variant {config.name!r} ({holds}{problems})")
    if max_disp is not None:
        config = dataclasses.replace(config, max_disp=max_disp)  # validated by the config
    model = DCVSMNet.from_config(config, ops=ops)
    model.load_state_dict(state_dict, strict=True)
    return model.eval()
