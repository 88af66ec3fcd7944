"""Checkpoints: the authors' format (per-variant names, float16 test vectors) and ours (config inside)."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest
import torch

import dcvsmnet
from dcvsmnet import VARIANTS, DCVSMNet, load_checkpoint, save_checkpoint
from dcvsmnet.checkpoint import authors_variants

@pytest.fixture
def authors(upstream):
    """The authors' checkpoint of gwc_and_norm_correlation (their names, "module." prefix, float16)."""
    return upstream["checkpoint"]


def _renamed(state_dict: dict, renames: dict, shapes: dict | None = None) -> dict:
    """An authors'-format state dict of another variant, made from the gwc_and_norm_correlation one."""
    out = {}
    for key, value in state_dict.items():
        for old, new in renames.items():
            key = key.replace(f"module.{old}.", f"module.{new}.")
        out[key] = torch.zeros(shapes[key], dtype=value.dtype) if shapes and key in shapes else value
    return out


_V_NAMES = {"group_stem": "v1_stem", "agg_group": "v1_agg", "corr_stem": "v2_stem", "agg": "v2_agg"}
_V2_STEM = "module.v2_stem.conv.weight"


def _sample():
    g = torch.Generator().manual_seed(0)
    return torch.randn(1, 3, 32, 64, generator=g), torch.randn(1, 3, 32, 64, generator=g)


def test_authors_checkpoint_variant_is_inferred_and_weights_are_float32(authors):
    assert authors_variants(authors["model"]) == ["gwc_and_norm_correlation"]
    model = load_checkpoint(authors, ops="reference")
    assert model.config == VARIANTS["gwc_and_norm_correlation"] and not model.training
    assert all(p.dtype == torch.float32 for p in model.parameters())
    explicit = load_checkpoint(authors, variant="gwc_and_norm_correlation", ops="reference")
    for (name, a), b in zip(model.state_dict().items(), explicit.state_dict().values()):
        assert torch.equal(a, b), name
    # every weight of the file arrives, renamed (the authors' float16 values are exact in float32)
    stem = authors["model"]["module.hourglass_2.coupling3.branch_2.2.weight"].float()
    assert torch.equal(model.branches[1].hourglass.coupling[0].fuse[2].weight, stem)


def test_authors_checkpoint_of_other_variant_is_refused(authors):
    with pytest.raises(ValueError, match=r"gwc_subtract_and_norm_correlation.*it holds gwc_and_norm_correlation"
                                         r"; missing keys: branches\.0\.agg\.\*, branches\.0\.stem\.\*, branches\.1\.agg\.\*, branches\.1\.stem\.\*; unexpected keys: agg\.\*, agg_group\.\*, "
                                         r"corr_stem\.\*, group_stem\.\*\)$"):
        load_checkpoint(authors, variant="gwc_subtract_and_norm_correlation", ops="reference")
    with pytest.raises(ValueError, match=r"'baseline'.*unexpected keys: branches\.1\.hourglass\.coupling\.\*\)$"):
        load_checkpoint(authors, variant="baseline", ops="reference")
    with pytest.raises(ValueError, match=r"'single_gwc'.*unexpected keys: agg\.\*, agg_group\.\*, branches\.1\.\*, corr_stem"):
        load_checkpoint(authors, variant="single_gwc", ops="reference")


def test_authors_v1_v2_names_tell_the_pairs_apart(authors):
    """gwc+norm and gwc_subtract+norm have equal shapes; only the authors' module names differ."""
    subtract_norm = _renamed(authors["model"], _V_NAMES)
    assert authors_variants(subtract_norm) == ["gwc_subtract_and_norm_correlation"]
    model = load_checkpoint({"model": subtract_norm}, ops="reference")
    assert model.config.cost_volumes == ("gwc_subtract", "norm_correlation")
    with pytest.raises(ValueError, match="'gwc_and_norm_correlation'.*holds gwc_subtract_and_norm_correlation"):
        load_checkpoint({"model": subtract_norm}, variant="gwc_and_norm_correlation", ops="reference")


def test_authors_ambiguous_pair_needs_the_variant(authors):
    """gwc+concat and gwc_subtract+concat checkpoints are identical in names and shapes."""
    with_concat = _renamed(authors["model"], _V_NAMES, {_V2_STEM: (8, 24, 3, 3, 3)})
    assert authors_variants(with_concat) == ["gwc_and_concat", "gwc_subtract_and_concat"]
    with pytest.raises(ValueError, match="cannot tell.*gwc_and_concat.*gwc_subtract_and_concat.*variant="):
        load_checkpoint({"model": with_concat}, ops="reference")
    model = load_checkpoint({"model": with_concat}, variant="gwc_substract_and_concat", ops="reference")
    assert model.config.cost_volumes == ("gwc_subtract", "concat")
    assert model.branches[1].stem.conv.weight.shape == (8, 24, 3, 3, 3)


def test_authors_checkpoint_with_a_missing_or_misshapen_key_is_refused(authors):
    state = dict(authors["model"])
    del state["module.spx_2.conv1.bn.running_var"]
    with pytest.raises(ValueError, match=r"missing keys: context\.up_2\.bn\.running_var"):
        load_checkpoint({"model": state}, variant="gwc_and_norm_correlation", ops="reference")
    state = _renamed(authors["model"], {}, {"module.corr_stem.conv.weight": (8, 24, 3, 3, 3)})
    with pytest.raises(ValueError, match=r"wrong shapes: branches\.1\.stem\.conv\.weight \(8, 24, 3, 3, 3\)"):
        load_checkpoint({"model": state}, variant="gwc_and_norm_correlation", ops="reference")


def test_our_round_trip_rebuilds_the_variant_and_gives_identical_outputs(tmp_path):
    torch.manual_seed(1)
    model = DCVSMNet.from_config(VARIANTS["gwc_and_norm_correlation_coupling_1"], ops="reference")
    left, right = _sample()
    with torch.no_grad():
        model.train()(left, right)  # move the BatchNorm running statistics off their defaults
        expected = model.eval()(left, right)
    path = tmp_path / "model.ckpt"
    save_checkpoint(model, path, epoch=7)
    assert sorted(os.listdir(tmp_path)) == ["model.ckpt"]  # no temporary file left behind
    loaded = load_checkpoint(path, ops="reference")
    assert loaded.config == model.config
    for (name, a), b in zip(model.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    with torch.no_grad():
        assert torch.equal(loaded(left, right), expected)
    assert torch.load(path)["epoch"] == 7


def test_our_checkpoint_of_other_variant_is_refused(tmp_path):
    path = tmp_path / "single.ckpt"
    save_checkpoint(DCVSMNet.from_config(VARIANTS["single_norm_correlation"], ops="reference"), path)
    with pytest.raises(ValueError, match=r"holds variant 'single_norm_correlation', not 'gwc_and_norm_correlation'"
                                         r": missing keys: branches\.1\.\*; wrong shapes: branches\.0\.stem\.conv\.weight \(8, 1, 3, 3, 3\) "
                                         r"\(expected \(8, 20, 3, 3, 3\)\)"):
        load_checkpoint(path, variant="gwc_and_norm_correlation", ops="reference")
    assert load_checkpoint(path, variant="single_norm_correlation", ops="reference").config.cost_volumes == (
        "norm_correlation",)


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "model.ckpt"
    model = DCVSMNet(ops="reference")
    save_checkpoint(model, path)
    before = path.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(model, path)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["model.ckpt"]


class _RunsACommand:
    def __reduce__(self):  # what unpickling it would run; a safe load runs nothing
        return os.system, ("exit 0",)


def test_unreadable_or_foreign_files_give_clear_errors(tmp_path):
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="cannot read checkpoint .*garbage.ckpt"):
        load_checkpoint(garbage, ops="reference")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.ckpt", ops="reference")
    tensor_file = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor_file)
    with pytest.raises(ValueError, match="holds a Tensor, not a dict"):
        load_checkpoint(tensor_file, ops="reference")
    with pytest.raises(ValueError, match="the given dict is not a DCVSMNet checkpoint: expected a state dict, or "
                                         "a dict with a 'model' or 'state_dict' entry"):
        load_checkpoint({"epoch": 3}, ops="reference")
    with pytest.raises(ValueError, match="fits none of the authors' variants"):  # an empty state dict
        load_checkpoint({"state_dict": {}}, ops="reference")
    with pytest.raises(ValueError, match="fits none of the authors' variants.*the closest is"):
        load_checkpoint({"model": {"module.conv.weight": torch.zeros(1)}}, ops="reference")
    for name, content in (("empty.pt", b""), ("text.pt", b"hello world\n")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=rf"cannot read checkpoint .*{name}': not a PyTorch checkpoint \(empty, "):
            load_checkpoint(tmp_path / name, ops="reference")
    with pytest.raises(ValueError, match="cannot read checkpoint '<BytesIO>': not a PyTorch checkpoint"):
        load_checkpoint(io.BytesIO(b"abc"), ops="reference")
    with pytest.raises(TypeError, match="a checkpoint is a path, a file object or a loaded dict, got int"):
        load_checkpoint(123, ops="reference")
    with pytest.raises(ValueError, match=r"keys that are not parameter names \(0\)"):
        load_checkpoint({"model": {0: torch.zeros(1)}}, ops="reference")
    unsafe = tmp_path / "numpy.pt"
    torch.save({"model": {}, "epoch": np.int64(3)}, unsafe)
    with pytest.raises(ValueError, match=r"Python objects that a safe load .* refuses \(numpy\..*scalar"):
        load_checkpoint(unsafe, ops="reference")
    runs_code = tmp_path / "runs_code.pt"
    torch.save({"model": {}, "x": _RunsACommand()}, runs_code)  # torch names os.system's module as blocked
    with pytest.raises(ValueError, match=r"Python objects that a safe load .* refuses \((posix|nt)\.system\)"):
        load_checkpoint(runs_code, ops="reference")
    with pytest.raises(ValueError, match="invalid 'config'"):
        load_checkpoint({"format": "dcvsmnet", "version": 1, "config": {"cost_volumes": ["sad"]}, "model": {}},
                        ops="reference")


def test_a_file_of_no_variant_names_the_closest_and_what_differs(authors):
    state = dict(authors["model"])
    del state["module.spx_2.conv1.bn.running_var"]
    with pytest.raises(ValueError, match=r"fits none of the authors' variants .*closest is 'gwc_and_norm_correlation': "
                                         r"missing keys: context\.up_2\.bn\.running_var \(keys as this library"):
        load_checkpoint({"model": state}, ops="reference")


def test_weights_of_another_kind_of_dtype_are_refused(authors):
    state = dict(authors["model"])
    state["module.corr_stem.conv.weight"] = state["module.corr_stem.conv.weight"].to(torch.int32)
    with pytest.raises(ValueError, match=r"wrong dtypes: branches\.1\.stem\.conv\.weight torch\.int32 \(expected floating\)"):
        load_checkpoint({"model": state}, variant="gwc_and_norm_correlation", ops="reference")
    state["module.corr_stem.conv.weight"] = authors["model"]["module.corr_stem.conv.weight"].to(torch.complex64)
    with pytest.raises(ValueError, match=r"wrong dtypes: .* torch\.complex64 \(expected floating\)"):
        load_checkpoint({"model": state}, variant="gwc_and_norm_correlation", ops="reference")


def test_weights_that_are_not_finite_are_refused(authors):
    # A diverged run's weights used to load and give NaN disparities everywhere, without a word.
    state = dict(authors["model"])
    weight = state["module.corr_stem.conv.weight"].clone()
    weight.view(-1)[0] = float("nan")
    state["module.corr_stem.conv.weight"] = weight
    with pytest.raises(ValueError, match=r"NaN or infinite weights \(module\.corr_stem\.conv\.\*\): .*diverged"):
        load_checkpoint({"model": state}, ops="reference")


def test_a_training_state_given_as_a_checkpoint_points_to_the_weights(tmp_path):
    state = tmp_path / "train_state.pt"
    torch.save({"model": {}, "rng": np.random.get_state()}, state)  # numpy state: a safe load refuses it
    with pytest.raises(ValueError, match="train_state.pt is a training state, for dcvsm train --resume: load best.pt"):
        load_checkpoint(state, ops="reference")


def test_save_refuses_extras_a_safe_load_cannot_read(tmp_path):
    model, path = DCVSMNet(ops="reference"), tmp_path / "model.ckpt"
    with pytest.raises(ValueError, match=r"extra entry 'epoch' holds .*numpy.*which a safe load"):
        save_checkpoint(model, path, step=3, epoch=np.int64(3))
    with pytest.raises(ValueError, match="config name entries the checkpoint writes itself"):
        save_checkpoint(model, path, config={"mine": 1})
    assert not path.exists()
    save_checkpoint(model, path, epoch=3, metrics={"epe": 1.5, "history": [(1, 2.0)]}, note=None)
    assert torch.load(path, weights_only=True)["metrics"]["history"] == [(1, 2.0)]


def test_other_format_versions_are_refused(tmp_path):
    path = tmp_path / "model.ckpt"
    save_checkpoint(DCVSMNet(ops="reference"), path)
    data = torch.load(path)
    with pytest.raises(ValueError, match="format version 99; this dcvsmnet reads version 1"):
        load_checkpoint({**data, "version": 99}, ops="reference")


def test_the_disparity_range_is_chosen_at_load_time(tmp_path, authors):
    """The weights do not depend on max_disp: any checkpoint builds at the range asked for, and a
    variant given to check the file is compared without it."""
    path = tmp_path / "d64.ckpt"
    save_checkpoint(DCVSMNet(max_disp=64, ops="reference"), path)
    assert load_checkpoint(path, ops="reference").config.max_disp == 64  # the saved range by default
    assert load_checkpoint(path, ops="reference", max_disp=128).config.max_disp == 128
    assert load_checkpoint(path, variant="gwc_and_norm_correlation", ops="reference").config.max_disp == 64
    assert load_checkpoint(authors, ops="reference", max_disp=96).config.max_disp == 96
    with pytest.raises(ValueError, match="max_disp must be a positive multiple of 32"):
        load_checkpoint(path, ops="reference", max_disp=100)


def test_only_a_dcvsmnet_is_saved(tmp_path):
    path = tmp_path / "keep.ckpt"
    model = DCVSMNet(max_disp=64, ops="reference")
    save_checkpoint(torch.compile(model), path)  # the wrapped network; compiling waits for a first call
    assert load_checkpoint(path, ops="reference").config == model.config
    before = path.read_bytes()
    for other, message in [(dcvsmnet.optimize_for_inference(model), "save the DCVSMNet given to optimize"),
                           (torch.nn.Linear(2, 2), "got Linear"), (None, "got NoneType")]:
        with pytest.raises(ValueError, match=message):
            save_checkpoint(other, path)
    assert path.read_bytes() == before


def test_plain_state_dicts_load_as_their_checkpoints_do(authors, tmp_path):
    """torch.save(model.state_dict()) and {"state_dict": ...} files, in our names or the authors',
    and a torch.compile'd model's (its "_orig_mod." prefix): what they lack is the variant, which is
    inferred where the keys tell it and must be named where they do not."""
    reference = load_checkpoint(authors, ops="reference").state_dict()

    def loads_as_reference(source, **kwargs):
        loaded = load_checkpoint(source, ops="reference", **kwargs).state_dict()
        assert loaded.keys() == reference.keys() and all(torch.equal(loaded[k], reference[k]) for k in loaded)

    loads_as_reference(dict(authors["model"]))
    loads_as_reference({"state_dict": authors["model"], "epoch": 3})
    ours = {f"_orig_mod.{k}": v for k, v in reference.items()}
    torch.save(ours, tmp_path / "ours.pt")
    loads_as_reference(tmp_path / "ours.pt", variant="gwc_and_norm_correlation")
    with pytest.raises(ValueError, match="cannot tell the variant .*gwc_and_norm_correlation and "
                                         "gwc_subtract_and_norm_correlation alike; name one"):
        load_checkpoint(tmp_path / "ours.pt", ops="reference")


def test_a_state_dict_of_non_tensors_is_refused():
    with pytest.raises(ValueError, match=r"holds non-tensors \(a\)"):
        load_checkpoint({"model": {"a": 1, "b": torch.zeros(1)}}, ops="reference")


def test_package_exports_the_documented_api():
    for name in ("DCVSMNet", "DCVSMNetConfig", "VARIANTS", "load_checkpoint", "save_checkpoint", "predict",
                 "disparity_loss", "end_point_error", "d1_error", "bad_pixel_rate", "valid_mask"):
        assert hasattr(dcvsmnet, name), name
