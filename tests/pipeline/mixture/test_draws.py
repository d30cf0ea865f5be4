"""Draws without I/O: clip tables and episode rows built in memory."""

import numpy as np
import pyarrow as pa
import pytest

from pipeline.mixture.clips import CLIP_SCHEMA, ClipParams, build_clips
from pipeline.mixture.draws import DatasetInputs, apportion, draw, plan_mixture, shard_bounds, split_of
from pipeline.mixture.spec import load_spec, parse_spec
from pipeline.registry import load_registry

REG = load_registry()


def episodes(dataset_id: str, n: int, steps: int = 40) -> pa.Table:
    ids = [f"{dataset_id[:4]}{i:05d}" for i in range(n)]
    return pa.table({"episode_id": ids, "num_steps": [steps] * n, "cameras": [REG.get(dataset_id).cameras[:1]] * n})


def segments(eps: pa.Table) -> pa.Table:
    n = len(eps)
    return pa.table(
        {
            "episode_id": eps["episode_id"],
            "segment_index": pa.array([0] * n, pa.int32()),
            "start_step": pa.array([0] * n, pa.int64()),
            "end_step": eps["num_steps"].cast(pa.int64()),
        }
    )


def inputs(spec, sizes: dict[str, int]) -> dict[str, DatasetInputs]:
    out = {}
    for e in spec.datasets:
        if e.dataset_id not in sizes:
            continue
        eps = episodes(e.dataset_id, sizes[e.dataset_id])
        clips, report = build_clips(
            e.dataset_id,
            segments(eps),
            eps,
            ClipParams(spec.clip_frames, e.stride or REG.get(e.dataset_id).frame_stride, e.hop),
        )
        out[e.dataset_id] = DatasetInputs(eps, clips, report)
    return out


SPEC = """
name: t
seed: 11
clip_frames: 4
weights_sum: 100
total_clips: {total}
split: {{train: 0.9, val: 0.1}}
datasets:
  - {{dataset_id: fractal20220817_data, weight: 50}}
  - {{dataset_id: bridge, weight: 30}}
  - {{dataset_id: ego4d, weight: 20}}
"""


@pytest.mark.parametrize("total", [1000, 20000])
def test_realised_shares_match_weights_within_one_sample(total):
    spec = parse_spec(SPEC.format(total=total), "t.yaml", REG)
    plan = plan_mixture(spec, REG, inputs(spec, {"fractal20220817_data": 300, "bridge": 50, "ego4d": 40}))
    for split in ("train", "val"):
        n = plan.totals[split]
        assert n == (round(total * 0.1) if split == "val" else total - round(total * 0.1))
        dr = draw(plan, split)
        assert len(dr) == n
        counts = np.bincount(dr.dataset, minlength=3)
        for d, c in zip(plan.datasets, counts):
            # tolerance: largest-remainder apportionment is within 1 sample of N x share
            assert abs(c / n - d.entry.weight / 100) <= 1 / n + 1e-12, (split, d.dataset_id, c, n)


def test_split_is_by_episode_and_stable():
    ids = [f"ep{i}" for i in range(5000)]
    val = [e for e in ids if split_of(e, 0, 0.1) == "val"]
    assert 400 < len(val) < 600
    assert val == [e for e in ids if split_of(e, 0, 0.1) == "val"]  # deterministic
    assert val != [e for e in ids if split_of(e, 1, 0.1) == "val"]  # depends on the seed
    spec = parse_spec(SPEC.format(total="auto"), "t.yaml", REG)
    plan = plan_mixture(spec, REG, inputs(spec, {"fractal20220817_data": 200, "bridge": 60, "ego4d": 30}))
    for d in plan.datasets:
        tr, va = (set(d.pools[s]["episode_id"].to_pylist()) for s in ("train", "val"))
        assert tr and va and not tr & va


def test_weight_change_keeps_other_datasets_draw_order_and_auto_total():
    a = parse_spec(SPEC.format(total="auto"), "t.yaml", REG)
    b = parse_spec(
        SPEC.format(total="auto").replace("weight: 50", "weight: 40").replace("weight: 20", "weight: 30"), "t.yaml", REG
    )
    sizes = {"fractal20220817_data": 200, "bridge": 60, "ego4d": 30}
    pa_, pb = plan_mixture(a, REG, inputs(a, sizes)), plan_mixture(b, REG, inputs(b, sizes))
    assert pa_.totals["train"] == sum(d.pool_size("train") for d in pa_.datasets)  # auto: clips available
    da, db = draw(pa_, "train"), draw(pb, "train")
    for i in range(3):
        sa = set(zip(da.row[da.dataset == i], da.rep[da.dataset == i]))
        sb = set(zip(db.row[db.dataset == i], db.rep[db.dataset == i]))
        # each dataset draws from its own generator: a larger draw count extends the smaller one
        assert sa and sb and (sa <= sb or sb <= sa)


def test_upsampling_and_missing_datasets_are_noted():
    spec = parse_spec(SPEC.format(total=2000), "t.yaml", REG)
    plan = plan_mixture(spec, REG, inputs(spec, {"fractal20220817_data": 100, "bridge": 2}))
    bridge = plan.dataset("bridge")
    assert any("repeats" in n for n in bridge.notes)
    dr = draw(plan, "train")
    rows = list(zip(dr.row[dr.dataset == 1], dr.rep[dr.dataset == 1]))
    assert len(rows) == len(set(rows)) == bridge.draws["train"]  # keys stay unique
    ego = plan.dataset("ego4d")
    assert ego.status == "not_ingested" and "not ingested" in ego.notes[0]
    assert any("renormalised" in n for n in plan.notes)
    n = plan.totals["train"]
    assert abs(bridge.draws["train"] / n - 30 / 80) <= 1 / n


def test_apportion_and_shard_bounds():
    assert apportion(10, [1, 1, 1]) == [4, 3, 3]
    assert sum(apportion(997, [0.3, 0.3, 0.4])) == 997
    b = shard_bounds(2501, 1000)
    assert len(b) == 3 and b[0][0] == 0 and b[-1][1] == 2501 and max(e - s for s, e in b) <= 1000


def test_clip_index_offsets_and_short_segments():
    eps = pa.table({"episode_id": ["a", "b", "c"], "num_steps": [30, 5, 20], "cameras": [["x"]] * 3})
    segs = pa.table(
        {
            "episode_id": ["a", "a", "b", "c", "zz"],
            "segment_index": pa.array([0, 1, 0, 0, 0], pa.int32()),
            "start_step": pa.array([0, 20, 0, 3, 0], pa.int64()),
            "end_step": pa.array([15, 30, 5, 99, 10], pa.int64()),
        }
    )
    t, rep = build_clips("d", segs, eps, ClipParams(4, 2))  # span 7, hop 6
    assert t.schema.equals(CLIP_SCHEMA)
    got = list(zip(t["episode_id"].to_pylist(), t["segment_index"].to_pylist(), t["t0"].to_pylist()))
    assert got == [("a", 0, 0), ("a", 0, 6), ("a", 1, 20), ("c", 0, 3), ("c", 0, 9)]
    assert rep["episodes_too_short"] == 1 and rep["too_short_examples"] == ["b"]
    assert rep["segments_unknown_episode"] == 1 and rep["segments_clamped"] == 1
    t2, _ = build_clips("d", segs, eps, ClipParams(4, 2, hop=1))
    assert t2.num_rows == (15 - 7 + 1) + (10 - 7 + 1) + (17 - 7 + 1)


def test_ablation_mix_takes_fractions_of_episodes_and_draws_by_size():
    spec = load_spec("builtin:villax_ablation", REG)
    sizes = {"fractal20220817_data": 2000, "bridge": 1000, "something_something_v2": 300}
    plan = plan_mixture(spec, REG, inputs(spec, sizes))
    frac, bridge, ssv2 = plan.datasets

    def eps(d) -> int:
        return len(set(d.pools["train"]["episode_id"].to_pylist()) | set(d.pools["val"]["episode_id"].to_pylist()))

    assert 160 <= eps(frac) <= 240 and 70 <= eps(bridge) <= 130 and eps(ssv2) == 300  # 10 %, 10 %, all
    n = plan.totals["train"]
    assert n == sum(d.pool_size("train") for d in plan.datasets)
    for d in plan.datasets:  # by_size: every available train clip is drawn once
        assert d.draws["train"] == d.pool_size("train")
        assert abs(plan.realised_share(d) - d.share) < 0.02
