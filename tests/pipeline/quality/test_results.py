"""The readers of the quality stage's outputs see committed units of a completed run, nothing else."""

from __future__ import annotations

import json

import pytest

from pipeline import schema, storage
from pipeline.errors import VillaxError
from pipeline.layout import StoreLayout
from pipeline.quality import datasets, done_record, kept_segments, quality_table, results


def _score(eid: str, decision: str = "keep") -> dict:
    return dict(
        dataset_id="d",
        episode_id=eid,
        num_steps=10,
        decision=decision,
        reason="" if decision == "keep" else "blur",
        has_language=True,
    )


def _seg(eid: str, i: int, a: int, b: int) -> dict:
    return dict(dataset_id="d", episode_id=eid, segment_index=i, start_step=a, end_step=b, reason="whole")


def test_readers_take_committed_units_of_a_completed_run(tmp_path):
    root = str(tmp_path / "root")
    layout = StoreLayout(root)
    results.commit_result(root, "d", "unit-b", [_score("e2"), _score("e3", "drop")], [_seg("e2", 0, 0, 10)])
    results.commit_result(root, "d", "unit-a", [_score("e1")], [_seg("e1", 0, 0, 4), _seg("e1", 1, 6, 10)])
    with pytest.raises(VillaxError, match="no completed quality run"):
        kept_segments(root, "d")
    assert datasets(root) == []
    results.write_done(root, "d", dict(fingerprint="f", episodes=3))
    assert datasets(root) == ["d"] and done_record(root, "d")["fingerprint"] == "f"
    assert [r["episode_id"] for r in quality_table(root, "d").to_pylist()] == ["e1", "e2", "e3"]
    assert [(s["episode_id"], s["segment_index"]) for s in kept_segments(root, "d").to_pylist()] == [
        ("e1", 0),
        ("e1", 1),
        ("e2", 0),
    ]

    # a part without a marker (a unit being written, or left by a killed run) is invisible
    stray = layout.quality_part("segments", "d", "0123456789abcdef")
    schema.write(schema.table_from_rows([_seg("e9", 0, 0, 10)], "segment", stray), stray, "segment")
    assert "e9" not in kept_segments(root, "d")["episode_id"].to_pylist()
    assert len(results.files(root, "d", "segments")) == 2

    # a record written by an older version (no results format: parts without markers) is not a completed run
    storage.write_text(layout.quality_done("d"), json.dumps(dict(fingerprint="old", episodes=3)))
    assert done_record(root, "d") is None and datasets(root) == []
    with pytest.raises(VillaxError, match="no completed quality run"):
        quality_table(root, "d")
