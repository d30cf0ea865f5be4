"""Quality metrics: pure functions on small frames and arrays.

Everything visual is computed on frames downscaled to a fixed *analysis size* (short side
``Analysis.short_side``, never upscaled; :func:`downscale`), so thresholds mean the same for every
source resolution:

* blur: variance of the Laplacian of the luma (``cv2.Laplacian``, 3x3) - low = blurred;
* exposure: per frame the fraction of luma pixels below ``dark_level`` / above ``bright_level``;
* contrast: per frame the luma standard deviation;
* frame difference: mean absolute luma change to the previous frame (0-255), and the fraction of
  pixels that changed by more than ``change_level`` - both ~0 = frozen;
* global motion: translation between consecutive frames by phase correlation (``cv2.phaseCorrelate``)
  on a smaller copy (short side ``motion_short_side``), in percent of the frame's short side; camera
  *shake* is the high-frequency part of it (motion minus its 5-frame running mean);
* scene cuts: PySceneDetect's AdaptiveDetector (its rule restated over the same frame scores,
  :class:`AdaptiveRule`) or ContentDetector fed the frames we decode anyway (no second decode), at short
  side ``cut_short_side``;
* perceptual hashes: ``imagehash.phash`` (64-bit DCT hash) of a few evenly spaced frames.

Per-frame values are kept as float32 arrays (tens of bytes per frame); decisions are made later from
them (:mod:`pipeline.quality.decide`), so changing a threshold never needs a second decode. The
streaming per-episode scorer that applies these functions to decoded frames is
:mod:`pipeline.quality.scorer`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cache
from typing import Any

import cv2
import numpy as np

# bumped when a metric's definition changes: part of the pass-1 fingerprint
METRICS_VERSION = "1"

FRAME_FIELDS = ("blur", "luma_mean", "luma_std", "dark_px", "bright_px", "diff", "changed_px", "shift_x", "shift_y")


# --- sizes --------------------------------------------------------------------------------------
def analysis_size(height: int, width: int, short_side: int) -> tuple[int, int]:
    """(h, w) with the short side scaled to ``short_side`` (never upscaled), aspect kept, >= 1 px."""
    s = min(height, width)
    if s <= short_side:
        return int(height), int(width)
    f = short_side / s
    return max(1, int(round(height * f))), max(1, int(round(width * f)))


def downscale(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize to ``hw`` = (h, w) fast: exact 2x INTER_AREA halvings (cv2's fast path) while the frame is
    at least twice the target, then one INTER_AREA (exact factor 2) or bilinear step (factor < 2).

    A direct INTER_AREA resize by a non-integer factor is 5-7x slower (480p -> 128 px: ~1 ms vs ~0.15 ms
    here) and would cost more than all metrics together."""
    h, w = hw
    x = frame
    while x.shape[0] >= 2 * h and x.shape[1] >= 2 * w:
        x = cv2.resize(x, (x.shape[1] // 2, x.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if x.shape[0] == h and x.shape[1] == w:
        return x
    return cv2.resize(x, (w, h), interpolation=cv2.INTER_LINEAR)


# --- per-frame functions ------------------------------------------------------------------------
def to_luma(frame_rgb: np.ndarray) -> np.ndarray:
    """uint8 [H, W] BT.601 luma of an RGB uint8 frame."""
    return cv2.cvtColor(np.ascontiguousarray(frame_rgb), cv2.COLOR_RGB2GRAY)


def laplacian_variance(gray: np.ndarray) -> float:
    """Variance of the 3x3 Laplacian: the classic focus measure (Pech-Pacheco et al. 2000)."""
    sd = float(cv2.meanStdDev(cv2.Laplacian(gray, cv2.CV_16S))[1][0, 0])
    return sd * sd


def luma_stats(gray: np.ndarray, dark_level: int, bright_level: int) -> tuple[float, float, float, float]:
    """(mean, std, fraction of pixels < dark_level, fraction > bright_level)."""
    mean, sd = cv2.meanStdDev(gray)
    n = gray.size
    dark = np.count_nonzero(gray < dark_level) / n
    bright = np.count_nonzero(gray > bright_level) / n
    return float(mean[0, 0]), float(sd[0, 0]), float(dark), float(bright)


def frame_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two uint8 luma frames (0-255)."""
    return float(cv2.norm(a, b, cv2.NORM_L1)) / a.size


class MotionEstimator:
    """Global translation between consecutive frames by phase correlation (sub-pixel).

    Frames are reduced with ``cv2.pyrDown`` (anti-aliased halving, much cheaper than an arbitrary
    INTER_AREA resize) until the short side is about ``short_side``."""

    def __init__(self, short_side: int):
        self.short_side = short_side
        self._window = None
        self._levels: int | None = None

    def prepare(self, gray: np.ndarray) -> np.ndarray:
        if self._levels is None:
            s = min(gray.shape[:2])
            self._levels = max(0, int(round(math.log2(s / self.short_side)))) if s > self.short_side else 0
        small = gray
        for _ in range(self._levels):
            small = cv2.pyrDown(small)
        small = small.astype(np.float32)
        if self._window is None:
            self._window = cv2.createHanningWindow((small.shape[1], small.shape[0]), cv2.CV_32F)
        return small

    def shift(self, prev: np.ndarray, cur: np.ndarray) -> tuple[float, float]:
        """(dx, dy) in percent of the short side per frame, between two :meth:`prepare` outputs."""
        (dx, dy), _ = cv2.phaseCorrelate(prev, cur, self._window)
        scale = 100.0 / min(prev.shape)
        return float(dx) * scale, float(dy) * scale


class CutDetector:
    """Scene cuts with PySceneDetect's rules, fed frames one by one (the frames we decode anyway): "adaptive"
    through :class:`AdaptiveRule`, "content" through the library's ContentDetector (RGB-fed, same scores).

    With ``every`` > 1 the detector sees every n-th frame (its cost is mostly per call) at fps / n, and
    each cut it reports is placed on the exact frame by :meth:`cuts`: the frame, among the n it may be,
    with the largest change from its predecessor (``diff``, which the scorer measures on every frame).
    ``cuts()`` are the clip frame indices where a new scene starts (never 0)."""

    def __init__(
        self,
        fps: float,
        kind: str = "adaptive",
        threshold: float = 27.0,
        adaptive_threshold: float = 3.0,
        min_scene_s: float = 0.5,
        short_side: int = 64,
        every: int = 1,
    ):
        # local: PySceneDetect costs 0.3 s to import (measured), and only measuring workers need it
        from scenedetect.common import FrameTimecode
        from scenedetect.detectors import ContentDetector

        self._timecode = FrameTimecode
        self.every = max(1, int(every))
        self.fps = (float(fps) if fps and fps > 0 else 30.0) / self.every
        min_len = max(1, int(round(min_scene_s * self.fps)))
        self._rule: AdaptiveRule | None = None
        if kind == "adaptive":
            self._rule = AdaptiveRule(
                adaptive_threshold=adaptive_threshold, min_content_val=threshold, min_scene_len=min_len
            )
            self.detector = None
        elif kind == "content":
            self.detector = _rgb_detector(ContentDetector)(threshold=threshold, min_scene_len=min_len)
        else:
            raise ValueError(f"unknown cut detector '{kind}'")
        self.short_side = short_side
        self._cuts: list[int] = []  # in detector (sampled) indices
        self._last = -1
        self._size: tuple[int, int] | None = None

    def add(self, index: int, frame_rgb: np.ndarray) -> None:
        if index % self.every:
            return
        if self._size is None:
            self._size = analysis_size(frame_rgb.shape[0], frame_rgb.shape[1], self.short_side)
        h, w = self._size
        small = frame_rgb if frame_rgb.shape[:2] == (h, w) else downscale(frame_rgb, (h, w))
        j = index // self.every
        if self._rule is not None:
            cut = self._rule.add(j, small)
            if cut is not None:
                self._cuts.append(cut)
        else:
            tc = self._timecode(j, fps=self.fps)
            self._cuts.extend(int(c.frame_num) for c in self.detector.process_frame(tc, small))
        self._last = j

    def cuts(self, diff: np.ndarray | None = None) -> list[int]:
        if self._last >= 0 and self.detector is not None:  # the adaptive rule has nothing pending at the end
            last = self._timecode(self._last, fps=self.fps)
            self._cuts.extend(int(c.frame_num) for c in self.detector.post_process(last))
        out = set()
        for j in {c for c in self._cuts if c > 0}:
            hi = j * self.every
            if self.every == 1 or diff is None:
                out.add(hi)
                continue
            cand = np.arange(hi - self.every + 1, hi + 1)
            cand = cand[(cand > 0) & (cand < len(diff))]
            d = np.nan_to_num(np.asarray(diff, np.float64)[cand], nan=-1.0)
            out.add(int(cand[int(np.argmax(d))]) if len(cand) else hi)
        return sorted(out)


def hsv_content_score(hsv: np.ndarray, last: np.ndarray) -> float:
    """PySceneDetect's ContentDetector frame score with its default weights (hue, saturation, luma 1 each,
    edges 0), bit for bit: per HSV channel the mean absolute difference (an exact integer sum over the
    pixel count, as its ``_mean_pixel_distance``), summed in its order and divided by the weights' sum 3.0
    (``c * 1.0`` is ``c`` and adding ``0.0 * 0.0`` changes no non-negative sum)."""
    n = float(hsv.shape[0] * hsv.shape[1])
    dh, ds, dl, _ = cv2.sumElems(cv2.absdiff(hsv, last))
    return (0 + dh / n + ds / n + dl / n + 0.0) / 3.0


class AdaptiveRule:
    """PySceneDetect 0.7's AdaptiveDetector (window_width 2, default weights) restated over plain frame
    numbers: the same frame scores (:func:`hsv_content_score` of RGB frames) and the same decision, step
    by step, without its per-frame timecode objects (~3 us a frame beyond the OpenCV work instead of ~11
    here). ``add`` returns the frame number of a cut, or None. Tested against the library on frames and
    on scripted score sequences (tests/pipeline/quality/test_metrics.py)."""

    def __init__(self, adaptive_threshold: float, min_content_val: float, min_scene_len: int, window_width: int = 2):
        self.adaptive_threshold, self.min_content_val = adaptive_threshold, min_content_val
        self.min_scene_len, self.window_width = int(min_scene_len), window_width
        self._buffer: list[tuple[int, float]] = []
        self._last_cut: int | None = None
        self._last_hsv: np.ndarray | None = None

    def add(self, j: int, frame_rgb: np.ndarray) -> int | None:
        hsv = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2HSV)
        last, self._last_hsv = self._last_hsv, hsv
        return self.add_score(j, 0.0 if last is None else hsv_content_score(hsv, last))

    def add_score(self, j: int, score: float) -> int | None:
        w = self.window_width
        if self._last_cut is None:
            self._last_cut = j
        required = 1 + 2 * w
        self._buffer.append((j, score))
        if len(self._buffer) < required:
            return None
        self._buffer = self._buffer[-required:]
        target, target_score = self._buffer[w]
        average = sum(sc for i, (_f, sc) in enumerate(self._buffer) if i != w) / (2.0 * w)
        ratio = 0.0
        if not abs(average) < 0.00001:
            ratio = min(target_score / average, 255.0)
        elif target_score >= self.min_content_val:
            ratio = 255.0
        met = ratio >= self.adaptive_threshold and target_score >= self.min_content_val
        if met and max(0, target - self._last_cut) >= self.min_scene_len:
            self._last_cut = target
            return target
        return None


@cache
def _rgb_detector(base: type) -> type:
    """``base`` (PySceneDetect's ContentDetector or AdaptiveDetector, which subclasses it) fed RGB frames, with
    its frame score computed in two OpenCV calls instead of a colour swap, an HSV split and three numpy
    passes per channel (its downscale included, 22-27 us instead of 120-135 us a 64x86 frame here).

    The score is the library's, bit for bit: per HSV channel the mean absolute difference to the previous
    frame (an exact integer sum, ``cv2.sumElems`` of ``cv2.absdiff``, over the pixel count, as
    ``_mean_pixel_distance`` computes it), weighted and averaged by the same expression; RGB->HSV of the
    RGB frame is OpenCV's BGR->HSV of the swapped one. Edge scores (``delta_edges`` weight > 0) and a
    stats manager go to the library's own code. Tested against the stock detectors
    (tests/pipeline/quality/test_metrics.py)."""
    from scenedetect.detectors import ContentDetector

    def _calculate_frame_score(self, timecode, frame_img: np.ndarray) -> float:
        if self._weights.delta_edges > 0.0 or self.stats_manager is not None:
            return base._calculate_frame_score(self, timecode, cv2.cvtColor(frame_img, cv2.COLOR_RGB2BGR))
        hsv = cv2.cvtColor(frame_img, cv2.COLOR_RGB2HSV)
        last, self._last_frame = self._last_frame, hsv
        if last is None:
            return 0.0
        n = float(hsv.shape[0] * hsv.shape[1])
        dh, ds, dl, _ = cv2.sumElems(cv2.absdiff(hsv, last))
        components = ContentDetector.Components(delta_hue=dh / n, delta_sat=ds / n, delta_lum=dl / n, delta_edges=0.0)
        return sum(c * w for c, w in zip(components, self._weights, strict=True)) / sum(abs(w) for w in self._weights)

    return type(f"Rgb{base.__name__}", (base,), {"_calculate_frame_score": _calculate_frame_score})


def detect_cuts(frames: Sequence[np.ndarray] | np.ndarray, fps: float, **kwargs: Any) -> list[int]:
    """Cut frame indices of a frame sequence (RGB uint8); see :class:`CutDetector`."""
    det = CutDetector(fps, **kwargs)
    diff = [math.nan]
    for i, f in enumerate(frames):
        det.add(i, f)
        if i:
            diff.append(frame_difference(to_luma(frames[i - 1]), to_luma(f)))
    return det.cuts(np.asarray(diff))


# --- perceptual hashes --------------------------------------------------------------------------
def phash(gray: np.ndarray) -> int:
    """64-bit ``imagehash.phash`` of a luma frame, as a signed int64-compatible Python int.

    The same arithmetic as imagehash 4.3's ``phash`` (hash_size 8, highfreq_factor 4): a 32x32 copy, a
    2-D type-II DCT (``scipy.fftpack.dct`` along rows then columns, float64), the top-left 8x8 block
    compared with its median; bit-identical to ``imagehash.phash(Image.fromarray(small))`` (tested),
    whose PIL round trip (``convert``, a same-size ``resize``: copies) is left out: 27 us instead of
    137 us per hash here."""
    # local: only measuring workers need it. scipy comes with imagehash (a declared dependency), whose
    # phash uses this very function
    import scipy.fftpack

    # phash resizes to 32x32 itself; doing it with cv2 first is faster and gives the same kind of hash
    small = cv2.resize(gray, (32, 32), interpolation=cv2.INTER_AREA)
    dct = scipy.fftpack.dct(scipy.fftpack.dct(small, axis=0), axis=1)[:8, :8]
    bits = dct > np.median(dct)
    v = int.from_bytes(np.packbits(bits.flatten()).tobytes(), "big")
    return v - (1 << 64) if v >= (1 << 63) else v


def hash_positions(num_frames: int, k: int) -> list[int]:
    """``k`` evenly spaced frame indices (all frames if fewer), first and last included."""
    if num_frames <= 0:
        return []
    if num_frames <= k:
        return list(range(num_frames))
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, k)})


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bitwise Hamming distances of int64 hash arrays (broadcasting)."""
    x = np.bitwise_xor(np.asarray(a, np.int64), np.asarray(b, np.int64)).view(np.uint64)
    return np.bitwise_count(x).astype(np.int64)


# --- runs -----------------------------------------------------------------------------------------
def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in a 1-D boolean array."""
    m = np.asarray(mask, dtype=bool)
    if not m.size:
        return []
    d = np.diff(np.concatenate([[0], m.view(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def long_runs(mask: np.ndarray, min_len: int) -> np.ndarray:
    """``mask`` with runs shorter than ``min_len`` cleared."""
    out = np.zeros(len(mask), dtype=bool)
    for a, b in runs(mask):
        if b - a >= min_len:
            out[a:b] = True
    return out


def frozen_frames(
    diff: np.ndarray, max_diff: float, changed: np.ndarray | None = None, max_changed: float | None = None
) -> np.ndarray:
    """Frames that belong to a run of (near-)identical consecutive frames.

    ``diff[t]`` is the mean absolute change from frame t-1 to t, ``changed[t]`` the fraction of pixels
    that changed noticeably (index 0 of both is ignored); frames t-1 and t are "the same" when
    ``diff <= max_diff`` and (if given) ``changed <= max_changed`` - the second test keeps a small moving
    hand in a still scene from counting as frozen. Frame t is frozen when it equals its predecessor or
    its successor, so a block of k identical frames marks exactly those k frames (the frame before the
    block and the one after it differ and stay unmarked)."""
    n = len(diff)
    same = np.zeros(n + 1, dtype=bool)  # same[t] = frame t equals frame t-1 (t >= 1)
    if n > 1:
        same[1:n] = np.nan_to_num(np.asarray(diff[1:], np.float64), nan=np.inf) <= max_diff
        if changed is not None and max_changed is not None:
            same[1:n] &= np.nan_to_num(np.asarray(changed[1:], np.float64), nan=np.inf) <= max_changed
    return same[:n] | same[1 : n + 1]


def high_pass(x: np.ndarray, width: int = 5) -> np.ndarray:
    """``x`` minus its running mean over ``width`` samples (edges padded): the jitter of a signal.

    A mean, not a median: a median filter passes a period-2 oscillation (the typical shake) unchanged."""
    x = np.asarray(x, np.float64)
    if len(x) < 3:
        return np.zeros_like(x)
    half = width // 2
    pad = np.pad(x, half, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, width)
    return x - win.mean(axis=1)


def shake_score(shift_x: np.ndarray, shift_y: np.ndarray) -> float | None:
    """Median magnitude of the high-pass global motion (% of short side per frame); None if unknown."""
    ok = np.isfinite(shift_x) & np.isfinite(shift_y)
    if ok.sum() < 3:
        return None
    jx, jy = high_pass(shift_x[ok]), high_pass(shift_y[ok])
    return float(np.median(np.hypot(jx, jy)))


def global_motion(shift_x: np.ndarray, shift_y: np.ndarray) -> float | None:
    ok = np.isfinite(shift_x) & np.isfinite(shift_y)
    return float(np.median(np.hypot(shift_x[ok], shift_y[ok]))) if ok.any() else None


# --- low-dimensional data -------------------------------------------------------------------------
def nonfinite_count(x: np.ndarray | None) -> int:
    return 0 if x is None or not x.size else int((~np.isfinite(x)).sum())


def robust_stats(samples: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension robust centre and spread of finite sample rows [N, D].

    ``lo``/``hi`` are the 1st/99th percentiles, ``scale`` = max(1.4826 * MAD, (hi - lo) / 4, tiny):
    binary dimensions (a gripper open 90% of the time) get a spread from their range, not MAD = 0.
    ``abs_q90`` (90th percentile of |x|) is the typical magnitude used for "near-zero action"."""
    x = np.asarray(samples, np.float64)
    if x.ndim != 2:
        x = x.reshape(len(x), -1) if x.size else np.zeros((0, 0))
    x = x[np.isfinite(x).all(axis=1)]
    d = x.shape[1]
    if not len(x):
        z = np.zeros(d)
        return dict(
            median=z, lo=z, hi=z, scale=np.ones(d), abs_q90=np.ones(d), varying=np.zeros(d, bool), n=np.array(0)
        )
    med = np.median(x, axis=0)
    mad = np.median(np.abs(x - med), axis=0)
    lo, hi = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
    tiny = 1e-6 * (1.0 + np.abs(med))
    scale = np.maximum.reduce([1.4826 * mad, (hi - lo) / 4.0, tiny])
    absq = np.maximum(np.percentile(np.abs(x), 90, axis=0), tiny)
    varying = (hi - lo > 0) | (mad > 0)
    return dict(median=med, lo=lo, hi=hi, scale=scale, abs_q90=absq, varying=varying, n=np.array(len(x)))


def out_of_range(x: np.ndarray, stats: dict[str, np.ndarray], k: float) -> np.ndarray:
    """Boolean [T, D]: finite values outside [lo - k*scale, hi + k*scale] of the dataset statistics."""
    x = np.asarray(x, np.float64)
    lo = stats["lo"] - k * stats["scale"]
    hi = stats["hi"] + k * stats["scale"]
    with np.errstate(invalid="ignore"):
        return np.isfinite(x) & ((x < lo) | (x > hi))


def near_zero_actions(
    actions: np.ndarray, abs_q90: np.ndarray, rel: float, mode: str, gripper_dim: int | None
) -> np.ndarray:
    """Boolean [T]: the step's action is ~0 relative to the dataset's typical magnitude.

    ``zero``: every non-gripper dimension |a| <= rel * typical |a| (delta actions); ``unchanged``: every
    dimension moved by <= rel * typical |a| since the previous step (absolute targets); ``either``:
    one of the two. The gripper must not change in any mode (closing the gripper is not static)."""
    a = np.asarray(actions, np.float64)
    t, d = a.shape
    if t == 0 or d == 0:
        return np.zeros(t, dtype=bool)
    tol = rel * np.asarray(abs_q90, np.float64)
    dims = np.ones(d, dtype=bool)
    g = None
    if gripper_dim is not None and -d <= gripper_dim < d:
        g = gripper_dim % d
        dims[g] = False
    with np.errstate(invalid="ignore"):
        zero = (np.abs(a[:, dims]) <= tol[dims]).all(axis=1) if dims.any() else np.ones(t, dtype=bool)
        delta = np.abs(np.diff(a, axis=0, prepend=a[:1]))
        unchanged = (delta[:, dims] <= tol[dims]).all(axis=1) if dims.any() else np.ones(t, dtype=bool)
        grip_still = delta[:, g] <= max(tol[g], 1e-6) if g is not None else np.ones(t, dtype=bool)
    if mode == "zero":
        base = zero
    elif mode == "unchanged":
        base = unchanged
    else:
        base = zero | unchanged
    return base & grip_still & np.isfinite(a).all(axis=1)
