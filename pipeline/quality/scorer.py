"""The streaming per-episode scorer: every metric of :mod:`pipeline.quality.metrics` over an episode's
frames in one pass, holding only the previous frame (whatever the episode length).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.quality.metrics import (
    FRAME_FIELDS,
    CutDetector,
    MotionEstimator,
    analysis_size,
    downscale,
    hash_positions,
    laplacian_variance,
    luma_stats,
    phash,
)


@dataclass
class EpisodeScores:
    """What one pass over an episode's frames yields (per-frame arrays, cuts, hashes)."""

    num_frames: int
    width: int
    height: int
    frames: dict[str, np.ndarray]  # FRAME_FIELDS -> float32 [num_frames] (NaN = not computed)
    cuts: list[int] | None  # None: cut detection off
    hash_positions: list[int] = field(default_factory=list)
    hashes: list[int] = field(default_factory=list)
    analysis_hw: tuple[int, int] = (0, 0)


class FrameScorer:
    """Feed frames in order (``add``), then ``finish()``; holds only the previous frame.

    ``expected`` is the number of frames the episode should have (hash positions are spread over it).
    """

    def __init__(self, expected: int, fps: float, analysis):
        self.a = analysis
        self.expected = max(1, int(expected))
        self.n = 0
        self.width = self.height = 0
        self._hw: tuple[int, int] | None = None
        self._vals = {k: [] for k in FRAME_FIELDS}
        self._prev_gray = None
        self._prev_small = None
        self._motion = MotionEstimator(analysis.motion_short_side)
        self._cut = (
            CutDetector(
                fps,
                analysis.cut_detector,
                analysis.cut_threshold,
                analysis.cut_adaptive_threshold,
                analysis.cut_min_scene_s,
                analysis.cut_short_side,
                analysis.cut_every,
            )
            if analysis.detect_cuts
            else None
        )
        self._hash_at = set(hash_positions(self.expected, analysis.hash_frames))
        self._hash_pos: list[int] = []
        self._hashes: list[int] = []

    def set_native_size(self, height: int, width: int) -> None:
        """Declare the video's native size (when frames are downscaled before :meth:`add`)."""
        self.height, self.width = int(height), int(width)
        self._hw = analysis_size(self.height, self.width, self.a.short_side)
        self._npx = self._hw[0] * self._hw[1]

    @property
    def analysis_hw(self) -> tuple[int, int] | None:
        return self._hw

    def add(self, frame_rgb: np.ndarray) -> None:
        """Score the next frame: native size (downscaled here) or already at :attr:`analysis_hw`."""
        i = self.n
        a = self.a
        if self._hw is None:
            self.set_native_size(frame_rgb.shape[0], frame_rgb.shape[1])
        h, w = self._hw
        if frame_rgb.shape[0] != h or frame_rgb.shape[1] != w:
            frame_rgb = downscale(frame_rgb, (h, w))
        gray = cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2GRAY)
        v = self._vals
        v["blur"].append(laplacian_variance(gray) if i % a.blur_every == 0 else math.nan)
        mean, sd, dark, bright = luma_stats(gray, a.dark_level, a.bright_level)
        v["luma_mean"].append(mean)
        v["luma_std"].append(sd)
        v["dark_px"].append(dark)
        v["bright_px"].append(bright)
        prev = self._prev_gray
        if prev is not None:
            absd = cv2.absdiff(gray, prev)
            v["diff"].append(cv2.mean(absd)[0])
            changed = cv2.threshold(absd, a.change_level, 255, cv2.THRESH_BINARY)[1]
            v["changed_px"].append(cv2.countNonZero(changed) / self._npx)
        else:
            v["diff"].append(math.nan)
            v["changed_px"].append(math.nan)
        k = a.motion_every
        small = self._motion.prepare(gray) if (i % k == 0 or (i + 1) % k == 0) else None
        if small is not None and self._prev_small is not None and i % k == 0:
            dx, dy = self._motion.shift(self._prev_small, small)
        else:
            dx = dy = math.nan
        v["shift_x"].append(dx)
        v["shift_y"].append(dy)
        if self._cut is not None:
            self._cut.add(i, frame_rgb)
        if i in self._hash_at:
            self._hash_pos.append(i)
            self._hashes.append(phash(gray))
        self._prev_gray = gray
        self._prev_small = small
        self.n += 1

    def finish(self) -> EpisodeScores:
        frames = {k: np.asarray(v, np.float32) for k, v in self._vals.items()}
        return EpisodeScores(
            num_frames=self.n,
            width=self.width,
            height=self.height,
            frames=frames,
            cuts=self._cut.cuts(frames["diff"]) if self._cut is not None else None,
            hash_positions=self._hash_pos,
            hashes=self._hashes,
            analysis_hw=self._hw or (0, 0),
        )


def score_frames(frames: Sequence[np.ndarray] | np.ndarray, fps: float, analysis) -> EpisodeScores:
    """Score an in-memory frame sequence (tests, notebooks); the stage streams frames instead."""
    sc = FrameScorer(len(frames), fps, analysis)
    for f in frames:
        sc.add(f)
    return sc.finish()
