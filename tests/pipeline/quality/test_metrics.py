"""Metric functions on constructed frames and arrays where the right answer is known."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.quality import metrics as M
from pipeline.quality.config import Analysis
from pipeline.quality.scorer import score_frames
from tests.pipeline.quality.helpers import human_pan, texture


def test_analysis_size_keeps_aspect_and_never_upscales():
    assert M.analysis_size(480, 640, 128) == (128, 171)
    assert M.analysis_size(1080, 1920, 128) == (128, 228)
    assert M.analysis_size(64, 80, 128) == (64, 80)


def test_laplacian_variance_drops_when_blurred():
    g = M.to_luma(texture(0, 96, 128))
    sharp = M.laplacian_variance(g)
    blurred = M.laplacian_variance(cv2.GaussianBlur(g, (0, 0), 2.5))
    assert sharp > 10 * blurred > 0


def test_luma_stats_dark_and_bright_fractions():
    g = np.full((10, 10), 128, np.uint8)
    g[:3] = 5  # 30% dark
    g[-2:] = 250  # 20% blown out
    mean, std, dark, bright = M.luma_stats(g, 20, 245)
    assert dark == pytest.approx(0.3) and bright == pytest.approx(0.2)
    assert 0 < std and mean == pytest.approx(g.mean())


def test_frozen_frames_marks_exactly_the_identical_block():
    diff = np.full(20, 5.0)
    diff[0] = np.nan
    diff[8:12] = 0.0  # frames 7..11 identical (diff[t] = change from t-1 to t)
    frozen = M.frozen_frames(diff, 1.0)
    assert np.flatnonzero(frozen).tolist() == [7, 8, 9, 10, 11]
    assert M.runs(frozen) == [(7, 12)]
    changed = np.zeros(20)
    changed[8:10] = 0.05  # frames 7 -> 8 -> 9: a few pixels changed a lot
    assert M.runs(M.frozen_frames(diff, 1.0, changed, 0.01)) == [(9, 12)]
    assert not M.long_runs(frozen, 6).any() and M.long_runs(frozen, 5).sum() == 5


def test_near_zero_actions_modes_and_gripper():
    a = np.zeros((6, 4))
    a[:, 0] = [0.5, 0.5, 0.0, 0.0, 0.4, 0.4]  # delta x
    a[:, 3] = [1, 1, 1, 0, 0, 0]  # gripper closes at step 3
    q90 = np.array([0.5, 0.1, 0.1, 1.0])
    zero = M.near_zero_actions(a, q90, 0.05, "zero", -1)
    assert zero.tolist() == [False, False, True, False, False, False]  # step 3: gripper moved
    unchanged = M.near_zero_actions(a, q90, 0.05, "unchanged", -1)
    assert unchanged.tolist() == [True, True, False, False, False, True]
    # no gripper dimension: step 2 is not ~0 (dim 3 = 1), step 3 is
    assert M.near_zero_actions(a, q90, 0.05, "either", None)[2:4].tolist() == [False, True]


def test_phase_correlation_measures_global_shift():
    tex = M.to_luma(texture(3, 160, 220, octaves=True))
    est = M.MotionEstimator(64)
    a, b = est.prepare(tex[:, 0:200]), est.prepare(tex[:, 10:210])  # content moves 10 px left
    dx, dy = est.shift(a, b)
    assert dx == pytest.approx(-10 * 100 / 160, abs=1.0) and abs(dy) < 1.0


def test_shake_separates_jitter_from_smooth_pan():
    tex = texture(4, 160, 320, octaves=True)
    a = Analysis(detect_cuts=False)
    smooth = score_frames(human_pan(tex, 40), 15, a)
    shaky = score_frames(human_pan(tex, 40, jitter=16, seed=1), 15, a)
    s0 = M.shake_score(smooth.frames["shift_x"], smooth.frames["shift_y"])
    s1 = M.shake_score(shaky.frames["shift_x"], shaky.frames["shift_y"])
    assert s0 < 1.0 < 5.0 < s1
    assert M.global_motion(smooth.frames["shift_x"], smooth.frames["shift_y"]) == pytest.approx(2 * 100 / 120, rel=0.3)


def test_scene_cut_detected_at_the_cut_frame():
    frames = np.concatenate(
        [human_pan(texture(5, 160, 320, octaves=True), 20), human_pan(texture(6, 160, 320, octaves=True), 25)]
    )
    assert M.detect_cuts(frames, 15.0) == [20]
    assert M.detect_cuts(frames, 15.0, kind="content") == [20]
    assert M.detect_cuts(frames[:20], 15.0) == []


def test_phash_close_for_noisy_copy_far_for_other_scene():
    a = M.to_luma(texture(7, 96, 128, octaves=True))
    noisy = np.clip(a + np.random.default_rng(0).normal(0, 4, a.shape), 0, 255).astype(np.uint8)
    other = M.to_luma(texture(8, 96, 128, octaves=True))
    ha, hn, ho = M.phash(a), M.phash(noisy), M.phash(other)
    assert M.hamming(np.array([ha]), np.array([hn]))[0] <= 4
    assert M.hamming(np.array([ha]), np.array([ho]))[0] >= 16
    assert M.hash_positions(100, 4) == [0, 33, 66, 99] and M.hash_positions(3, 16) == [0, 1, 2]


def test_robust_stats_out_of_range_spares_binary_dims():
    rng = np.random.default_rng(0)
    x = np.stack([rng.normal(0, 1, 2000), (rng.uniform(size=2000) < 0.1).astype(float)], axis=1)
    st = M.robust_stats(x)
    assert st["scale"][1] > 0.1  # binary gripper: spread from its range, not MAD = 0
    test = np.array([[0.5, 1.0], [0.0, 0.0], [80.0, 1.0]])
    bad = M.out_of_range(test, st, 10.0)
    assert bad.tolist() == [[False, False], [False, False], [True, False]]


def test_scorer_streams_and_reports_native_size():
    frames = human_pan(texture(9, 300, 400, octaves=True), 12, h=240, w=320)
    s = score_frames(frames, 15, Analysis(detect_cuts=True, hash_frames=4))
    assert (s.width, s.height, s.num_frames) == (320, 240, 12)
    assert s.analysis_hw == (128, 171)
    assert len(s.hashes) == 4 and s.hash_positions == [0, 4, 7, 11]
    assert np.isnan(s.frames["diff"][0]) and (s.frames["diff"][1:] > 1).all()
    assert (s.frames["changed_px"][1:] > 0.005).all()  # a slow pan is not frozen
    assert s.cuts == []


@pytest.mark.parametrize("every", [2, 3])
def test_subsampled_cut_detection_places_the_cut_exactly(every):
    for cut in (20, 21, 22):
        frames = np.concatenate(
            [
                human_pan(texture(5, 160, 320, octaves=True), cut),
                human_pan(texture(6, 160, 320, octaves=True), 45 - cut),
            ]
        )
        assert M.detect_cuts(frames, 15.0, every=every, kind="content") == [cut]


def test_phash_is_imagehash_phash_bit_for_bit():
    imagehash = pytest.importorskip("imagehash")
    from PIL import Image

    rng = np.random.default_rng(3)
    for k in range(40):
        g = M.to_luma(texture(20 + k, 96 + k, 128 + 3 * k, octaves=bool(k % 2)))
        if k % 5 == 0:
            g = np.clip(g + rng.normal(0, 30, g.shape), 0, 255).astype(np.uint8)
        h = imagehash.phash(Image.fromarray(cv2.resize(g, (32, 32), interpolation=cv2.INTER_AREA)))
        want = int.from_bytes(np.packbits(h.hash.flatten()).tobytes(), "big")
        assert M.phash(g) == (want - (1 << 64) if want >= (1 << 63) else want)


@pytest.mark.parametrize("kind", ["content", "adaptive"])
def test_rgb_detectors_score_exactly_as_pyscenedetect(kind):
    from scenedetect.common import FrameTimecode
    from scenedetect.detectors import AdaptiveDetector, ContentDetector

    base = ContentDetector if kind == "content" else AdaptiveDetector
    stock, fast = base(min_scene_len=3), M._rgb_detector(base)(min_scene_len=3)
    rng = np.random.default_rng(0)
    frames = np.concatenate(
        [
            human_pan(texture(5, 160, 320, octaves=True), 20, h=64, w=86),
            human_pan(texture(6, 160, 320, octaves=True), 20, h=64, w=86),
            rng.integers(0, 256, (4, 64, 86, 3), dtype=np.uint8),  # noise: large scores
        ]
    )
    cuts = [[], []]
    for i, f in enumerate(frames):
        tc = FrameTimecode(i, fps=15.0)
        cuts[0] += stock.process_frame(tc, cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        cuts[1] += fast.process_frame(tc, f)
        assert fast._frame_score == stock._frame_score  # bit for bit, every frame
    assert cuts[0] == cuts[1] and cuts[0][0].frame_num == 20


def test_adaptive_rule_cuts_exactly_as_pyscenedetect():
    from scenedetect.common import FrameTimecode
    from scenedetect.detectors import AdaptiveDetector

    class Scripted(AdaptiveDetector):  # the library's decision over given frame scores
        def _calculate_frame_score(self, timecode, frame_img):
            return frame_img

    rng = np.random.default_rng(7)
    for trial in range(300):
        at, mcv, min_len = rng.choice([1.5, 3.0, 5.0]), rng.choice([5.0, 15.0, 27.0]), int(rng.integers(1, 12))
        n = int(rng.integers(1, 120))
        scores = rng.choice([0.0, 0.0, 3.0, 8.0, 15.0, 27.0, 60.0], n) if trial % 3 == 0 else rng.gamma(2.0, 6.0, n)
        if trial % 5 == 0:
            scores[rng.integers(0, n, 3)] = 255.0  # spikes, ties with the thresholds
        stock = Scripted(adaptive_threshold=at, min_content_val=mcv, min_scene_len=min_len)
        rule = M.AdaptiveRule(adaptive_threshold=at, min_content_val=mcv, min_scene_len=min_len)
        want = [c.frame_num for j, s in enumerate(scores) for c in stock.process_frame(FrameTimecode(j, fps=15.0), s)]
        want += [c.frame_num for c in stock.post_process(FrameTimecode(n - 1, fps=15.0))]
        got = [c for j, s in enumerate(scores) if (c := rule.add_score(j, float(s))) is not None]
        assert got == want, (trial, at, mcv, min_len)

    # on frames: scores bit for bit, and the same cuts as the stock detector fed BGR frames
    frames = np.concatenate(
        [
            human_pan(texture(5, 160, 320, octaves=True), 20, h=64, w=86),
            human_pan(texture(6, 160, 320, octaves=True), 17, h=64, w=86),
            human_pan(texture(7, 160, 320, octaves=True), 20, h=64, w=86),
        ]
    )
    stock, rule = AdaptiveDetector(min_scene_len=3), M.AdaptiveRule(3.0, 15.0, 3)
    want, got, last = [], [], None
    for j, f in enumerate(frames):
        want += [c.frame_num for c in stock.process_frame(FrameTimecode(j, fps=15.0), f[..., ::-1].copy())]
        hsv = cv2.cvtColor(f, cv2.COLOR_RGB2HSV)
        assert (0.0 if last is None else M.hsv_content_score(hsv, last)) == stock._frame_score  # bit for bit
        last = hsv
        if (c := rule.add(j, f)) is not None:
            got.append(c)
    assert got == want == [20, 37]
