"""The quality rules: each one a metric, a threshold and a reason.

An episode-level :class:`Rule` looks at one metric of :class:`~pipeline.quality.facts.EpisodeFacts`
and returns its reason when the episode must be dropped, else None (keep) - the shape of a datatrove
filter. A rule whose threshold is ``None`` (disabled in the quality YAML) or whose metric is unknown
for the episode never drops. :data:`DROP_RULES` are checked in this order, which is also the order of
the reasons in the ``reason`` column (all that hold are listed).

A :class:`FrameRule` removes frames instead (static runs, dark and over-exposed frames, frames missing
from the video); :func:`pipeline.quality.decide.decide_episode` cuts what remains into segments.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.quality.config import Thresholds
from pipeline.quality.facts import DatasetContext, EpisodeFacts

# relative blur needs a meaningful dataset median
MIN_EPISODES_FOR_RELATIVE_BLUR = 3

Test = Callable[[EpisodeFacts, Thresholds, DatasetContext], bool]


@dataclass(frozen=True)
class Rule:
    """Drop with ``reason`` when ``test`` holds; ``metric`` and ``thresholds`` say what it reads."""

    reason: str
    metric: str  # an EpisodeFacts field (the quality table's column of the same name)
    thresholds: tuple[str, ...]  # the Thresholds settings it compares with (empty: a fact, no setting)
    test: Test

    def __call__(self, facts: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> str | None:
        return self.reason if self.test(facts, th, ctx) else None


def below(reason: str, metric: str, setting: str) -> Rule:
    """Drop when the metric is below the setting (both known)."""

    def test(f: EpisodeFacts, th: Thresholds, _: DatasetContext) -> bool:
        value, limit = getattr(f, metric), getattr(th, setting)
        return value is not None and limit is not None and value < limit

    return Rule(reason, metric, (setting,), test)


def above(reason: str, metric: str, setting: str) -> Rule:
    """Drop when the metric is above the setting (both known)."""

    def test(f: EpisodeFacts, th: Thresholds, _: DatasetContext) -> bool:
        value, limit = getattr(f, metric), getattr(th, setting)
        return value is not None and limit is not None and value > limit

    return Rule(reason, metric, (setting,), test)


def _undecodable(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    return bool(f.error) or f.decoded == 0


def _missing_language(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    need = th.require_language if th.require_language is not None else ctx.requires_language
    return bool(need) and not f.language


def _low_resolution(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    if not (f.width and f.height):
        return False
    return (th.min_width is not None and f.width < th.min_width) or (
        th.min_height is not None and f.height < th.min_height
    )


def _bad_aspect(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    if not (f.width and f.height):
        return False
    aspect = f.width / f.height
    return (th.aspect_min is not None and aspect < th.aspect_min) or (
        th.aspect_max is not None and aspect > th.aspect_max
    )


def _duplicate(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    return bool(f.duplicate)  # found by the cross-episode pass with duplicate_hamming (pipeline/quality/dedup.py)


def _blur(f: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> bool:
    """Absolute sharpness, or sharpness relative to the dataset's median (given enough episodes)."""
    if not f.decoded or f.blur is None:
        return False
    if th.blur_min is not None and f.blur < th.blur_min:
        return True
    return bool(
        th.blur_rel_min is not None
        and ctx.blur_median
        and ctx.num_episodes >= MIN_EPISODES_FOR_RELATIVE_BLUR
        and f.blur < th.blur_rel_min * ctx.blur_median
    )


# Checked in this order; every rule that holds adds its reason.
DROP_RULES: tuple[Rule, ...] = (
    Rule("undecodable", "decoded", (), _undecodable),
    above("nonfinite_lowdim", "nonfinite", "lowdim_nonfinite_max"),
    above("out_of_range_lowdim", "out_of_range_count", "lowdim_out_of_range_max"),
    Rule("missing_language", "language", ("require_language",), _missing_language),
    below("too_short", "duration_s", "min_duration_s"),
    below("too_few_transitions", "transitions", "min_transitions"),
    above("too_long", "duration_s", "max_duration_s"),
    Rule("low_resolution", "width", ("min_width", "min_height"), _low_resolution),
    Rule("bad_aspect", "width", ("aspect_min", "aspect_max"), _bad_aspect),
    Rule("duplicate", "duplicate", ("duplicate_hamming",), _duplicate),
    above("dark", "dark_fraction", "max_dark_fraction"),
    above("overexposed", "overexposed_fraction", "max_overexposed_fraction"),
    Rule("blur", "blur", ("blur_min", "blur_rel_min"), _blur),
    below("low_contrast", "contrast", "contrast_min"),
    above("shake", "shake", "shake_max"),
    above("static", "static_fraction", "max_static_fraction"),
)


def drop_reasons(facts: EpisodeFacts, th: Thresholds, ctx: DatasetContext) -> list[str]:
    """The reasons of every drop rule that holds, in :data:`DROP_RULES` order ([]: not dropped)."""
    return [r for r in (rule(facts, th, ctx) for rule in DROP_RULES) if r is not None]


@dataclass(frozen=True)
class FrameRule:
    """Remove the frames of ``mask`` (an EpisodeFacts mask, ``missing``: frames not decoded), when
    ``switch`` (a Thresholds flag) is on or there is none."""

    reason: str
    mask: str
    switch: str | None = None

    def frames(self, facts: EpisodeFacts, th: Thresholds) -> np.ndarray | None:
        if self.switch is not None and not getattr(th, self.switch):
            return None
        return ~facts.valid if self.mask == "missing" else getattr(facts, self.mask)


# Applied in this order: a frame is counted under the first rule that removes it.
FRAME_RULES: tuple[FrameRule, ...] = (
    FrameRule("static", "static"),
    FrameRule("dark", "dark", "trim_dark"),
    FrameRule("overexposed", "over", "trim_overexposed"),
    FrameRule("missing_frames", "missing"),
)

DROP_ORDER = tuple(r.reason for r in DROP_RULES)
TRIM_ORDER = ("scene_cut", *(r.reason for r in FRAME_RULES), "short_piece")
ALL_REASONS = DROP_ORDER + tuple(r for r in TRIM_ORDER if r not in DROP_ORDER)
