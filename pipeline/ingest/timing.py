"""Is a timeline believable? The checks behind ``implausible_rate``, ``rate_mismatch``, ``time_gap``,
``duration_mismatch`` and ``frame_count_mismatch``.

The control rate of an episode becomes its embodiment context (``control_hz``, shard metadata) and sets
the stride of its latent actions, so a rate that a header or a metadata file merely *claims* is checked
against what the data's own clock says before anything is stored. Every source has two accounts of its
rate: a declared one (the registry's ``control_hz``, LeRobot ``meta/info.json`` ``fps``, a video header's
frame rate, a manifest's ``fps``, an MCAP reader's ``control_hz``) and a measured one, 1 / the median step
of its timestamps (robust to jitter and to the odd dropped frame). When they disagree by more than
``timing.tolerance`` we cannot tell which is true, so the episode is quarantined rather than guessed at.

Limits are the dataset's :class:`pipeline.registry.TimingLimits` (registry ``timing:``); every message
names the file and both accounts.
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import BadInput
from pipeline.registry import TimingLimits
from pipeline.video import VideoInfo


def median_step(t: np.ndarray) -> float | None:
    """The median of the positive steps of sorted times ``t`` (seconds); None with fewer than two."""
    d = np.diff(np.asarray(t, np.float64))
    d = d[d > 0]
    return float(np.median(d)) if d.size else None


def measured_rate(t: np.ndarray) -> float | None:
    step = median_step(t)
    return 1.0 / step if step else None


def check_rate(hz: float, what: str, where: str, limits: TimingLimits, key: str = "") -> None:
    """BadInput ``implausible_rate`` when ``hz`` lies outside the dataset's plausible range."""
    if not limits.min_hz <= hz <= limits.max_hz:
        raise BadInput(
            "implausible_rate",
            f"{where}: {what} is {hz:.4g} Hz, outside the plausible {limits.min_hz:g}-{limits.max_hz:g} Hz",
            where,
            key,
        )


def check_agree(
    declared: float, declared_what: str, measured: float, measured_what: str, where: str, limits: TimingLimits, key=""
) -> None:
    """BadInput ``rate_mismatch`` when two accounts of one rate differ by more than the tolerance."""
    if limits.tolerance is not None and abs(measured - declared) > limits.tolerance * declared:
        raise BadInput(
            "rate_mismatch",
            f"{where}: {measured_what} {measured:.4g} Hz, but {declared_what} is {declared:.4g} Hz",
            where,
            key,
        )


def check_gaps(t: np.ndarray, what: str, where: str, limits: TimingLimits, key: str = "") -> None:
    """BadInput ``time_gap`` when one step of sorted times ``t`` is longer than ``max_gap_periods`` median steps.

    Needs four or more times: with only two steps the median cannot tell the usual step from a jump."""
    t = np.asarray(t, np.float64)
    if limits.max_gap_periods is None or len(t) < 4:
        return
    d = np.diff(t)
    step = median_step(t)
    i = int(np.argmax(d))
    if step and d[i] > limits.max_gap_periods * step:
        raise BadInput(
            "time_gap",
            f"{where}: {what} jump by {d[i]:.3f} s after {t[i]:.3f} s (at index {i + 1}): {d[i] / step:.0f} times "
            f"the usual step of {step * 1e3:.1f} ms (timing.max_gap_periods {limits.max_gap_periods:g})",
            where,
            key,
        )


def check_video(
    uri: str,
    info: VideoInfo,
    times: np.ndarray,
    limits: TimingLimits,
    key: str = "",
    frames: tuple[int, int] | None = None,
) -> None:
    """A video's header against its frames: plausible header rate, header frame count and duration equal to
    what the packets hold (``times``: :func:`pipeline.video.frame_times`).

    ``frames`` = [a, b): the frames an episode uses, whose timestamps are checked for jumps and against the
    header's rate here; None when the episode's own timestamps are these frames' times (human clips), which
    :func:`pipeline.ingest.writer.check_timing` checks."""
    check_rate(info.fps, "the header's frame rate", uri, limits, key)
    n = len(times)
    step = median_step(times) or 1.0 / info.fps
    tol = limits.tolerance
    if tol is not None and abs(info.num_frames - n) > max(1.0, tol * n):
        raise BadInput(
            "frame_count_mismatch", f"{uri}: the header declares {info.num_frames} frames, the file holds {n}", uri, key
        )
    span = float(times[-1] - times[0]) + step if n else 0.0
    if tol is not None and info.declared_s > 0 and abs(info.declared_s - span) > max(2 * step, tol * span):
        raise BadInput(
            "duration_mismatch",
            f"{uri}: the header declares {info.declared_s:.3f} s, but its {n} frames span {span:.3f} s",
            uri,
            key,
        )
    if frames is None:
        return
    clip = times[frames[0] : frames[1]]
    check_gaps(clip, "frame timestamps", uri, limits, key)
    rate = measured_rate(clip)
    if rate is not None:
        check_agree(info.fps, "the header's frame rate", rate, "frames are timestamped at", uri, limits, key)
