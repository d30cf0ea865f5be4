"""Visual FDM inference as released: patch2image order, truncation, shapes."""

from __future__ import annotations

import torch

from villax_models.lam.preprocess import IMAGENET_MEAN, IMAGENET_STD, patchify, preprocess

from .factories import make_model, make_video


def test_apply_latent_action_patch_order_and_truncation():
    model = make_model(seed=3)
    p, res = model.config.patch_size, model.config.resolution
    y, x, c = torch.meshgrid(torch.arange(p), torch.arange(p), torch.arange(3), indexing="ij")
    pixels = (10.0 * c + (y * p + x) % 50 + 0.6).float()  # [p, p, 3] target, (row, col, channel)
    normed = (pixels / 255 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    with torch.no_grad():
        model.decoder.pred_head.weight.zero_()
        model.decoder.pred_head.bias.copy_(normed.reshape(-1))  # every patch predicts the same
    la = torch.zeros(1, model.config.latent_dim)
    out = model.apply_latent_action(make_video(40, 50, 3), la)
    assert out.shape == (3, res, res) and out.dtype == torch.uint8  # channel-first even for HWC input
    expected = pixels.floor().to(torch.uint8).permute(2, 0, 1).repeat(1, res // p, res // p)
    assert torch.equal(out, expected)


def test_apply_latent_action_shapes_and_consistency_with_fdm():
    model = make_model(seed=4)
    frames = make_video(3, 32, 32, 3)
    la = torch.randn(3, 1, model.config.latent_dim)
    out = model.apply_latent_action(frames, la)
    assert out.shape == (3, 3, 32, 32)
    assert torch.equal(model.apply_latent_action(frames[1], la[1]), out[1])
    assert model.apply_latent_action(frames[:1], la[:1]).shape == (3, 32, 32)  # B = 1 squeezed, as released
    assert model.apply_latent_action(frames[:1], la[:1], squeeze_single=False).shape == (1, 3, 32, 32)
    with torch.no_grad():
        pred = model.decoder.fdm(la, preprocess(frames, 32))
    assert pred.shape == (3, (32 // 8) ** 2, 8 * 8 * 3)
    try:
        model.apply_latent_action(frames, la[:2])
    except ValueError as exc:
        assert "la must hold" in str(exc)
    else:
        raise AssertionError("expected ValueError")


def test_decoder_training_labels_are_next_frames():
    model = make_model(seed=4)
    clips = preprocess(make_video(2, 3, 32, 32, 3), 32)
    la = torch.zeros(4, 1, model.config.latent_dim)
    pred, labels = model.decoder(clips, la)
    assert pred.shape == labels.shape == (4, 16, 192)
    assert torch.equal(labels[1], patchify(clips[0, 2:3], 8)[0])  # sample 0, transition 1 -> frame 2
