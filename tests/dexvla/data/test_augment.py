"""Training-view augmentation: bounded changes, reproducible per seed, only in training samples."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from dexvla.config import AugmentConfig
from dexvla.data.augment import AugmentViews, augment_view, crop_box


def _gradient(size: int = 48) -> torch.Tensor:
    """A smooth uint8 view: red ramps along x, green along y, blue constant (one grey level per pixel step)."""
    ramp = np.arange(size, dtype=np.float64) * (200.0 / (size - 1))
    img = np.zeros((size, size, 3), dtype=np.uint8)
    img[..., 0] = np.round(ramp)[None, :]
    img[..., 1] = np.round(ramp)[:, None]
    img[..., 2] = 90
    return torch.from_numpy(img)


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_the_defaults_change_nothing_and_bad_values_name_the_field():
    assert not AugmentConfig().active
    assert AugmentConfig(crop_scale=[0.9, 1.0]).active and AugmentConfig(hue=0.01).active
    assert AugmentConfig(crop_ratio=[0.9, 1.1]).crops and not AugmentConfig(brightness=0.1).crops
    for kw, field in (({"crop_scale": [0.0, 1.0]}, "augment.crop_scale"), ({"crop_scale": [0.9, 1.2]}, "crop_scale"),
                      ({"crop_scale": [0.9]}, "augment.crop_scale"), ({"crop_ratio": [1.1, 1.2]}, "crop_ratio"),
                      ({"brightness": 1.0}, "augment.brightness"), ({"contrast": -0.1}, "augment.contrast"),
                      ({"saturation": 1.5}, "augment.saturation"), ({"hue": 0.6}, "augment.hue")):
        with pytest.raises(ValueError, match=field):
            AugmentConfig(**kw)


def test_brightness_alone_changes_each_pixel_by_at_most_its_factor():
    view, b = _gradient(), 0.2
    clean, changed = view.float(), 0
    for seed in range(8):
        out = augment_view(view, AugmentConfig(brightness=b), _gen(seed))
        assert out.shape == view.shape and out.dtype == torch.uint8
        diff = (out.float() - clean).abs()
        assert (diff <= clean * b + 1.0).all()  # |f - 1| <= b, plus rounding
        changed += bool(diff.max() > 2)
    assert changed >= 6


def test_a_mild_crop_moves_a_smooth_view_by_a_few_pixels_at_most():
    """A crop of >= 90% of the area and aspect within 5% is a shift + zoom of a few pixels: on a ramp of ~4.3 grey
    levels per pixel, no pixel moves more than the crop's worst-case offset (48 px * (1 - sqrt(0.9 / 1.05)) + 1)."""
    view, size = _gradient(48), 48
    step = 200.0 / (size - 1)
    worst = size * (1 - (0.9 / 1.05) ** 0.5) + 1.5
    cfg = AugmentConfig(crop_scale=[0.9, 1.0], crop_ratio=[0.95, 1.05])
    changed = False
    for seed in range(16):
        out = augment_view(view, cfg, _gen(seed)).float()
        diff = (out - view.float()).abs()
        assert diff[..., :2].max() <= worst * step, seed
        assert diff[..., 2].max() == 0  # the constant channel stays constant
        changed |= bool(diff.max() > 0)
    assert changed


def test_crop_boxes_stay_inside_the_view_with_the_asked_area():
    g = _gen(3)
    for _ in range(200):
        top, left, h, w = crop_box(40, (0.5, 0.9), (0.8, 1.25), g)
        assert 0 <= top and top + h <= 40 and 0 <= left and left + w <= 40
        assert 0.5 * 1600 * 0.85 <= h * w <= 0.9 * 1600 * 1.15


def test_full_jitter_stays_within_a_bound_of_the_clean_view():
    view = _gradient()
    cfg = AugmentConfig(crop_scale=[0.9, 1.0], crop_ratio=[0.95, 1.05], brightness=0.2, contrast=0.2,
                        saturation=0.2, hue=0.02)
    for seed in range(8):
        out = augment_view(view, cfg, _gen(seed)).float()
        mean_diff = (out - view.float()).abs().mean()
        assert 0 < mean_diff < 0.25 * 255, (seed, mean_diff)


def _sample(views: int = 2) -> dict:
    return {"pixels": torch.stack([_gradient()] * views), "actions": torch.zeros(8, 16), "prompt": "pick"}


def test_the_stage_is_deterministic_per_seed_and_draws_each_view_anew():
    cfg = AugmentConfig(crop_scale=[0.8, 1.0], brightness=0.3)
    a, b, c = AugmentViews(cfg, seed=7), AugmentViews(cfg, seed=7), AugmentViews(cfg, seed=8)
    sa = [a(_sample())["pixels"] for _ in range(3)]
    sb = [b(_sample())["pixels"] for _ in range(3)]
    sc = [c(_sample())["pixels"] for _ in range(3)]
    assert all(torch.equal(x, y) for x, y in zip(sa, sb))
    assert not all(torch.equal(x, y) for x, y in zip(sa, sc))
    assert not torch.equal(sa[0], sa[1])  # a new draw per sample
    assert not torch.equal(sa[0][0], sa[0][1])  # and per view
    out = a(_sample())
    assert torch.equal(out["actions"], torch.zeros(8, 16)) and out["prompt"] == "pick"
    # a copy sent to a worker starts its own stream from the seed, not the parent's position in it
    assert torch.equal(pickle.loads(pickle.dumps(a))(_sample())["pixels"], sa[0])


def test_the_stage_needs_the_processors_pixels():
    with pytest.raises(KeyError, match="pixels"):
        AugmentViews(AugmentConfig(hue=0.1))({"images": {}})


def test_saturation_and_hue_keep_grey_pixels_grey_and_turn_colours():
    grey = torch.full((16, 16, 3), 120, dtype=torch.uint8)
    red = torch.zeros((16, 16, 3), dtype=torch.uint8)
    red[..., 0] = 200
    cfg = AugmentConfig(saturation=0.5, hue=0.2)
    for seed in range(4):
        assert (augment_view(grey, cfg, _gen(seed)).int() - 120).abs().max() <= 1
    turned = [augment_view(red, AugmentConfig(hue=0.2), _gen(seed)) for seed in range(4)]
    assert any(int(t[..., 1:].max()) > 20 for t in turned)  # some of the red went to green or blue
