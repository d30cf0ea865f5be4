"""keep / trim / split / drop, with a reason and the kept segments, from an episode's measurements.

Pure: :func:`decide_episode` takes the per-frame measurements of pass 1 (:mod:`pipeline.quality.metrics`),
the episode's actions/states, the dataset-wide context (robust statistics, median blur, duplicates) and
the thresholds, and returns the quality row and the segments, in three steps:

1. :func:`pipeline.quality.facts.episode_facts`: the episode's metrics and per-frame masks;
2. the drop rules (:data:`pipeline.quality.rules.DROP_RULES`, in order): every rule that holds drops
   the episode and adds its reason (``undecodable``, ``nonfinite_lowdim``, ``out_of_range_lowdim``,
   ``missing_language``, ``too_short``, ``too_few_transitions`` (fewer than ``min_transitions`` frame
   pairs t, t + K at the dataset's stride K), ``too_long``, ``low_resolution``, ``bad_aspect``,
   ``duplicate``, ``dark``, ``overexposed``, ``blur``, ``low_contrast``, ``shake``, ``static``);
3. otherwise the frame rules (:data:`pipeline.quality.rules.FRAME_RULES`) remove frames (static runs,
   dark and over-exposed frames, frames missing from the video); what remains is cut at scene cuts
   (``split_at_cuts``) and pieces shorter than the minimum segment length (and than K +
   ``min_transitions`` steps) are discarded. One segment covering the episode: ``keep`` (reason '').
   Cuts used: ``split``. Frames removed otherwise: ``trim``. ``reason`` lists what removed frames
   (``scene_cut``, ``static``, ``dark``, ``overexposed``, ``missing_frames``, ``short_piece``). Nothing
   left (or less than ``min_kept_fraction``): ``drop`` with those reasons.

Segments are ``[start_step, end_step)`` in episode steps (step i = frame i).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.quality import metrics as M
from pipeline.quality.config import Thresholds
from pipeline.quality.facts import DatasetContext, EpisodeFacts, episode_facts, steps_for
from pipeline.quality.rules import ALL_REASONS, DROP_ORDER, FRAME_RULES, TRIM_ORDER, drop_reasons

__all__ = ["DECIDE_VERSION", "DatasetContext", "Decision", "decide_episode", "ALL_REASONS", "DROP_ORDER", "TRIM_ORDER"]

# bumped when a rule changes what it decides: part of the decide-pass fingerprint
DECIDE_VERSION = "2"

_ROW_METRICS = ("blur", "brightness", "contrast", "shake", "dark_fraction", "overexposed_fraction", "static_fraction")


@dataclass
class Decision:
    row: dict[str, Any]  # schema quality
    segments: list[dict[str, Any]]  # schema segment
    removed: dict[str, int]  # reason -> steps removed


@dataclass
class _Cut:
    """The outcome of trimming and splitting an episode that no drop rule removed."""

    decision: str
    reasons: list[str]
    segments: list[tuple[int, int]]
    removed: dict[str, int]
    kept: int


def _remove_frames(f: EpisodeFacts, th: Thresholds) -> tuple[np.ndarray, dict[str, int]]:
    """Frames the frame rules remove, and the steps each rule removed (a frame counts for the first)."""
    remove = np.zeros(f.num_steps, dtype=bool)
    removed: dict[str, int] = {}
    for rule in FRAME_RULES:
        mask = rule.frames(f, th)
        if mask is None:
            continue
        new = mask & ~remove
        if new.any():
            removed[rule.reason] = int(new.sum())
        remove |= mask
    return remove, removed


def _split_at_cuts(pieces: list[tuple[int, int]], cuts: list[int]) -> tuple[list[tuple[int, int]], bool]:
    """Each piece cut at the scene cuts inside it; whether any cut was used."""
    out, used = [], False
    cs = sorted(int(c) for c in cuts)
    for a, b in pieces:
        inner = [c for c in cs if a < c < b]
        used |= bool(inner)
        edges = [a, *inner, b]
        out.extend(zip(edges[:-1], edges[1:]))
    return out, used


def _cut(f: EpisodeFacts, th: Thresholds, stride: int) -> _Cut:
    """Trim, split, keep or (nothing left) drop an episode that no drop rule removed."""
    n = f.num_steps
    remove, removed = _remove_frames(f, th)
    pieces = M.runs(~remove)
    used_cut = False
    if th.split_at_cuts and f.cuts:
        pieces, used_cut = _split_at_cuts(pieces, f.cuts)
    min_len = steps_for(th.min_segment_s, f.rate, th.min_segment_steps)
    if th.min_transitions is not None:  # a piece without a transition labels nothing
        min_len = max(min_len, stride + th.min_transitions)
    segments = [(a, b) for a, b in pieces if b - a >= min_len]
    short = sum(b - a for a, b in pieces if b - a < min_len)
    if short:
        removed["short_piece"] = int(short)
    reasons = ["scene_cut"] if used_cut else []
    reasons += [r for r in TRIM_ORDER if r in removed and r not in reasons]
    kept = sum(b - a for a, b in segments)
    if not segments or (n and kept / n < th.min_kept_fraction):
        return _Cut("drop", reasons or ["short_piece"], [], removed, kept)
    if segments == [(0, n)]:
        return _Cut("keep", [], segments, removed, kept)
    return _Cut("split" if used_cut else "trim", reasons, segments, removed, kept)


def _row(ep: dict[str, Any], f: EpisodeFacts, decision: str, reasons: list[str]) -> dict[str, Any]:
    """The quality row (schema quality); non-finite metrics become null."""
    row: dict[str, Any] = dict(
        dataset_id=ep["dataset_id"],
        episode_id=ep["episode_id"],
        num_steps=f.num_steps,
        duration_s=f.duration_s,
        width=f.width,
        height=f.height,
        has_language=bool(f.language),
        nonfinite_count=f.nonfinite if (ep.get("has_state") or ep.get("has_action")) else None,
        out_of_range_count=f.out_of_range_count,
        duplicate_of=f.duplicate[0] if f.duplicate else None,
        num_cuts=len(f.cuts) if f.cuts is not None else None,
        decision=decision,
        reason=",".join(reasons),
        metrics_json=json.dumps(_clean(f.extra), sort_keys=True, allow_nan=False),
    )
    for k in _ROW_METRICS:
        v = getattr(f, k)
        row[k] = None if v is not None and not math.isfinite(v) else v
    return row


def decide_episode(
    ep: dict[str, Any],
    scan: dict[str, Any],
    ctx: DatasetContext,
    th: Thresholds,
    actions: np.ndarray | None = None,
    states: np.ndarray | None = None,
) -> Decision:
    """The decision for one episode.

    ``ep``: the episode row (schema episode). ``scan``: the pass-1 record (``num_frames``, ``width``,
    ``height``, ``error``, per-frame arrays named as :data:`metrics.FRAME_FIELDS`, ``cuts``,
    ``nonfinite_count``). ``actions``/``states``: [num_steps, D] arrays or None.
    """
    f = episode_facts(ep, scan, ctx, th, actions=actions, states=states)
    drops = drop_reasons(f, th, ctx)
    if drops:
        cut = _Cut("drop", drops, [], {}, 0)
    else:
        cut = _cut(f, th, ctx.stride)
    f.extra["kept_steps"] = cut.kept
    f.extra["reasons"] = cut.reasons
    if cut.removed:
        f.extra["removed_steps"] = cut.removed
    seg_reason = {"keep": "whole", "trim": "trimmed", "split": "split"}.get(cut.decision, "")
    seg_rows = [
        dict(
            dataset_id=ep["dataset_id"],
            episode_id=ep["episode_id"],
            segment_index=i,
            start_step=int(a),
            end_step=int(b),
            reason=seg_reason,
        )
        for i, (a, b) in enumerate(cut.segments)
    ]
    return Decision(row=_row(ep, f, cut.decision, cut.reasons), segments=seg_rows, removed=cut.removed)


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
