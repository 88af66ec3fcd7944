"""The procedural stereo generator: geometry against hand-computed and independent references,
photo-consistency of the two views, determinism, plausible statistics, the Dataset, argument errors."""

import dataclasses
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import devices
import dcvsmnet.train  # noqa: F401  (the module, looked up in sys.modules: dcvsmnet.train is also a function)
from dcvsmnet import procedural
from dcvsmnet.procedural import ProceduralStereo, Scene, draw_scenes, generate, render

H, W, MAX_DISP = 64, 128, 48


def _planar_scene(layers, h=H, w=W) -> Scene:
    """A one-sample scene of discs / full-frame planes in flat colours: layers = [(plane (a, b, c),
    centre, radius or None for full frame, grey level)]."""
    k = len(layers)
    colour = torch.zeros(1, k, 3, 6)
    colour[0, :, :, 5] = torch.tensor([[grey] for *_, grey in layers])
    return Scene(height=h, width=w, n_superellipse=0,
                 plane=torch.tensor([[plane for plane, *_ in layers]], dtype=torch.float32),
                 centre=torch.tensor([[centre for _, centre, *_ in layers]], dtype=torch.float32),
                 radius=torch.full((1, k), 1e9), ellipse=torch.zeros(1, k, 5),
                 disc=torch.tensor([[1e9 if r is None else r for _, _, r, _ in layers]], dtype=torch.float32),
                 half_planes=torch.zeros(1, k, 0, 3), tile=torch.zeros(1, k, dtype=torch.long),
                 texture_map=torch.zeros(1, k, 2, 3), colour=colour, photometric=None)


def test_disc_over_wall_matches_hand_computation():
    # A wall at disparity 2 and a disc of radius r at disparity 10: the disc's pixels see it, the rest the
    # wall; the wall is hidden in the right view where x - 2 falls on the disc shifted left by 10, i.e. for
    # (x + 8 - cx)^2 + (y - cy)^2 < r^2, and x < 2 (x < 10 on the disc) leaves the right image.
    cx, cy, r = 60.5, 30.5, 12.2
    out = render(_planar_scene([((2.0, 0.0, 0.0), (W / 2, H / 2), None, 0.2),
                                ((10.0, 0.0, 0.0), (cx, cy), r, 0.9)]), photometric=False, labels=True)
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    on_disc = (x - cx) ** 2 + (y - cy) ** 2 < r ** 2
    for shift in (0, 8, 10):  # no pixel centre on an edge in either view: no rounding ties
        assert np.abs(np.hypot(x + shift - cx, y - cy) - r).min() > 1e-2
    np.testing.assert_array_equal(out["disparity"][0].numpy(), np.where(on_disc, 10.0, 2.0))
    hidden = (x + 8 - cx) ** 2 + (y - cy) ** 2 < r ** 2
    expected = np.where(on_disc, x >= 10, (x >= 2) & ~hidden)
    np.testing.assert_array_equal(out["nonoccluded"][0].numpy(), expected)
    # Colours: flat away from the edges, in both views (the right view's disc is 10 pixels further left).
    far = np.abs(np.hypot(x - cx, y - cy) - r) > 1
    np.testing.assert_allclose(out["left"][0, :, far].numpy(), np.where(on_disc, 0.9, 0.2)[far][None].repeat(3, 0),
                               atol=1e-6)
    right_disc = (x + 10 - cx) ** 2 + (y - cy) ** 2 < r ** 2
    right_far = np.abs(np.hypot(x + 10 - cx, y - cy) - r) > 1
    np.testing.assert_allclose(out["right"][0, 0][right_far].numpy(), np.where(right_disc, 0.9, 0.2)[right_far],
                               atol=1e-6)


def _reference(scene: Scene):
    """The recipe, written out in float64 numpy with a loop over layers: labels and disparities of both
    views and the non-occlusion mask."""
    y, x = np.mgrid[0:scene.height, 0:scene.width].astype(np.float64)
    p = {f.name: getattr(scene, f.name).double().numpy() for f in dataclasses.fields(scene)
         if isinstance(getattr(scene, f.name), torch.Tensor)}

    def inside(b, k, xs):
        dx, dy = xs - p["centre"][b, k, 0], y - p["centre"][b, k, 1]
        if k < scene.n_superellipse:
            ca, sa, cb, sb, n = p["ellipse"][b, k]
            return np.abs(ca * dx + sa * dy) ** n + np.abs(cb * dx + sb * dy) ** n < 1
        mask = np.hypot(dx, dy) < p["disc"][b, k]
        for nx, ny, e in p["half_planes"][b, k]:
            mask &= nx * xs + ny * y < e
        return mask

    results = []
    for b in range(p["plane"].shape[0]):
        left, right = [], []
        for k, (pa, pb, pc) in enumerate(p["plane"][b]):
            left.append(np.where(inside(b, k, x), pa + pb * x + pc * y, -np.inf))
            x_l = (x + pa + pc * y) / (1 - pb)
            right.append(np.where(inside(b, k, x_l), pa + pb * x_l + pc * y, -np.inf))
        label, right_label = np.argmax(left, 0), np.argmax(right, 0)
        disparity = np.max(left, 0)
        x_r = x - disparity
        nearest = np.clip(np.round(x_r), 0, scene.width - 1).astype(int)
        nonoccluded = (x_r >= 0) & (np.take_along_axis(right_label, nearest, 1) == label)
        results.append((label, right_label, disparity, nonoccluded))
    return [np.stack(r) for r in zip(*results)]


def test_random_scenes_match_reference_renderer():
    scene = draw_scenes(list(range(4)), H, W, max_disp=MAX_DISP)
    assert scene.n_superellipse > 0 and scene.half_planes.shape[2] > 0  # every kind of shape is exercised
    out = render(scene, photometric=False, labels=True)
    label, right_label, disparity, nonoccluded = _reference(scene)
    # float32 against float64: a pixel centre within ~1e-5 px of an edge may flip; allow a handful.
    assert (out["label"].numpy() == label).mean() > 0.999
    assert (out["right_label"].numpy() == right_label).mean() > 0.999
    assert (out["nonoccluded"].numpy() == nonoccluded).mean() > 0.999
    same = out["label"].numpy() == label
    np.testing.assert_allclose(out["disparity"].numpy()[same], disparity[same], atol=1e-3)


def test_row_bands_change_nothing(monkeypatch):
    # On the CPU, rows are rendered in bands with only the layers that reach them: the same pixels.
    scene = draw_scenes([11, 12], H, W, max_disp=MAX_DISP)
    whole = render(scene, labels=True)
    monkeypatch.setattr(procedural, "CPU_BAND", 9)
    banded = render(scene, labels=True)
    for name in whole:
        assert torch.equal(whole[name], banded[name]), name


def _warp(right: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """The right image sampled at (x - d, y), linear between its two neighbouring pixels: [B, C, H, W]."""
    x_r = torch.arange(right.shape[-1], dtype=torch.float64) - disparity.double()
    x0 = x_r.floor().clamp(0, right.shape[-1] - 1)
    t = (x_r - x0)[:, None]
    i0 = x0.long()[:, None].expand_as(right)
    i1 = (i0 + 1).clamp(max=right.shape[-1] - 1)
    return (right.double().gather(3, i0) * (1 - t) + right.double().gather(3, i1) * t).float()


def _interior(out) -> torch.Tensor:
    """Non-occluded pixels away from layer edges: their 3 x 3 neighbourhood and those of both right pixels
    the warp reads lie on their own layer, so no antialiasing blend touches them. [B, H, W]."""
    def uniform(label):
        lf = label.float()[:, None]
        same = (F.max_pool2d(lf, 3, 1, 1) == lf) & (-F.max_pool2d(-lf, 3, 1, 1) == lf)
        same[..., [0, -1], :] = same[..., :, [0, -1]] = False  # layers outside the frame blend into the border
        return same[:, 0]

    label, right_label, disparity = out["label"], out["right_label"], out["disparity"]
    x0 = (torch.arange(label.shape[-1]) - disparity).floor().long().clamp(0, label.shape[-1] - 1)
    ok = out["nonoccluded"] & uniform(label)
    right_uniform = uniform(right_label)
    for index in (x0, (x0 + 1).clamp(max=label.shape[-1] - 1)):
        ok &= (right_label.gather(2, index) == label) & right_uniform.gather(2, index)
    return ok


def test_warped_coordinates_are_exact():
    # Shade every layer with its own left coordinates (red = x / W, green = y / H): along a plane, x_l is
    # affine in x_r, so linear interpolation of the right view at x - d gives back x exactly (float32).
    scene = draw_scenes(list(range(8)), H, W, max_disp=MAX_DISP)
    colour = torch.zeros_like(scene.colour)
    colour[:, :, 0, 3] = colour[:, :, 1, 4] = 1.0
    out = render(dataclasses.replace(scene, colour=colour), photometric=False, labels=True)
    ok = _interior(out)
    assert ok.float().mean() > 0.4
    error = (out["left"][:, :2] - _warp(out["right"], out["disparity"])[:, :2]).abs().amax(1)[ok] * W
    assert ((out["left"][:, 0] * W - torch.arange(W))[ok].abs() < 1e-3).all()
    # A very few pixels see a sub-pixel sliver (the cusp of a superellipse with n < 1) that covers no
    # neighbouring pixel centre: antialiasing blends it in, so the test's interior check cannot exclude it.
    assert (error < 1e-3).float().mean() > 0.999, error.max()


def test_warped_right_view_reproduces_left():
    # Without camera differences the views differ only by resampling: the right view samples the bilinear
    # texture at x_l(x_r), the warp then interpolates linearly between two such samples up to 1.4 texels
    # apart (texture scales reach 1.1 texels per pixel, slants 1 / (1 - 0.3)), so fine texture detail
    # leaves errors of a few percent at some pixels. Measured on these scenes: mean 0.003, 99th
    # percentile 0.035, worst 0.25 (of 1); the bounds leave a margin.
    scene = draw_scenes(list(range(100, 108)), H, W, max_disp=MAX_DISP)
    out = render(scene, photometric=False, labels=True)
    ok = _interior(out)
    error = (out["left"] - _warp(out["right"], out["disparity"])).abs().amax(1)[ok]
    assert error.mean() < 0.006 and error.quantile(0.99) < 0.06, (error.mean(), error.quantile(0.99))
    # With the cameras' differences (gain, gamma, blur, noise) the same pixels differ clearly more.
    out = render(scene, photometric=True, labels=True)
    assert (out["left"] - _warp(out["right"], out["disparity"])).abs().amax(1)[ok].mean() > 2 * error.mean()


def test_photometric_changes_only_the_images():
    seeds = [5, 6]
    plain, real = generate(seeds, H, W, max_disp=MAX_DISP, photometric=False), generate(seeds, H, W, max_disp=MAX_DISP)
    assert torch.equal(plain["disparity"], real["disparity"])
    assert torch.equal(plain["nonoccluded"], real["nonoccluded"])
    for view in ("left", "right"):
        difference = (plain[view] - real[view]).abs().mean()
        assert 0.005 < difference < 0.15, difference


def test_deterministic_per_seed():
    first, again = generate([3, 4, 5], H, W, max_disp=MAX_DISP), generate([3, 4, 5], H, W, max_disp=MAX_DISP)
    for name in first:
        assert torch.equal(first[name], again[name]), name
    # A sample depends on its seed only, not on the batch it is rendered in (padding layers cover nothing).
    alone = generate([4], H, W, max_disp=MAX_DISP)
    for name in first:
        if name == "nonoccluded":
            assert torch.equal(first[name][1], alone[name][0])
        else:
            torch.testing.assert_close(first[name][1], alone[name][0], atol=1e-6, rtol=0)
    assert (first["left"][0] - first["left"][1]).abs().mean() > 0.05
    assert (first["disparity"][0] - first["disparity"][1]).abs().mean() > 0.5


def test_outputs_and_statistics_are_plausible():
    seeds = list(range(200, 216))
    out = generate(seeds, H, W, max_disp=MAX_DISP)
    assert out["left"].shape == out["right"].shape == (16, 3, H, W)
    assert out["disparity"].shape == out["nonoccluded"].shape == (16, H, W)
    assert out["left"].dtype == out["disparity"].dtype == torch.float32 and out["nonoccluded"].dtype == torch.bool
    for view in ("left", "right"):
        assert 0 <= out[view].min() and out[view].max() <= 1
        assert out[view].std(dim=(2, 3)).mean() > 0.08  # textured, not flat
    d = out["disparity"]
    assert d.min() >= 0 and d.max() <= MAX_DISP - 1
    # Both small and large disparities are common (half the scenes draw them log-uniformly).
    assert (d < 0.1 * MAX_DISP).float().mean() > 0.15 and (d > 0.4 * MAX_DISP).float().mean() > 0.05
    occluded = 1 - out["nonoccluded"].float().mean((1, 2))
    assert occluded.min() > 0 and occluded.mean() < 0.5
    scene = draw_scenes(seeds, H, W, max_disp=MAX_DISP)
    layers = (scene.centre[..., 0] > -procedural._FAR / 2).sum(1)  # padding layers sit far away
    assert layers.min() >= 5 and layers.max() <= 20 and layers.float().mean() > 8
    # The disparity stays below the width however large max_disp is.
    assert generate([1, 2], 32, 40, max_disp=192)["disparity"].max() <= 39


@pytest.mark.parametrize("device", devices())
def test_device_changes_only_rounding(device):
    cpu, other = generate([7, 8], H, W, max_disp=MAX_DISP), generate([7, 8], H, W, max_disp=MAX_DISP, device=device)
    assert other["left"].device.type == device
    assert (other["disparity"].cpu() - cpu["disparity"]).abs().lt(1e-3).float().mean() > 0.999
    assert (other["nonoccluded"].cpu() == cpu["nonoccluded"]).float().mean() > 0.999
    for view in ("left", "right"):
        assert (other[view].cpu() - cpu[view]).abs().lt(1e-3).float().mean() > 0.995


@pytest.mark.skipif(sys.platform != "linux", reason="fork is the start method this is about")
def test_forked_workers_share_the_texture_bank_built_by_the_dataset(monkeypatch):
    """Workers forked after ProceduralStereo() use its bank: none of them builds one (a build in a worker
    would fail here, since the tile makers raise from the moment the dataset exists)."""
    procedural._texture_atlas.cache_clear()
    dataset = ProceduralStereo(4, 32, 64, seed=5, max_disp=32)

    def no_build(*args):
        raise AssertionError("a worker built its own texture bank")

    monkeypatch.setattr(procedural, "_image_tiles", no_build)
    monkeypatch.setattr(procedural, "_procedural_tiles", no_build)
    loader = torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2, multiprocessing_context="fork")
    batches = list(loader)
    monkeypatch.undo()
    expected = generate([procedural.dataset_seed(5, i) for i in (0, 1)], 32, 64, max_disp=32)
    torch.testing.assert_close(batches[0]["disparity"], expected["disparity"], atol=1e-6, rtol=0)


def test_dataset_with_dataloader_workers():
    dataset = ProceduralStereo(4, 32, 64, seed=3, max_disp=32)
    assert len(dataset) == 4
    batches = list(torch.utils.data.DataLoader(dataset, batch_size=2, num_workers=2))
    assert len(batches) == 2 and batches[1]["left"].shape == (2, 3, 32, 64)
    expected = generate([procedural.dataset_seed(3, i) for i in (2, 3)], 32, 64, max_disp=32)
    for name in expected:
        torch.testing.assert_close(batches[1][name], expected[name], atol=1e-6, rtol=0)
    assert set(dataset[-1]) == {"left", "right", "disparity", "nonoccluded"}
    torch.testing.assert_close(dataset[-1]["disparity"], dataset[3]["disparity"])
    with pytest.raises(IndexError, match="index 4 out of range"):
        dataset[4]


def test_dataset_scenes_are_none_that_training_draws():
    # The shipped weights were trained on procedural scenes of seed 0 (dcvsmnet.train): a ProceduralStereo
    # set must not hand those back as a "held-out" set, and sets of different seeds share no scene.
    train = sys.modules["dcvsmnet.train"]
    first, last = procedural.dataset_seed(0, 0), procedural.dataset_seed(2**28 - 1, 2**32 - 1)
    assert train._training_seed(train.MAX_SEED - 1, 2**40 - 1) < first
    assert last < train._validation_seed(0, 0) and last < 2**63
    assert procedural.dataset_seed(0, 2**32 - 1) < procedural.dataset_seed(1, 0)
    assert len({procedural.dataset_seed(s, i) for s in range(3) for i in range(3)}) == 9


def test_generate_refuses_cuda_without_a_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="device cuda: no CUDA GPU is available"):
        generate([0], 32, 32, device="cuda")


def test_never_loads_the_held_out_motorcycle(monkeypatch):
    import skimage.data
    from skimage.data import _fetchers

    def refuse(*args, **kwargs):
        raise AssertionError("the held-out motorcycle pair was loaded")

    fetch = _fetchers._fetch
    monkeypatch.setattr(skimage.data, "stereo_motorcycle", refuse)
    monkeypatch.setattr(_fetchers, "stereo_motorcycle", refuse)
    monkeypatch.setattr(_fetchers, "_fetch",
                        lambda name, *a, **k: refuse() if "motorcycle" in name else fetch(name, *a, **k))
    tiles = procedural._image_tiles()  # what the texture bank loads
    assert tiles.shape == (len(procedural.IMAGE_TEXTURES), 3, procedural.TEXTURE_SIZE, procedural.TEXTURE_SIZE)
    assert not any("motorcycle" in name for name in procedural.IMAGE_TEXTURES)


@pytest.mark.parametrize("kwargs, message", [
    (dict(seeds=[]), "seeds must not be empty"),
    (dict(seeds=[-1]), r"seeds must be ints in \[0, 2\*\*63\)"),
    (dict(seeds=[1.5]), "seeds must be ints"),
    (dict(seeds=[True]), "seeds must be ints"),
    (dict(seeds="12"), "seeds must be a sequence of ints"),
    (dict(seeds=5), "seeds must be a sequence of ints"),
    (dict(height=31), "height must be an int >= 32, got 31"),
    (dict(width=64.0), "width must be an int >= 32, got 64.0"),
    (dict(max_disp=0), "max_disp must be an int >= 1, got 0"),
    (dict(device="gpu0"), "device must be cpu or cuda \\(or cuda:N\\), got 'gpu0'"),
    (dict(device="meta"), "device must be cpu or cuda \\(or cuda:N\\), got 'meta'"),
    (dict(photometric=1), "photometric must be a bool, got 1"),
])
def test_generate_argument_errors(kwargs, message):
    args = dict(seeds=[0], height=32, width=32) | kwargs
    with pytest.raises(ValueError, match=message):
        generate(args.pop("seeds"), args.pop("height"), args.pop("width"), **args)


@pytest.mark.parametrize("args, kwargs, message", [
    ((0, 32, 32), {}, "length must be an int >= 1, got 0"),
    ((4, 16, 32), {}, "height must be an int >= 32, got 16"),
    ((4, 32, "64"), {}, "width must be an int >= 32, got '64'"),
    ((4, 32, 32), dict(seed=-2), "seed must be an int >= 0, got -2"),
    ((4, 32, 32), dict(max_disp=1.5), "max_disp must be an int >= 1, got 1.5"),
    ((4, 32, 32), dict(seed=2**28), r"seed must be < 2\*\*28, got 268435456"),
    ((2**32 + 1, 32, 32), {}, r"length must be <= 2\*\*32, got 4294967297"),
])
def test_dataset_argument_errors(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        ProceduralStereo(*args, **kwargs)


def test_whole_batch_rendering_changes_nothing(monkeypatch):
    # On a GPU the whole batch is rendered at once, each sample with the others' layers as padding: the
    # same pixels as one sample at a time (checked here on the CPU, with the GPU's split).
    # 160 rows: the CPU reference renders them in three bands of CPU_BAND rows.
    scene = draw_scenes([21, 22, 23], 160, W, max_disp=MAX_DISP)
    one_by_one = render(scene, labels=True)
    calls = []

    def whole_batch(device, batch, height):
        calls.append(batch)
        return [slice(0, batch)], height

    monkeypatch.setattr(procedural, "_render_groups", whole_batch)
    together = render(scene, labels=True)
    assert calls == [3] and 160 > 2 * procedural.CPU_BAND
    for name in one_by_one:
        assert torch.equal(one_by_one[name], together[name]), name
