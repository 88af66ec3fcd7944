"""predict: normalisation, top/right padding (zeros or replicated edges) to multiples of 32, cropping
back, any size and batch."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from skimage import data

from dcvsmnet import DCVSMNet, end_point_error, load_checkpoint, predict, valid_mask

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _ops() -> str:
    try:
        DCVSMNet(ops="ext")
    except ImportError:
        return "reference"
    return "ext"


@pytest.fixture(scope="module")
def model(upstream):
    """The authors' checkpoint (random weights) from tests/data, via tests/conftest.py."""
    return load_checkpoint(upstream["checkpoint"], ops=_ops())


def _pair(batch: int, h: int, w: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return tuple(rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8) for _ in range(2))


def _by_hand(model, left: np.ndarray, right: np.ndarray, replicate: bool = False) -> torch.Tensor:
    """The authors' KITTI test path written out: ToTensor, Normalize, zeros on top and right, crop;
    or the top and right filled with copies of the first row and the last column."""
    b, h, w, _ = left.shape
    hp, wp = -(-h // 32) * 32, -(-w // 32) * 32
    canvases = []
    for image in (left, right):
        x = (torch.from_numpy(image).permute(0, 3, 1, 2).float() / 255 - MEAN) / STD
        canvas = torch.zeros(b, 3, hp, wp)
        canvas[:, :, hp - h:, :w] = x
        if replicate:
            canvas[:, :, :hp - h, :w] = x[:, :, :1, :]
            canvas[:, :, :, w:] = canvas[:, :, :, w - 1:w]
        canvases.append(canvas)
    with torch.no_grad():
        return model.eval()(*canvases)[:, hp - h:, :w]


def test_motorcycle_pair_full_size(model):
    left, right, gt = data.stereo_motorcycle()  # 500 x 741: padded to 512 x 768 inside
    disparity = predict(model, left, right)
    assert isinstance(disparity, np.ndarray) and disparity.dtype == np.float32
    assert disparity.shape == (500, 741) == gt.shape
    assert np.isfinite(disparity).all() and 0 <= disparity.min() and disparity.max() <= model.config.max_disp
    gt = torch.from_numpy(gt)  # inf where unknown: outside the valid mask
    epe = end_point_error(torch.from_numpy(disparity), gt, valid_mask(gt))
    assert torch.isfinite(epe)  # random weights: the value means nothing, only that it is computed


def test_predict_matches_the_padding_written_out(model):
    left, right = _pair(2, 40, 70)
    expected = _by_hand(model, left, right)
    got = predict(model, torch.from_numpy(left), torch.from_numpy(right))
    assert isinstance(got, torch.Tensor) and got.shape == (2, 40, 70)
    assert torch.equal(got, expected)


def test_replicate_padding_matches_the_edges_written_out(model):
    left, right = _pair(2, 40, 70, seed=4)
    got = predict(model, left, right, pad="replicate")
    np.testing.assert_array_equal(got, _by_hand(model, left, right, replicate=True).numpy())
    assert not np.array_equal(got, predict(model, left, right))  # the padding reaches the output
    with pytest.raises(ValueError, match="pad must be one of zeros, replicate, got 'reflect'"):
        predict(model, left, right, pad="reflect")


def test_single_image_and_float_input_agree_with_a_batch_of_one(model):
    left, right = _pair(2, 33, 64, seed=1)
    assert predict(model, left, right).shape == (2, 33, 64)
    single = predict(model, left[1], right[1])
    assert single.shape == (33, 64)
    np.testing.assert_array_equal(single, predict(model, left[1:], right[1:])[0])
    as_float = predict(model, torch.from_numpy(left[1]).permute(2, 0, 1) / 255.0,
                       torch.from_numpy(right[1]).permute(2, 0, 1) / 255.0)
    np.testing.assert_array_equal(as_float.numpy(), single)


def test_exact_multiple_of_32_is_not_padded(model):
    left, right = _pair(1, 32, 64, seed=2)
    with torch.no_grad():
        left_t, right_t = ((torch.from_numpy(x).permute(0, 3, 1, 2).contiguous() / 255 - MEAN) / STD
                           for x in (left, right))
        direct = model.eval()(left_t, right_t)
    assert torch.equal(torch.from_numpy(predict(model, left, right)), direct)


def test_predict_restores_train_mode(model):
    """Each module's own: fine-tuning with frozen BatchNorm keeps those layers in eval mode."""
    left, right = _pair(1, 32, 32, seed=3)
    model.train()
    frozen = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for bn in frozen:
        bn.eval()
    try:
        out = predict(model, left[0], right[0])
        assert model.training and out.shape == (32, 32)
        assert frozen and not any(bn.training for bn in frozen)
        assert all(m.training for m in model.modules() if m not in frozen)
    finally:
        model.eval()


@pytest.mark.parametrize(
    "left, right, match",
    [
        (np.zeros((32, 64), np.uint8), np.zeros((32, 64), np.uint8), r"uint8 image must be \[H, W, 3\]"),
        (np.zeros((32, 64, 4), np.uint8), np.zeros((32, 64, 4), np.uint8), r"uint8 image must be"),
        (np.zeros((32, 64, 3), np.uint8), np.zeros((32, 48, 3), np.uint8), "same shape"),
        (torch.zeros(32, 64, 3), torch.zeros(32, 64, 3), r"floating image must be \[3, H, W\]"),
        (np.zeros((32, 64, 3), np.int32), np.zeros((32, 64, 3), np.int32), "uint8 .* or floating"),
        (np.zeros((32, 64, 3), object), np.zeros((32, 64, 3), object), r"uint8 .* or floating .*got object"),
        ([[0]], [[0]], "numpy array or a torch.Tensor"),
        (np.zeros((0, 64, 3), np.uint8), np.zeros((0, 64, 3), np.uint8), r"left is empty: \(0, 64, 3\)"),
        (torch.zeros(3, 32, 0), torch.zeros(3, 32, 0), "left is empty"),
        (torch.full((3, 32, 64), 255.0), torch.zeros(3, 32, 64), r"values in \[0, 1\], got 255 to 255 \(divide"),
        (torch.zeros(3, 32, 64), torch.full((3, 32, 64), -0.5), r"right: .*got -0.5 to -0.5"),
        (torch.full((3, 32, 64), float("nan")), torch.zeros(3, 32, 64), "left holds NaN or infinite values"),
    ],
)
def test_predict_rejects_bad_images(model, left, right, match):
    with pytest.raises(ValueError, match=match):
        predict(model, left, right)


def test_predict_takes_read_only_and_big_endian_arrays(model):
    """A memmap or np.frombuffer array is read-only, a file's floats may be big-endian: both are copied,
    without torch's warning, and give the same disparity."""
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (32, 64, 3), dtype=np.uint8) for _ in range(2))
    expected = predict(model, left, right)
    read_only = [np.frombuffer(a.tobytes(), np.uint8).reshape(a.shape) for a in (left, right)]
    big_endian = [(a.transpose(2, 0, 1) / 255).astype(">f4") for a in (left, right)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(predict(model, *read_only), expected)
        np.testing.assert_allclose(predict(model, *big_endian), expected, atol=1e-4)


def test_predict_takes_floats_a_little_outside_0_1_and_needs_a_model(model):
    """Resampled images overshoot [0, 1] a little: accepted. No model: a clear error."""
    image = torch.rand(3, 32, 64) * 1.04 - 0.02
    assert predict(model, image, image).shape == (32, 64)
    with pytest.raises(ValueError, match="model must be a DCVSMNet"):
        predict(None, image, image)


@pytest.mark.parametrize("text, match", [
    ("gpu", "--device must be cpu or cuda \\(or cuda:N\\), got 'gpu'"),
    ("cuda:2", "--device cuda:2: this machine has 2 CUDA GPU\\(s\\), cuda:0 to cuda:1"),
])
def test_parse_device_names_what_is_wrong(monkeypatch, text, match):
    from dcvsmnet.inference import parse_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # as on a machine with two GPUs
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ValueError, match=match):
        parse_device(text)
    assert parse_device("cuda:1") == torch.device("cuda", 1)
