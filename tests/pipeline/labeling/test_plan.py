"""Planning and window arithmetic (pure Python, no Ray, no video)."""

from __future__ import annotations

import pytest

from pipeline.labeling.decode import chunk_plan, fast_window_plan, window_plan
from pipeline.labeling.plan import (
    NOT_ELIGIBLE_SHORT,
    LabelSequence,
    decode_jobs,
    first_check_key,
    is_check_sample,
    plan_dataset,
    resolve_phases,
)
from villax_models.idm_windows import idm_window_plan


def _segs(*spans, eid="e0"):
    return [dict(episode_id=eid, segment_index=i, start_step=a, end_step=b) for i, (a, b) in enumerate(spans)]


def test_sequence_rows_are_the_frames_whose_successor_is_in_the_segment():
    s = LabelSequence("e", 0, 10, 21, phase=1, stride=3)
    assert list(s.frames) == [11, 14, 17, 20]
    assert s.transitions == 3  # t = 11, 14, 17 (t + 3 = 20 is the last frame; 20 + 3 = 23 >= 21)
    for phase in range(3):
        rows = [t for t in LabelSequence("e", 0, 10, 21, phase, 3).frames if t + 3 < 21]
        assert len(rows) == LabelSequence("e", 0, 10, 21, phase, 3).transitions
    # all phases together label every frame t with t + K inside the segment
    every = sorted(t for p in range(3) for t in list(LabelSequence("e", 0, 10, 21, p, 3).frames)[:-1])
    assert every == [t for t in range(10, 21) if t + 3 < 21]


def test_phases():
    assert resolve_phases(None, 3) == ([0], [])
    assert resolve_phases("all", 3) == ([0, 1, 2], [])
    assert resolve_phases([2, 0, 5, 2], 3) == ([0, 2], [5])
    with pytest.raises(ValueError):
        resolve_phases([-1], 3)


def test_plan_units_deterministic_and_short_segments_not_eligible():
    eps = [dict(episode_id=f"e{i}", ingest_unit="u0" if i < 3 else "u1") for i in range(5)]
    segs = [s for i in range(5) for s in _segs((0, 20), eid=f"e{i}")]
    segs.append(dict(episode_id="e0", segment_index=1, start_step=30, end_step=32))
    segs.append(dict(episode_id="e1", segment_index=1, start_step=25, end_step=27))  # 2 steps < K=3
    p1 = plan_dataset("d", segs, eps, stride=3, phases=[0, 2], episodes_per_unit=2)
    p2 = plan_dataset("d", list(reversed(segs)), list(reversed(eps)), stride=3, phases=[2, 0], episodes_per_unit=2)
    assert [(u.unit_id, u.fingerprint) for u in p1.units] == [(u.unit_id, u.fingerprint) for u in p2.units]
    assert list(p1.groups) == ["u0#0", "u0#1", "u1#0"]
    assert len(p1.units) == 6 and len({u.unit_id for u in p1.units}) == 6
    # (30, 32) has one frame for phase 0 (30) and none for phase 2 (32 is outside); (25, 27) likewise
    assert p1.not_eligible == {NOT_ELIGIBLE_SHORT: 4}
    assert p1.eligible == 5 * (6 + 5)  # phase 0: 0,3,..,18 -> 6 rows; phase 2: 2,5,..,17 -> 5 rows
    # another fingerprint input (e.g. another checkpoint) changes fingerprints, never unit ids
    p3 = plan_dataset("d", segs, eps, stride=3, phases=[0, 2], episodes_per_unit=2, fingerprint_extra={"x": 1})
    assert [u.unit_id for u in p3.units] == [u.unit_id for u in p1.units]
    assert all(a.fingerprint != b.fingerprint for a, b in zip(p1.units, p3.units, strict=True))


def test_missing_episode_is_planned_for_quarantine():
    p = plan_dataset("d", _segs((0, 10), eid="ghost"), [], stride=1)
    assert p.missing_episodes == ["ghost"] and p.eligible == 9


@pytest.mark.parametrize("d_t", [2, 4, 8])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 9, 17, 30])
def test_window_plans(n, d_t):
    ex = window_plan("exact", n, d_t)  # the labeller's exact mode is the model's (release) rule
    assert [(w.start, w.length, w.keep_from, w.first_transition) for w in ex] == [
        (w.start, w.length, w.keep_from, w.first_transition) for w in idm_window_plan(n, d_t)
    ]
    fa = fast_window_plan(n, d_t)
    for plan in (ex, fa):
        covered = [j for w in plan for j in range(w.first_transition, w.first_transition + w.count)]
        assert covered == list(range(max(0, n - 1)))  # every transition once, in order
        assert all(w.stop <= n and w.start + w.keep_from == w.first_transition for w in plan)
        assert len({w.length for w in plan}) <= 1
    if n > d_t:
        assert len(fa) == -(-(n - 1) // (d_t - 1))  # ceil((n-1)/(d_t-1)) passes
    for plan, max_frames in ((ex, d_t), (ex, 2 * d_t + 1), (fa, d_t + 3)):
        chunks = chunk_plan(plan, max_frames)
        assert [w for _, _, ws in chunks for w in ws] == plan
        assert all(
            hi - lo <= max_frames and lo == ws[0].start and hi == max(w.stop for w in ws) for lo, hi, ws in chunks
        )


def test_check_sample_is_deterministic():
    seqs = [LabelSequence(f"e{i}", 0, 0, 10, 0, 1) for i in range(400)]
    a = [is_check_sample(s, "d", 0.25) for s in seqs]
    assert a == [is_check_sample(s, "d", 0.25) for s in seqs]
    assert 60 < sum(a) < 140
    assert all(is_check_sample(s, "d", 1.0) for s in seqs) and not any(is_check_sample(s, "d", 0.0) for s in seqs)


def test_fast_mode_always_checks_one_sequence_per_dataset():
    eps = [dict(episode_id=f"e{i}", ingest_unit="u") for i in range(6)]
    segs = [s for i in range(6) for s in _segs((0, 30), eid=f"e{i}")]
    plan = plan_dataset("d", segs, eps, stride=2, phases="all", episodes_per_unit=2)
    forced = first_check_key(plan)
    assert len(forced) == 1 and forced == first_check_key(plan_dataset("d", segs, eps, 2, "all", 3))
    jobs = decode_jobs(plan, plan.units, {e["episode_id"]: e for e in eps}, None, 32, forced)
    assert all(j.always_check == forced for j in jobs) and sum(j.eligible for j in jobs) == plan.eligible
