"""Decision rules on constructed measurements (no video): the right decision is known for each."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.quality import metrics as M
from pipeline.quality.config import Thresholds, load_config
from pipeline.quality.decide import DROP_ORDER, DatasetContext, decide_episode
from pipeline.quality.facts import EpisodeFacts
from pipeline.quality.rules import DROP_RULES


def _ep(kind="robot", n=40, language="pick up", hz=10.0):
    return dict(
        dataset_id="d",
        episode_id="e1",
        kind=kind,
        num_steps=n,
        control_hz=hz,
        fps=hz,
        language=language,
        has_state=kind == "robot",
        has_action=kind == "robot",
    )


def _scan(n=40, w=80, h=64, **over):
    frames = dict(
        blur=np.full(n, 300.0),
        luma_mean=np.full(n, 120.0),
        luma_std=np.full(n, 30.0),
        dark_px=np.zeros(n),
        bright_px=np.zeros(n),
        diff=np.r_[np.nan, np.full(n - 1, 6.0)],
        changed_px=np.r_[np.nan, np.full(n - 1, 0.2)],
        shift_x=np.r_[np.nan, np.full(n - 1, 0.5)],
        shift_y=np.r_[np.nan, np.zeros(n - 1)],
    )
    frames.update(over.pop("frames", {}))
    return dict(
        num_frames=n,
        width=w,
        height=h,
        error=None,
        cuts=over.pop("cuts", None),
        nonfinite_count=0,
        frames=frames,
        **over,
    )


def _th(kind="robot", **over):
    t = load_config().resolve("d", kind).thresholds
    return t.model_copy(update=over)


def _ctx(kind="robot", **over):
    acts = np.random.default_rng(0).normal(0, 0.05, (500, 7))
    acts[:, 6] = 1.0
    return DatasetContext(
        kind=kind,
        requires_language=over.pop("requires_language", kind == "robot"),
        blur_median=300.0,
        num_episodes=10,
        action_stats=M.robust_stats(acts),
        **over,
    )


def _actions(n=40):
    a = np.zeros((n, 7))
    a[:, 0] = 0.04 + 0.02 * np.sin(np.arange(n))  # moving, never constant
    a[:, 1] = 0.03 * np.cos(np.arange(n))
    a[:, 6] = 1.0
    return a


def test_clean_episode_is_kept_whole():
    d = decide_episode(_ep(), _scan(), _ctx(), _th(), actions=_actions())
    assert d.row["decision"] == "keep" and d.row["reason"] == ""
    assert [(s["start_step"], s["end_step"], s["reason"]) for s in d.segments] == [(0, 40, "whole")]


def test_static_run_with_zero_action_is_trimmed_exactly():
    scan = _scan()
    scan["frames"]["diff"][16:27] = 0.0  # frames 15..26 identical
    scan["frames"]["changed_px"][16:27] = 0.0
    a = _actions()
    a[15:27, :6] = 0.0
    d = decide_episode(_ep(), scan, _ctx(), _th(), actions=a)
    assert d.row["decision"] == "trim" and d.row["reason"] == "static"
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(0, 15), (27, 40)]
    assert d.row["static_fraction"] == pytest.approx(12 / 40)
    assert d.removed == {"static": 12}


def test_pieces_too_short_for_one_transition_are_discarded():
    scan = _scan()
    scan["frames"]["diff"][9:20] = 0.0  # frames 8..19 identical, actions zero: trimmed, [0, 8) and [20, 40) left
    scan["frames"]["changed_px"][9:20] = 0.0
    a = _actions()
    a[8:20, :6] = 0.0
    d = decide_episode(_ep(), scan, _ctx(), _th(), actions=a)
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(0, 8), (20, 40)]
    d = decide_episode(_ep(), scan, _ctx(stride=10), _th(), actions=a)  # [0, 8) holds no t -> t + 10 pair
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(20, 40)]
    assert d.row["reason"] == "static,short_piece" and d.removed == {"static": 12, "short_piece": 8}
    d = decide_episode(_ep(n=10), _scan(n=10), _ctx(stride=10), _th(), actions=_actions(10))
    assert d.row["decision"] == "drop" and d.row["reason"] == "too_few_transitions"


def test_frozen_frames_with_moving_actions_are_not_static_for_robots():
    scan = _scan()
    scan["frames"]["diff"][16:27] = 0.0
    scan["frames"]["changed_px"][16:27] = 0.0
    d = decide_episode(_ep(), scan, _ctx(), _th(), actions=_actions())
    assert d.row["decision"] == "keep"
    # frames only (no action test): trimmed
    d2 = decide_episode(_ep(), scan, _ctx(), _th(static_require_action=False), actions=_actions())
    assert [(s["start_step"], s["end_step"]) for s in d2.segments] == [(0, 15), (27, 40)]


def test_short_static_run_is_kept():
    scan = _scan()
    scan["frames"]["diff"][16:19] = 0.0  # 4 frames = 0.4 s < static_min_s 0.5
    scan["frames"]["changed_px"][16:19] = 0.0
    a = _actions()
    a[15:19, :6] = 0.0
    assert decide_episode(_ep(), scan, _ctx(), _th(), actions=a).row["decision"] == "keep"


def test_cut_splits_human_clip_and_short_pieces_are_dropped():
    ep = _ep("human", n=60, language="", hz=15.0)
    d = decide_episode(ep, _scan(60, 160, 120, cuts=[30]), _ctx("human"), _th("human"))
    assert d.row["decision"] == "split" and d.row["reason"] == "scene_cut" and d.row["num_cuts"] == 1
    assert [(s["start_step"], s["end_step"], s["reason"]) for s in d.segments] == [(0, 30, "split"), (30, 60, "split")]
    d = decide_episode(ep, _scan(60, 160, 120, cuts=[55]), _ctx("human"), _th("human"))  # 5 frames < 1 s
    assert d.row["decision"] == "split" and d.row["reason"] == "scene_cut,short_piece"
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(0, 55)]


def test_nonfinite_and_out_of_range_lowdim_drop():
    scan = _scan()
    scan["nonfinite_count"] = 3
    d = decide_episode(_ep(), scan, _ctx(), _th(), actions=_actions())
    assert d.row["decision"] == "drop" and d.row["reason"] == "nonfinite_lowdim" and d.segments == []
    a = _actions()
    a[7, 0] = 50.0
    d = decide_episode(_ep(), _scan(), _ctx(), _th(), actions=a)
    assert d.row["reason"] == "out_of_range_lowdim" and d.row["out_of_range_count"] == 1
    assert json.loads(d.row["metrics_json"])["out_of_range"] == {"action": 1, "action_dims": [0]}


def test_language_required_by_registry_or_config():
    assert decide_episode(_ep(language=""), _scan(), _ctx(), _th(), _actions()).row["reason"] == "missing_language"
    d = decide_episode(_ep(language=""), _scan(), _ctx(requires_language=False), _th(), _actions())
    assert d.row["decision"] == "keep"
    d = decide_episode(_ep(language=""), _scan(), _ctx(requires_language=False), _th(require_language=True), _actions())
    assert d.row["reason"] == "missing_language" and d.row["has_language"] is False


def test_blur_absolute_and_relative():
    scan = _scan()
    scan["frames"]["blur"][:] = 10.0
    assert decide_episode(_ep(), scan, _ctx(), _th(), _actions()).row["reason"] == "blur"
    scan["frames"]["blur"][:] = 50.0  # above blur_min 15 but < 0.25 x dataset median 300
    assert decide_episode(_ep(), scan, _ctx(), _th(), _actions()).row["reason"] == "blur"
    assert decide_episode(_ep(), scan, _ctx(), _th(blur_rel_min=None), _actions()).row["decision"] == "keep"


def test_dark_frames_trimmed_mostly_dark_dropped():
    scan = _scan()
    scan["frames"]["dark_px"][:5] = 1.0
    d = decide_episode(_ep(), scan, _ctx(), _th(), _actions())
    assert d.row["decision"] == "trim" and d.row["reason"] == "dark" and d.row["dark_fraction"] == pytest.approx(5 / 40)
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(5, 40)]
    scan["frames"]["dark_px"][:30] = 1.0
    assert decide_episode(_ep(), scan, _ctx(), _th(), _actions()).row["reason"] == "dark"


def test_resolution_aspect_duration_shake_duplicate_undecodable():
    assert decide_episode(_ep(), _scan(w=48, h=32), _ctx(), _th(), _actions()).row["reason"] == "low_resolution"
    assert "bad_aspect" in decide_episode(_ep(), _scan(w=400, h=64), _ctx(), _th(), _actions()).row["reason"]
    assert decide_episode(_ep(n=4), _scan(n=4), _ctx(), _th(), _actions(4)).row["reason"] == "too_short"
    scan = _scan()
    scan["frames"]["shift_x"][1:] = np.where(np.arange(39) % 2, 20.0, -20.0)  # robot shake_max is 12
    assert decide_episode(_ep(), scan, _ctx(), _th(), _actions()).row["reason"] == "shake"
    d = decide_episode(_ep(), _scan(), _ctx(duplicates={"e1": ("e0", 1.5)}), _th(), _actions())
    assert d.row["reason"] == "duplicate" and d.row["duplicate_of"] == "e0"
    bad = dict(num_frames=0, error="undecodable_video: x.mp4: cannot open", frames={})
    d = decide_episode(_ep(), bad, _ctx(), _th(), _actions())
    assert d.row["decision"] == "drop" and d.row["reason"] == "undecodable"
    assert "cannot open" in json.loads(d.row["metrics_json"])["error"]


def test_small_motion_in_a_still_scene_is_not_static():
    ep = _ep("human", n=60, language="", hz=15.0)
    scan = _scan(60, 160, 120)
    scan["frames"]["diff"][1:] = 0.4  # tiny mean change ...
    scan["frames"]["changed_px"][1:] = 0.02  # ... but 2% of the pixels (a hand) change a lot
    assert decide_episode(ep, scan, _ctx("human"), _th("human")).row["decision"] == "keep"
    scan["frames"]["changed_px"][1:] = 0.0
    d = decide_episode(ep, scan, _ctx("human"), _th("human"))
    assert d.row["decision"] == "drop" and d.row["reason"] == "static"


def test_missing_frames_are_trimmed():
    d = decide_episode(_ep(), _scan(n=30), _ctx(), _th(), _actions())  # video holds 30 of 40 steps
    assert d.row["decision"] == "trim" and d.row["reason"] == "missing_frames"
    assert [(s["start_step"], s["end_step"]) for s in d.segments] == [(0, 30)]


def test_rules_name_a_metric_a_threshold_and_a_reason():
    fields = {f.name for f in dataclasses.fields(EpisodeFacts)}
    for rule in DROP_RULES:
        assert rule.metric in fields and all(t in Thresholds.model_fields for t in rule.thresholds), rule
    assert (
        list(DROP_ORDER)
        == [r.reason for r in DROP_RULES]
        == [  # the documented order of the reason column
            "undecodable",
            "nonfinite_lowdim",
            "out_of_range_lowdim",
            "missing_language",
            "too_short",
            "too_few_transitions",
            "too_long",
            "low_resolution",
            "bad_aspect",
            "duplicate",
            "dark",
            "overexposed",
            "blur",
            "low_contrast",
            "shake",
            "static",
        ]
    )
    # every threshold of a rule disabled (None where allowed): that rule never drops
    scan = _scan(w=48, h=32)  # low resolution
    assert decide_episode(_ep(), scan, _ctx(), _th(), _actions()).row["reason"] == "low_resolution"
    d = decide_episode(_ep(), scan, _ctx(), _th(min_width=None, min_height=None), _actions())
    assert d.row["decision"] == "keep"
    # several rules hold: every reason, in rule order
    d = decide_episode(_ep(language=""), _scan(w=48, h=32), _ctx(duplicates={"e1": ("e0", 0.5)}), _th(), _actions())
    assert d.row["reason"] == "missing_language,low_resolution,duplicate"
