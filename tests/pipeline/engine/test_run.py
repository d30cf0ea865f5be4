"""The work-unit engine: skip what matches, redo what does not, commit marker-last, fail loudly."""

from __future__ import annotations

import json

import pytest

from pipeline import storage
from pipeline.engine import (
    Counts,
    InProcess,
    RayTasks,
    ReconcileError,
    UnitFailed,
    UnitLedger,
    UnitOutcome,
    WorkUnit,
    run_units,
)
from pipeline.fingerprint import fingerprint, stable_id


def _units(keys, version="v1"):
    return [WorkUnit(stable_id(k), k, fingerprint(version, k), payload=dict(n=len(k))) for k in keys]


class Work:
    """Writes one part per unit; quarantines keys that start with 'bad'. Picklable (Ray ships it)."""

    def __init__(self, root: str, fail_on: str | None = None):
        self.root, self.fail_on = root, fail_on

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        if unit.key == self.fail_on:
            raise RuntimeError(f"boom in {unit.key}")
        part = storage.join(self.root, "table", f"part-{unit.id}.json")
        storage.write_text(part, json.dumps(dict(key=unit.key, fp=unit.fingerprint)))
        bad = unit.key.startswith("bad")
        return UnitOutcome(
            files={"table": [part]},
            counts=Counts(read=1, written=int(not bad), quarantined=int(bad)),
            items=unit.payload["n"],
        )


@pytest.fixture(params=["local", "s3"])
def root(request, tmp_path):
    return str(tmp_path / "scope") if request.param == "local" else request.getfixturevalue("s3_root")


def test_runs_skips_redoes_and_reconciles(root):
    ledger = UnitLedger(storage.join(root, "_units"))
    work = Work(root)
    first = run_units(_units(["a", "b", "bad1"]), work, ledger, InProcess(), description="t", quiet=True)
    assert sorted(first.ran) == sorted(u.id for u in _units(["a", "b", "bad1"]))
    assert first.counts == Counts(read=3, written=2, quarantined=1)
    again = run_units(_units(["a", "b", "bad1"]), work, ledger, InProcess(), description="t", quiet=True)
    assert again.ran == [] and len(again.skipped) == 3 and again.counts == first.counts
    changed = run_units(
        _units(["a", "b"], "v2") + _units(["bad1"]), work, ledger, InProcess(), description="t", quiet=True
    )
    assert len(changed.ran) == 2
    files = ledger.files("table")
    assert len(files) == 3 and all(storage.exists(f) for f in files)


def test_a_unit_without_marker_is_invisible_and_redone(root):
    ledger = UnitLedger(storage.join(root, "_units"))
    run_units(_units(["a", "b"]), Work(root), ledger, InProcess(), description="t", quiet=True)
    b = _units(["b"])[0]
    ledger.begin(b)  # what a kill after begin / before publish leaves: files there, no marker
    assert storage.exists(storage.join(root, "table", f"part-{b.id}.json"))
    assert [storage.basename(f) for f in ledger.files("table")] == [f"part-{_units(['a'])[0].id}.json"]
    rerun = run_units(_units(["a", "b"]), Work(root), ledger, InProcess(), description="t", quiet=True)
    assert rerun.ran == [b.id] and len(ledger.files("table")) == 2


def test_prune_removes_units_the_plan_no_longer_has(root):
    ledger = UnitLedger(storage.join(root, "_units"))
    run_units(_units(["a", "b", "c"]), Work(root), ledger, InProcess(), description="t", quiet=True)
    run_units(_units(["a"]), Work(root), ledger, InProcess(), description="t", quiet=True, prune=True)
    assert len(ledger.markers()) == 1
    assert storage.list_files(storage.join(root, "table")) == ledger.files("table")


def test_failure_names_the_unit_and_keeps_finished_ones(root):
    ledger = UnitLedger(storage.join(root, "_units"))
    with pytest.raises(UnitFailed, match=r"unit b failed: RuntimeError: boom in b"):
        run_units(_units(["a", "b", "c"]), Work(root, fail_on="b"), ledger, InProcess(), description="t", quiet=True)
    assert _units(["a"])[0].id in ledger.markers()
    done = run_units(_units(["a", "b", "c"]), Work(root), ledger, InProcess(), description="t", quiet=True)
    assert sorted(done.ran) == sorted(u.id for u in _units(["b", "c"]))


def test_counts_that_do_not_add_up_are_a_bug(tmp_path):
    def wrong(unit):
        return UnitOutcome(counts=Counts(read=2, written=1))

    with pytest.raises(UnitFailed, match="do not reconcile"):
        run_units(_units(["a"]), wrong, UnitLedger(str(tmp_path / "_units")), InProcess(), description="t", quiet=True)
    with pytest.raises(ReconcileError):
        Counts(read=1).check("x")


def test_ray_tasks_on_s3(ray_cluster, s3_root):
    ledger = UnitLedger(storage.join(s3_root, "_units"))
    keys = [f"k{i}" for i in range(6)] + ["bad"]
    r = run_units(_units(keys), Work(s3_root), ledger, RayTasks(num_cpus=0.5), description="t", quiet=True)
    assert r.counts == Counts(read=7, written=6, quarantined=1) and r.items_run == sum(len(k) for k in keys)
    with pytest.raises(UnitFailed, match="boom in k3"):
        run_units(
            _units(keys, "v2"), Work(s3_root, fail_on="k3"), ledger, RayTasks(num_cpus=0.5), description="t", quiet=True
        )


def test_prune_keeps_files_that_a_kept_unit_also_lists(tmp_path):
    root = str(tmp_path / "scope")
    shared = storage.join(root, "media", "shared.mp4")
    storage.write_bytes(shared, b"video")

    def work(unit):
        own = storage.join(root, "table", f"part-{unit.id}.json")
        storage.write_text(own, unit.key)
        return UnitOutcome(files={"table": [own], "media": [shared]}, counts=Counts(read=1, written=1))

    ledger = UnitLedger(storage.join(root, "_units"))
    run_units(_units(["a", "b"]), work, ledger, InProcess(), description="t", quiet=True)
    run_units(_units(["a"]), work, ledger, InProcess(), description="t", quiet=True, prune=True)
    assert storage.exists(shared) and len(ledger.files("table")) == 1
    run_units([], work, ledger, InProcess(), description="t", quiet=True, prune=True)
    assert not storage.exists(shared)
