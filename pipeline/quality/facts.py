"""What the rules judge: one episode's metrics, from its pass-1 measurements and the dataset context.

:func:`episode_facts` turns the per-frame arrays of pass 1 (:mod:`pipeline.quality.metrics`), the
episode's states/actions and the :class:`DatasetContext` into :class:`EpisodeFacts`: episode-level
metrics (named as the columns of the quality table: ``blur``, ``contrast``, ``dark_fraction``, ...),
per-frame masks (``valid``, ``dark``, ``over``, ``static``) and the details kept in ``metrics_json``.
Per-frame classification uses the thresholds that define a frame (a dark frame, a frozen run);
whether an episode is dropped is left to :mod:`pipeline.quality.rules`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.quality import metrics as M
from pipeline.quality.config import Thresholds


@dataclass
class DatasetContext:
    """Dataset-wide facts computed after pass 1 (small)."""

    kind: str
    requires_language: bool
    stride: int = 1  # the registry's latent-action frame stride K
    blur_median: float | None = None
    num_episodes: int = 0
    state_stats: dict[str, np.ndarray] | None = None
    action_stats: dict[str, np.ndarray] | None = None
    duplicates: dict[str, tuple[str, float]] = field(default_factory=dict)  # episode -> (kept twin, distance)


@dataclass
class EpisodeFacts:
    """One episode's metrics and per-frame masks (see the module docstring)."""

    num_steps: int
    transitions: int  # (t, t + K) frame pairs the episode holds at the dataset's stride
    rate: float
    duration_s: float | None
    width: int | None
    height: int | None
    decoded: int  # frames decoded
    error: str | None  # why decoding stopped, if it did
    language: str
    nonfinite: int  # NaN/Inf state/action values
    out_of_range_count: int | None  # None: not checked
    duplicate: tuple[str, float] | None
    blur: float | None
    brightness: float | None
    contrast: float | None
    dark_fraction: float | None
    overexposed_fraction: float | None
    shake: float | None
    static_fraction: float | None
    cuts: list[int] | None
    valid: np.ndarray  # bool [n]: frame decoded
    dark: np.ndarray
    over: np.ndarray
    static: np.ndarray  # in a static run long enough to trim
    extra: dict[str, Any]  # details for metrics_json


def median(x: np.ndarray) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else None


def episode_rate(ep: dict[str, Any]) -> float:
    """Steps per second: the video frame rate for human clips, the control rate for robot episodes."""
    r = ep.get("fps") if ep.get("kind") == "human" else ep.get("control_hz")
    r = r or ep.get("control_hz") or ep.get("fps") or 1.0
    return float(r)


def steps_for(seconds: float, rate: float, floor: int) -> int:
    return max(int(floor), int(math.ceil(seconds * rate - 1e-9)))


def _fix_len(x: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if len(x) >= n:
        return x[:n]
    return np.concatenate([x, np.full(n - len(x), np.nan)])


def _frames(scan: dict[str, Any], n: int) -> dict[str, np.ndarray]:
    """Every per-frame array at the episode's length (NaN where not measured)."""
    have = scan.get("frames", {})
    return {k: _fix_len(have[k], n) if k in have else np.full(n, np.nan) for k in M.FRAME_FIELDS}


def _out_of_range(
    th: Thresholds, ctx: DatasetContext, states: np.ndarray | None, actions: np.ndarray | None, extra: dict[str, Any]
) -> int | None:
    """State/action values outside the dataset's robust range (None when the check is off or has no data)."""
    if th.lowdim_range_k is None or (states is None and actions is None):
        return None
    per: dict[str, Any] = {}
    for name, x, st in (("state", states, ctx.state_stats), ("action", actions, ctx.action_stats)):
        if x is not None and st is not None and x.size and len(st["lo"]) == x.shape[1]:
            bad = M.out_of_range(x, st, th.lowdim_range_k)
            per[name] = int(bad.sum())
            if per[name]:
                per[f"{name}_dims"] = sorted(set(np.flatnonzero(bad.any(axis=0)).tolist()))[:16]
    if per:
        extra["out_of_range"] = per
    return sum(v for k, v in per.items() if not k.endswith("_dims"))


def _static(
    fr: dict[str, np.ndarray],
    valid: np.ndarray,
    n: int,
    rate: float,
    decoded: int,
    th: Thresholds,
    ctx: DatasetContext,
    actions: np.ndarray | None,
    extra: dict[str, Any],
) -> np.ndarray:
    """Steps in static runs: frames frozen (robot data with actions: and the action ~0) for at least
    ``static_min_s``."""
    frozen = M.frozen_frames(fr["diff"], th.static_diff_max, fr["changed_px"], th.static_changed_max) & valid
    static = frozen
    use_action = (
        ctx.kind == "robot"
        and th.static_require_action
        and actions is not None
        and actions.size
        and ctx.action_stats is not None
        and len(ctx.action_stats["abs_q90"]) == actions.shape[1]
    )
    if use_action:
        still = M.near_zero_actions(
            actions, ctx.action_stats["abs_q90"], th.static_action_rel, th.static_action_mode, th.gripper_dim
        )
        still = np.pad(still[:n], (0, max(0, n - len(still))))
        static = frozen & still
        extra["action_still_fraction"] = round(float(still.mean()), 4) if n else None
    extra["frozen_fraction"] = round(float(frozen.sum() / n), 4) if n and decoded else None
    return M.long_runs(static, steps_for(th.static_min_s, rate, 2))


def _visual(
    fr: dict[str, np.ndarray],
    valid: np.ndarray,
    decoded: int,
    th: Thresholds,
    ctx: DatasetContext,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """Exposure, sharpness, contrast and shake. Blur and contrast are judged on frames that are neither
    dark nor over-exposed (not at all when there are none)."""
    dark = (fr["dark_px"] >= th.dark_pixel_fraction) & valid
    over = (fr["bright_px"] >= th.overexposed_pixel_fraction) & valid
    judge = valid & ~dark & ~over
    blur = median(fr["blur"][judge])
    out = dict(
        dark=dark,
        over=over,
        blur=blur,
        brightness=median(fr["luma_mean"][valid]),
        contrast=median(fr["luma_std"][judge]),
        dark_fraction=float(dark.sum() / max(1, valid.sum())) if decoded else None,
        overexposed_fraction=float(over.sum() / max(1, valid.sum())) if decoded else None,
        shake=M.shake_score(fr["shift_x"][valid], fr["shift_y"][valid]) if decoded else None,
    )
    extra["global_motion"] = M.global_motion(fr["shift_x"][valid], fr["shift_y"][valid]) if decoded else None
    b = fr["blur"][judge]
    b = b[np.isfinite(b)]
    extra["blur_p10"] = float(np.percentile(b, 10)) if b.size else None
    if decoded and blur is not None and ctx.blur_median:
        extra["blur_rel"] = round(blur / ctx.blur_median, 4)
    return out


def episode_facts(
    ep: dict[str, Any],
    scan: dict[str, Any],
    ctx: DatasetContext,
    th: Thresholds,
    actions: np.ndarray | None = None,
    states: np.ndarray | None = None,
) -> EpisodeFacts:
    """The facts of one episode; ``scan`` and ``actions``/``states`` as in
    :func:`pipeline.quality.decide.decide_episode`."""
    n = int(ep["num_steps"])
    rate = episode_rate(ep)
    decoded = int(scan.get("num_frames") or 0)
    extra: dict[str, Any] = {"decoded_frames": decoded}
    if scan.get("error"):
        extra["error"] = scan["error"]
    oor = _out_of_range(th, ctx, states, actions, extra)
    dup = ctx.duplicates.get(ep["episode_id"])
    if dup:
        extra["duplicate_distance"] = round(float(dup[1]), 3)
    fr = _frames(scan, n)
    valid = np.arange(n) < decoded
    vis = _visual(fr, valid, decoded, th, ctx, extra)
    static = _static(fr, valid, n, rate, decoded, th, ctx, actions, extra)
    cuts = scan.get("cuts")
    if cuts:
        extra["cuts"] = [int(c) for c in cuts[:200]]
    return EpisodeFacts(
        num_steps=n,
        transitions=max(0, n - ctx.stride),
        rate=rate,
        duration_s=n / rate if rate else None,
        width=scan.get("width") or None,
        height=scan.get("height") or None,
        decoded=decoded,
        error=scan.get("error") or None,
        language=(ep.get("language") or "").strip(),
        nonfinite=int(scan.get("nonfinite_count") or 0),
        out_of_range_count=oor,
        duplicate=dup,
        blur=vis["blur"],
        brightness=vis["brightness"],
        contrast=vis["contrast"],
        dark_fraction=vis["dark_fraction"],
        overexposed_fraction=vis["overexposed_fraction"],
        shake=vis["shake"],
        static_fraction=float(static.sum() / n) if n and decoded else None,
        cuts=cuts,
        valid=valid,
        dark=vis["dark"],
        over=vis["over"],
        static=static,
        extra=extra,
    )
