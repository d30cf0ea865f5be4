"""Pre/post-processing numerics: torchvision-exact resize, rounding, normalisation, crops (as released)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from villax_models.lam import LamConfig
from villax_models.lam.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    color_jitter,
    normalize,
    preprocess,
    random_resized_crop,
    random_resized_crop_params,
    resize,
    to_channel_first,
    to_uint8,
)


def _aa_weights(n_in: int, n_out: int) -> np.ndarray:
    """Antialiased bilinear (triangle filter stretched by the scale when shrinking), float64."""
    scale = n_in / n_out
    support = max(scale, 1.0)
    w = np.zeros((n_out, n_in))
    for i in range(n_out):
        center = scale * (i + 0.5)
        lo, hi = max(int(center - support + 0.5), 0), min(int(center + support + 0.5), n_in)
        for j in range(lo, hi):
            w[i, j] = max(0.0, 1.0 - abs((j - center + 0.5) / support))
        w[i] /= w[i].sum()
    return w


def test_resize_is_the_antialiased_bilinear_kernel():
    torch.manual_seed(0)
    for h, w, size in ((37, 53, 16), (10, 7, 16), (64, 64, 24)):
        img = torch.rand(1, 3, h, w, dtype=torch.float64) * 255
        ref = np.einsum("oh,chw,pw->cop", _aa_weights(h, size), img[0].numpy(), _aa_weights(w, size))
        assert np.allclose(resize(img, size)[0].numpy(), ref, atol=1e-9)


def test_uint8_resize_rounds_and_skips_at_resolution():
    img = torch.randint(0, 256, (2, 3, 30, 45), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = resize(img, 16)
    assert out.dtype == torch.uint8 and out.shape == (2, 3, 16, 16)
    flt = F.interpolate(img.float(), size=(16, 16), mode="bilinear", align_corners=False, antialias=True)
    assert torch.equal(out, torch.round(flt).to(torch.uint8))  # rounded (half to even), not truncated
    assert not torch.equal(out, flt.to(torch.uint8))
    same = img[..., :16, :16].clone()
    assert resize(same, 16) is same  # untouched, no interpolation at native resolution


def test_normalisation_order_and_channel_layouts():
    px = torch.tensor([[[[128, 0, 255]]]], dtype=torch.uint8)  # [1, 1, 1, 3] channel-last
    out = preprocess(px, 1)  # already at resolution 1x1
    expected = [
        (np.float32(v) / np.float32(255) - np.float32(m)) / np.float32(s)
        for v, m, s in zip((128, 0, 255), IMAGENET_MEAN, IMAGENET_STD)
    ]
    assert out.shape == (1, 3, 1, 1) and out.dtype == torch.float32
    assert out.flatten().tolist() == [float(e) for e in expected]  # bit-exact float32
    video = torch.randint(0, 256, (2, 3, 20, 24, 3), dtype=torch.uint8)
    a = preprocess(video, 8)
    b = preprocess(video.permute(0, 1, 4, 2, 3), 8)
    assert a.shape == (2, 3, 3, 8, 8) and torch.equal(a, b)
    at_res = torch.randint(0, 256, (2, 8, 8, 3), dtype=torch.uint8)
    assert torch.equal(preprocess(at_res, 8), preprocess(at_res.float(), 8))  # same at native res


def test_to_uint8_truncates():
    pixels = torch.tensor([100.7, 3.2, 250.9])
    normed = ((pixels / 255 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)).view(1, 3, 1, 1)
    assert to_uint8(normed).flatten().tolist() == [100, 3, 250]
    assert to_uint8(torch.full((1, 3, 1, 1), 50.0)).flatten().tolist() == [255, 255, 255]  # clamped


def test_channel_detection_rejects_unknown_layouts():
    assert to_channel_first(torch.zeros(4, 5, 3)).shape == (3, 4, 5)
    try:
        to_channel_first(torch.zeros(4, 5, 6))
    except ValueError as exc:
        assert "[..., H, W, 3]" in str(exc)
    else:
        raise AssertionError("expected ValueError")


def test_random_resized_crop_one_draw_per_clip():
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        top, left, h, w = random_resized_crop_params(40, 60, (0.08, 1.0), (0.75, 4 / 3), g)
        assert 0 <= top and top + h <= 40 and 0 <= left and left + w <= 60 and h > 0 and w > 0
    # Impossible aspect ratio -> centre-crop fallback with the ratio clamped.
    assert random_resized_crop_params(10, 100, (0.99, 1.0), (1.0, 1.0), g) == (0, 45, 10, 10)
    frame = torch.randint(0, 256, (2, 1, 3, 40, 40), dtype=torch.uint8, generator=g)
    clips = frame.expand(2, 4, 3, 40, 40)  # every frame of a clip identical
    out = random_resized_crop(clips, 16, (0.3, 0.6), (0.75, 4 / 3), "clip", g)
    assert out.shape == (2, 4, 3, 16, 16) and out.dtype == torch.uint8
    assert all(torch.equal(out[b, 0], out[b, t]) for b in range(2) for t in range(4))  # same crop in time
    twins = frame[:1].expand(2, 2, 3, 40, 40)  # two identical clips
    batch_level = random_resized_crop(twins, 16, (0.3, 0.6), (0.75, 4 / 3), "batch", g)
    clip_level = random_resized_crop(twins, 16, (0.3, 0.6), (0.75, 4 / 3), "clip", g)
    assert torch.equal(batch_level[0], batch_level[1])  # one crop for the whole batch
    assert not torch.equal(clip_level[0], clip_level[1])  # a fresh crop per clip


def test_color_jitter_is_constant_in_time_and_off_by_default():
    g = torch.Generator().manual_seed(0)
    clip = torch.randint(0, 256, (2, 1, 3, 8, 8), dtype=torch.uint8, generator=g).expand(2, 3, 3, 8, 8)
    out = color_jitter(clip, 0.4, g)
    assert torch.equal(out[:, 0], out[:, 2]) and not torch.equal(out, clip.float())
    assert out.min() >= 0 and out.max() <= 255
    plain = preprocess(clip, 8, augment=True, crop_scale=(1.0, 1.0), crop_ratio=(1.0, 1.0), generator=g)
    assert torch.equal(plain, normalize(clip))  # full-frame crop, no jitter = plain normalisation


def test_hue_jitter_rotates_colour_and_keeps_luma():
    g = torch.Generator().manual_seed(1)
    clip = torch.randint(30, 220, (4, 1, 3, 8, 8), dtype=torch.uint8, generator=g).expand(4, 3, 3, 8, 8)
    out = color_jitter(clip, 0.0, torch.Generator().manual_seed(0), hue=0.25)
    luma = torch.tensor([0.299, 0.587, 0.114]).view(1, 1, 3, 1, 1)
    keep = (out > 0.5) & (out < 254.5)  # where no channel was clamped luma is exact
    keep = keep.all(2, keepdim=True)
    assert torch.allclose(
        ((out * luma).sum(2, keepdim=True))[keep], ((clip.float() * luma).sum(2, keepdim=True))[keep], atol=1e-3
    )
    assert torch.equal(out[:, 0], out[:, 2])  # one draw per clip
    assert (out - clip.float()).abs().mean() > 5  # the colours did move
    same = color_jitter(clip, 0.0, torch.Generator().manual_seed(0), hue=0.0)
    assert torch.allclose(same, clip.float())


def test_paper_presets_use_the_papers_colour_augmentation():
    assert LamConfig.preset("paper").color_jitter > 0 and LamConfig.preset("paper").hue_jitter > 0
    assert LamConfig.preset("tiny").color_jitter == 0  # tests and the synthetic world: colour identifies a robot
    with pytest.raises(ValueError, match="hue_jitter"):
        LamConfig.preset("tiny", hue_jitter=0.7)


def test_half_precision_resize_runs_in_float32_like_torchvision():
    img = torch.rand(1, 3, 20, 20) * 255
    half = resize(img.to(torch.bfloat16), 8)
    assert half.dtype == torch.bfloat16
    assert torch.equal(half, resize(img.to(torch.bfloat16).float(), 8).to(torch.bfloat16))
