"""IDM inference: the release's windowing rule, output forms, batched labelling."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from villax_models.lam import IdmWindow, assemble_transitions, idm_window_plan
from villax_models.lam.preprocess import preprocess

from .factories import make_video


def test_window_plan_follows_the_release_rule():
    assert idm_window_plan(1, 8) == [] and idm_window_plan(0, 8) == []
    assert idm_window_plan(5, 8) == [IdmWindow(0, 5, 0, 0)]
    assert idm_window_plan(8, 8) == [IdmWindow(0, 8, 0, 0)]
    plan = idm_window_plan(11, 8)
    assert [(w.start, w.stop) for w in plan] == [(0, 8), (1, 9), (2, 10), (3, 11)]
    assert [list(w.transitions) for w in plan] == [list(range(7)), [7], [8], [9]]
    # Transition j >= d_t - 1 sees frames j - d_t + 2 .. j + 1.
    for w in plan[1:]:
        (j,) = w.transitions
        assert (w.start, w.stop - 1) == (j - 8 + 2, j + 1)


def test_idm_long_video_equals_per_window_encoder_passes_bit_exactly(tiny):
    cfg = tiny.config  # d_t = 4
    video = make_video(2, 7, 40, 40, 3)
    out = tiny.idm(video, return_dict=True)
    clips = preprocess(video, cfg.resolution)
    with torch.no_grad():
        first = tiny.encoder(clips[:, 0:4])  # transitions 0, 1, 2
        later = [tiny.encoder(clips[:, s : s + 4])[:, -1:] for s in (1, 2, 3)]  # transitions 3, 4, 5
    expected = torch.cat([first, *later], dim=1)
    assert torch.equal(torch.stack(out["tokens"]), expected)
    assert out["vq_tokens"].shape == (2, 6, 1, cfg.latent_dim)
    assert torch.equal(out["vq_tokens"], tiny.vq(expected)[0])


def test_idm_short_video_single_pass(tiny):
    cfg = tiny.config
    video = make_video(1, 3, 32, 32, 3)
    tokens = tiny.idm(video, return_vq_tokens=False)  # pre-VQ list, one entry per video
    clips = preprocess(video, cfg.resolution)
    with torch.no_grad():
        plain = tiny.encoder(clips)
        # The release pads the image height (not time) by d_t - T rows: reproduced exactly.
        quirk = tiny.encoder(F.pad(clips, (0, 0, 0, cfg.d_t - 3)))
    assert isinstance(tokens, list) and tokens[0].shape == (2, 1, cfg.latent_dim)
    assert torch.equal(tokens[0], quirk[0])
    assert torch.allclose(tokens[0], plain[0], atol=1e-5)
    full = make_video(1, cfg.d_t, 32, 32, 3)
    with torch.no_grad():
        assert torch.equal(tiny.idm(full, return_vq_tokens=False)[0], tiny.encoder(preprocess(full, cfg.resolution))[0])


def test_single_frame_gives_empty_and_dict_form(tiny):
    n, nd = tiny.config.num_learned_tokens, tiny.config.latent_dim
    out = tiny.idm(make_video(1, 32, 32, 3), return_dict=True)  # [T=1, H, W, 3]: a single video
    assert out["vq_tokens"].shape == (1, 0, 1, nd) and out["indices"].shape == (1, 0, n)
    assert tiny.idm(make_video(2, 1, 32, 32, 3)).shape == (2, 0, 1, nd)
    video = make_video(2, 6, 20, 30, 3)
    out = tiny.idm(video, return_dict=True)
    assert out["indices"].shape == (2, 5, n) and out["indices"].dtype == torch.int64
    # indices = the release's flat (video, transition, token) vector reshaped; vq_tokens ~ codebook rows.
    flat = tiny.vq.codes(torch.stack(out["tokens"]))
    assert torch.equal(out["indices"].flatten(), flat)
    with torch.no_grad():  # outputs are inference tensors (like the release's)
        rows = tiny.vq.embedding.weight[out["indices"]].reshape(2, 5, 1, nd)
    assert torch.allclose(out["vq_tokens"], rows, atol=1e-6)
    assert torch.equal(tiny.idm(video), out["vq_tokens"])
    assert torch.equal(tiny.idm(video.permute(0, 1, 4, 2, 3)), out["vq_tokens"])  # channel-first


def test_idm_is_causal_in_the_prefix(tiny):
    video = make_video(1, 4, 32, 32, 3)
    changed = video.clone()
    changed[:, 3] = 255 - changed[:, 3]
    a, b = tiny.idm(video, return_vq_tokens=False)[0], tiny.idm(changed, return_vq_tokens=False)[0]
    assert torch.allclose(a[:2], b[:2], atol=1e-6) and not torch.allclose(a[2], b[2])


def test_batched_windows_equal_idm(tiny):
    video = make_video(2, 9, 32, 32, 3, seed=3)
    ref = tiny.idm(video, return_dict=True)
    fast = tiny.idm_batched(video, batch_size=4, return_dict=True)
    assert torch.allclose(torch.stack(fast["tokens"]), torch.stack(ref["tokens"]), atol=1e-6)
    assert torch.allclose(fast["vq_tokens"], ref["vq_tokens"], atol=1e-6)
    # A labeler batching windows across two segments of different lengths, then reassembling.
    seg_a, seg_b = video[0], make_video(6, 32, 32, 3, seed=4)
    plans = [idm_window_plan(9, 4), idm_window_plan(6, 4)]
    windows = [seg[w.start : w.stop] for seg, plan in zip((seg_a, seg_b), plans) for w in plan]
    out = tiny.idm_windows(torch.stack(windows), batch_size=3)
    assert out["tokens"].shape == (len(windows), 3, 1, tiny.config.latent_dim)
    n_a = len(plans[0])
    got_a = assemble_transitions(plans[0], out["tokens"][:n_a])
    got_b = assemble_transitions(plans[1], out["tokens"][n_a:])
    assert torch.allclose(got_a, ref["tokens"][0], atol=1e-6)
    assert torch.allclose(got_b, tiny.idm(seg_b, return_vq_tokens=False)[0], atol=1e-6)
    codes_a = assemble_transitions(plans[0], out["indices"][:n_a])
    assert torch.equal(codes_a, ref["indices"][0])
