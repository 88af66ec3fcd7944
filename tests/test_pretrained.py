"""The shipped weights: they load, run at any disparity range, and beat OpenCV's SGBM on the real
Middlebury Motorcycle pair (held out: never used for training or model selection)."""

import pathlib
import sys

import numpy as np
import pytest
import torch

import dcvsmnet
from dcvsmnet import pretrained

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))
from motorcycle_vs_sgbm import score, sgbm  # noqa: E402  (the benchmark's rule and SGBM's parameters)


@pytest.fixture(scope="module")
def motorcycle():
    from skimage.data import stereo_motorcycle

    return stereo_motorcycle()


def test_shipped_weights_beat_sgbm_on_motorcycle(motorcycle):
    left, right, gt = motorcycle
    ours = score(dcvsmnet.predict(dcvsmnet.load_pretrained(), left, right), gt)
    theirs = score(sgbm(left, right), gt)
    assert theirs["bad-2.0"] == pytest.approx(18.0, abs=0.5)  # the figure for these parameters
    assert ours["bad-2.0"] < theirs["bad-2.0"] and ours["EPE"] < theirs["EPE"], (ours, theirs)
    assert ours["bad-2.0"] < 10.1 and ours["EPE"] < 1.40, ours  # the shipped file's figures (9.89 %, 1.37 px)


def test_the_weights_do_not_depend_on_the_disparity_range():
    full, small = dcvsmnet.load_pretrained(), dcvsmnet.load_pretrained(max_disp=64)
    assert small.config.max_disp == 64 and full.config.max_disp == 192
    assert all(torch.equal(a, b) for a, b in zip(full.state_dict().values(), small.state_dict().values()))
    assert not full.training and next(full.parameters()).dtype == torch.float32


@pytest.mark.parametrize("device, message", [
    ("gpu", "device must be cpu or cuda"),
    (torch.device("meta"), "device must be cpu or cuda"),
    pytest.param("cuda", "device cuda: no CUDA GPU", marks=pytest.mark.skipif(torch.cuda.is_available(),
                                                                               reason="a GPU is there")),
])
def test_a_bad_device_is_named_as_the_argument(device, message):
    with pytest.raises(ValueError, match=message) as error:
        dcvsmnet.load_pretrained(device=device)
    assert "--device" not in str(error.value)  # a library call, not the command line


def test_missing_weights_are_reported(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "WEIGHTS", tmp_path / "none.pt")
    assert not dcvsmnet.has_pretrained()
    with pytest.raises(FileNotFoundError, match="no pretrained weights in this installation"):
        dcvsmnet.load_pretrained()


def test_score_counts_invalid_estimates_as_wrong():
    gt = np.array([[10.0, 20.0, np.inf, 0.0]], np.float32)
    est = np.array([[10.5, np.nan, 3.0, 7.0]], np.float32)
    result = score(est, gt)  # two counted pixels: one right, one missing (error = its ground truth, 20)
    assert result == {"bad-2.0": 50.0, "EPE": pytest.approx(10.25), "bad-1.0": 50.0, "pixels": 2}
