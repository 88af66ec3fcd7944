"""The training loss (Eq. 4) and the evaluation metrics, against values worked out by hand."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from dcvsmnet import bad_pixel_rate, d1_error, disparity_loss, end_point_error, valid_mask
from dcvsmnet.losses import quarter_ground_truth


def _smooth_l1(diff):
    d = abs(diff)
    return 0.5 * d * d if d < 1 else d - 0.5


def test_loss_weights_and_valid_pixels():
    gt = torch.zeros(1, 4, 8)
    gt[0, 0, 0], gt[0, 0, 4], gt[0, 1, 1], gt[0, 2, 2] = 10.0, 20.0, 30.0, 200.0  # 200 >= max_disp: invalid
    full = torch.full((1, 4, 8), 5.0)
    full[0, 0, 0], full[0, 0, 4], full[0, 1, 1] = 10.5, 17.0, 30.0  # errors 0.5, 3, 0 on the valid pixels
    quarter = torch.tensor([[[9.0, 22.0]]])  # quarter gt = gt[::4, ::4] = [[10, 20]]: errors 1, 2
    expected = 1.0 * (_smooth_l1(0.5) + _smooth_l1(3) + _smooth_l1(0)) / 3 + 0.3 * (_smooth_l1(1) + _smooth_l1(2)) / 2
    loss = disparity_loss(full, quarter, gt, max_disp=192)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    # an explicit quarter ground truth replaces the subsampled one
    loss = disparity_loss(full, quarter, gt, gt_quarter=torch.tensor([[[9.0, 0.0]]]), max_disp=192)
    assert loss.item() == pytest.approx(1.0 * (0.125 + 2.5 + 0) / 3, rel=1e-6)


def _distributed_share(rank, world, init_file, full, quarter, gt, results):
    """One process of test_distributed_loss: its share of the batch, the loss and the averaged gradient."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        share = slice(rank, rank + 1)
        f, q = full[share].clone().requires_grad_(), quarter[share].clone().requires_grad_()
        loss = disparity_loss(f, q, gt[share], max_disp=192, distributed=True)
        loss.backward()
        reported = loss.detach()
        dist.all_reduce(reported)  # the mean of the processes' losses, as train.py logs it
        results[rank] = ((reported / world).item(), torch.cat([f.grad.flatten(), q.grad.flatten()]))
    finally:
        dist.destroy_process_group()


def test_distributed_loss_is_the_whole_batch_loss(tmp_path):
    """Two processes, one image each with 3 and 1 valid pixels: the mean of their losses and of their
    gradients equals the loss and gradient of the whole batch on one process (a mean of the two images'
    means would weigh the lone pixel 3 times as much)."""
    import torch.multiprocessing as mp

    gt = torch.zeros(2, 4, 8)
    gt[0, 0, 1], gt[0, 1, 2], gt[0, 2, 3], gt[1, 3, 5] = 10.0, 20.0, 30.0, 40.0
    gt[0, 0, 0], gt[1, 0, 4] = 12.0, 50.0  # the quarter ground truth gt[::4, ::4]: one pixel each
    full = gt + torch.tensor([0.5, 3.0]).view(2, 1, 1)
    quarter = gt[..., ::4, ::4] - 2.0
    one_full, one_quarter = full.clone().requires_grad_(), quarter.clone().requires_grad_()
    whole = disparity_loss(one_full, one_quarter, gt, max_disp=192)
    whole.backward()
    context = mp.get_context("spawn")
    with context.Manager() as manager:
        results = manager.dict()
        mp.start_processes(_distributed_share, args=(2, tmp_path / "init", full, quarter, gt, results),
                           nprocs=2, start_method="spawn")
        results = dict(results)
    means = [disparity_loss(full[i:i + 1], quarter[i:i + 1], gt[i:i + 1], max_disp=192).item() for i in (0, 1)]
    assert abs(np.mean(means) - whole.item()) > 0.1  # the case tells the two weighings apart
    for rank in (0, 1):
        loss, grads = results[rank]
        assert loss == pytest.approx(whole.item(), rel=1e-6)
        # DDP averages the parameters' gradients over the processes: each share's output gradient,
        # divided by the process count, must be the whole batch's gradient of those outputs.
        expected = torch.cat([one_full.grad[rank].flatten(), one_quarter.grad[rank].flatten()])
        torch.testing.assert_close(grads / 2, expected, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="initialised torch.distributed"):
        disparity_loss(full, quarter, gt, distributed=True)


def test_loss_without_valid_pixels_is_zero_with_a_graph():
    full = torch.ones(1, 4, 4, requires_grad=True)
    quarter = torch.ones(1, 1, 1, requires_grad=True)
    loss = disparity_loss(full, quarter, torch.zeros(1, 4, 4))
    assert loss.item() == 0.0
    loss.backward()
    assert full.grad is not None and torch.all(full.grad == 0)


def test_loss_without_valid_pixels_stays_zero_beside_a_nan():
    full = torch.ones(1, 4, 4)
    full[0, 1, 2], full[0, 2, 2], full[0, 3, 3] = float("nan"), float("inf"), -float("inf")
    full.requires_grad_()
    loss = disparity_loss(full, torch.ones(1, 1, 1), torch.zeros(1, 4, 4))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(full.grad == 0)


def test_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="quarter"):
        disparity_loss(torch.ones(1, 8, 8), torch.ones(1, 4, 4), torch.ones(1, 8, 8))
    with pytest.raises(ValueError, match="max_disp must be a positive number, got -5"):
        disparity_loss(torch.ones(1, 8, 8), torch.ones(1, 2, 2), torch.ones(1, 8, 8), max_disp=-5)
    with pytest.raises(ValueError, match="gt must be a torch.Tensor .*got ndarray"):
        disparity_loss(torch.ones(1, 8, 8), torch.ones(1, 2, 2), np.ones((1, 8, 8)))


def test_quarter_ground_truth_is_cv2_nearest_resize():
    cv2 = pytest.importorskip("cv2")  # opencv is what the authors' loaders use; not a dependency of ours
    gt = np.random.default_rng(0).uniform(0, 100, (48, 80)).astype(np.float32)
    expected = cv2.resize(gt, (80 // 4, 48 // 4), interpolation=cv2.INTER_NEAREST)  # the authors' loaders
    np.testing.assert_array_equal(quarter_ground_truth(torch.from_numpy(gt)).numpy(), expected)


def test_valid_mask():
    gt = torch.tensor([[0.0, 0.5, 191.9], [192.0, float("inf"), -1.0]])
    assert valid_mask(gt).tolist() == [[False, True, True], [False, False, False]]
    assert valid_mask(gt, max_disp=256).tolist() == [[False, True, True], [True, False, False]]


def test_metrics_by_hand_per_image_then_mean():
    # image 0: errors 0.5, 4 (4 > 3 and 4/10 > 5 %), 1.5 ; image 1: one valid pixel with error 4 on gt 100
    gt = torch.tensor([[[10.0, 10.0, 10.0, 0.0]], [[100.0, 0.0, 0.0, 0.0]]])
    est = torch.tensor([[[10.5, 14.0, 8.5, 50.0]], [[104.0, 7.0, 7.0, 7.0]]])
    mask = valid_mask(gt)
    assert end_point_error(est, gt, mask).item() == pytest.approx(((0.5 + 4 + 1.5) / 3 + 4) / 2)
    assert d1_error(est, gt, mask).item() == pytest.approx((1 / 3 + 0) / 2)  # 4 px on 100 is 4 %: not D1
    assert bad_pixel_rate(est, gt, mask, 1.0).item() == pytest.approx((2 / 3 + 1) / 2)
    assert bad_pixel_rate(est, gt, mask, 2.0).item() == pytest.approx((1 / 3 + 1) / 2)
    assert bad_pixel_rate(est, gt, mask, 3.0).item() == pytest.approx((1 / 3 + 1) / 2)
    assert end_point_error(est[0], gt[0], mask[0]).item() == pytest.approx(2.0)  # [H, W] input
    numpy = [t.numpy() for t in (est, gt, mask)]  # as predict returns for numpy images
    assert end_point_error(*numpy).item() == end_point_error(est, gt, mask).item()
    assert d1_error(numpy[0], numpy[1], valid_mask(numpy[1])).item() == d1_error(est, gt, mask).item()
    read_only_big_endian = np.frombuffer(numpy[0].astype(">f4").tobytes(), ">f4").reshape(numpy[0].shape)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns of a read-only array
        assert bad_pixel_rate(read_only_big_endian, numpy[1], numpy[2], 2.0).item() == pytest.approx((1 / 3 + 1) / 2)


def test_an_error_exactly_on_a_threshold_is_not_counted():
    """D1 is "> 3 px and > 5 %", bad-x is "> x": errors of exactly 3 px, 5 % and x px are right."""
    gt = torch.tensor([[10.0, 10.0, 100.0, 100.0]])
    est = torch.tensor([[13.0, 12.0, 105.0, 105.5]])  # errors 3, 2, 5 (5 % of 100), 5.5 (5.5 %): exact in float32
    mask = valid_mask(gt)
    assert d1_error(est, gt, mask).item() == pytest.approx(1 / 4)
    assert bad_pixel_rate(est, gt, mask, 2.0).item() == pytest.approx(3 / 4)
    assert bad_pixel_rate(est, gt, mask, 3.0).item() == pytest.approx(2 / 4)
    assert bad_pixel_rate(est, gt, mask, 5.5).item() == 0


def test_a_nan_estimate_counts_as_wrong():
    gt = torch.tensor([[[10.0, 10.0, 10.0, 10.0]]])
    est = torch.tensor([[[float("nan"), 10.0, 10.0, 10.0]]])
    assert d1_error(est, gt, valid_mask(gt)).item() == 0.25
    assert bad_pixel_rate(est, gt, valid_mask(gt), 2.0).item() == 0.25
    assert torch.isnan(end_point_error(est, gt, valid_mask(gt)))


def test_metrics_skip_images_without_valid_pixels():
    gt = torch.tensor([[[10.0, 10.0]], [[0.0, 0.0]]])
    est = torch.tensor([[[11.0, 13.0]], [[50.0, 50.0]]])
    assert end_point_error(est, gt, valid_mask(gt)).item() == pytest.approx(2.0)
    assert torch.isnan(end_point_error(est, torch.zeros_like(gt), valid_mask(torch.zeros_like(gt))))


def test_metrics_keep_float64():
    gt = torch.tensor([[[10.0, 30.0, 70.0]]], dtype=torch.float64)
    est = gt + torch.tensor([1e-9, 2e-9, 1 / 3], dtype=torch.float64)
    epe = end_point_error(est, gt, valid_mask(gt))
    assert epe.dtype == torch.float64 and epe.item() == pytest.approx((1e-9 + 2e-9 + 1 / 3) / 3, rel=1e-12)


def test_metrics_reject_bad_arguments():
    with pytest.raises(ValueError, match="share one"):
        end_point_error(torch.ones(1, 4, 4), torch.ones(1, 4, 5), torch.ones(1, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="bool"):
        d1_error(torch.ones(1, 4, 4), torch.ones(1, 4, 4), torch.ones(1, 4, 4))
    with pytest.raises(ValueError, match="gt must be a torch.Tensor or a numpy array, got list"):
        bad_pixel_rate(torch.ones(1, 4), [[1.0] * 4], torch.ones(1, 4, dtype=torch.bool), 2.0)
    for threshold in (float("nan"), -1.0, float("inf"), True, "2"):
        with pytest.raises(ValueError, match="threshold must be a finite number >= 0"):
            bad_pixel_rate(torch.ones(1, 4), torch.ones(1, 4), torch.ones(1, 4, dtype=torch.bool), threshold)


def test_metrics_of_integer_disparities_do_not_wrap_around():
    """An estimate 1 against a ground truth 5 is 4 px off in uint8 too (1 - 5 would wrap to 252)."""
    est, gt = np.array([[1, 9]], np.uint8), np.array([[5, 9]], np.uint8)
    mask = np.ones((1, 2), bool)
    assert end_point_error(est, gt, mask).item() == 2.0
    assert bad_pixel_rate(est, gt, mask, 3).item() == 0.5
    assert d1_error(est.astype(np.int16), gt.astype(np.int16), mask).item() == 0.5
