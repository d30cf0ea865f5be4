"""The work-unit engine: plan -> skip what is complete -> fan out -> commit each unit -> reconcile.

    units = [WorkUnit(stable_id(k), k, fingerprint(settings, k), payload) for k in keys]
    result = run_units(units, work, UnitLedger(layout.ingest_units(ds)), RayTasks(num_cpus=1),
                       description=f"ingest {ds}", item_name="frames")
    result.counts          # Counts over every unit of the plan (reused ones too), checked to reconcile

``work(unit) -> UnitOutcome`` runs where the executor puts it (a Ray task on any node, or this process);
it writes the unit's files, each atomically. The engine, in the same process, first takes the unit's
old marker away and afterwards writes the new one (:mod:`pipeline.engine.ledger`). A unit that raises
fails the run at once with its key and error (units already committed stay committed; a rerun skips
them); content problems never raise, they are counted as dropped or quarantined by ``work`` itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from pipeline.engine import lease
from pipeline.engine.executors import Executor, InProcess
from pipeline.engine.ledger import UnitLedger
from pipeline.engine.units import Counts, UnitOutcome, WorkUnit
from pipeline.errors import VillaxError
from pipeline.progress import progress


class UnitFailed(VillaxError):
    """A unit raised: infrastructure failures (after retries) and bugs end here, loudly."""

    def __init__(self, description: str, unit_key: str, error: str):
        self.unit_key, self.error = unit_key, error
        super().__init__(f"{description}: unit {unit_key} failed: {error}")


@dataclass
class UnitRun:
    """What :func:`run_units` did: a marker for every unit of the plan, and the totals."""

    markers: dict[str, dict[str, Any]]
    counts: Counts
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    items_run: int = 0

    @property
    def rate(self) -> float | None:
        return self.items_run / self.elapsed_s if self.items_run and self.elapsed_s else None


def commit_unit(
    ledger: UnitLedger,
    work: Callable[[WorkUnit], UnitOutcome],
    unit: WorkUnit,
    begin: bool = True,
    guard: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """begin -> work -> reconcile -> publish, in one process. Returns the marker.

    ``begin=False`` when the caller already took the old marker away (or knows there is none). Before the
    old marker goes and before the new one is written, the lease over the scope is checked (``guard``, where
    the unit runs away from the lease's holder; otherwise the lease this process holds over the scope, if
    any): a run that lost its lease commits nothing more (:mod:`pipeline.engine.lease`)."""
    check = guard or (lambda: lease.check(ledger.base))
    if begin:
        check()
        ledger.begin(unit)
    outcome = work(unit)
    outcome.counts.check(f"{ledger.units_dir}: unit {unit.key}")
    check()
    return ledger.publish(unit, outcome)


def run_units(
    units: list[WorkUnit],
    work: Callable[[WorkUnit], UnitOutcome],
    ledger: UnitLedger,
    executor: Executor | None = None,
    *,
    description: str,
    item_name: str = "items",
    quiet: bool = False,
    force: bool = False,
    prune: bool = False,
    on_commit: Callable[[WorkUnit, dict[str, Any]], None] | None = None,
) -> UnitRun:
    """Run the units of a plan that are not complete; see the module docstring.

    ``force`` redoes every unit; ``prune`` deletes markers and files of units the plan no longer has
    (a changed plan) before anything runs. The scope (``ledger.base``) is written under a lease: the one
    this process holds over it (a stage's), else its own, taken here (:func:`pipeline.engine.lease.ensure`);
    LeaseHeld when another run holds it, LeaseLost when it is lost on the way."""
    with lease.ensure(ledger.base, description) as held:
        return _run_units(units, work, ledger, executor, held, description, item_name, quiet, force, prune, on_commit)


def _run_units(
    units: list[WorkUnit],
    work: Callable[[WorkUnit], UnitOutcome],
    ledger: UnitLedger,
    executor: Executor | None,
    held: lease.Lease,
    description: str,
    item_name: str,
    quiet: bool,
    force: bool,
    prune: bool,
    on_commit: Callable[[WorkUnit, dict[str, Any]], None] | None,
) -> UnitRun:
    ids = [u.id for u in units]
    if len(set(ids)) != len(ids):
        raise AssertionError(f"{description}: duplicate unit ids in the plan")
    existing = ledger.markers(None if prune else ids)
    if prune:
        held.check()
        ledger.prune(set(ids), existing)
    markers: dict[str, dict[str, Any]] = {}
    todo: list[WorkUnit] = []
    for u in units:
        m = existing.get(u.id)
        if m is not None and m.get("fingerprint") == u.fingerprint and not force:
            markers[u.id] = m
        else:
            todo.append(u)
    run = UnitRun(markers, Counts(), skipped=[u.id for u in units if u.id in markers])
    if todo:
        executor = executor or InProcess()
        t0 = time.monotonic()
        by_id = {u.id: u for u in todo}
        # The driver takes away the old markers of units it redoes (it read them anyway), so a worker
        # spends no request on a unit that never had one.
        held.check()
        for u in todo:
            if u.id in existing:
                ledger.begin(u)
        commit = partial(commit_unit, begin=False, guard=held.guard())
        with progress(description, len(todo), item_name, quiet) as bar:
            for unit_id, marker, error in executor.map(commit, ledger, work, todo):
                if error is not None:
                    executor.cancel()
                    if "LeaseLost" in error:
                        held.check()  # this run's lease is gone: say so, not just that a unit failed
                    raise UnitFailed(description, by_id[unit_id].key, error)
                held.check()
                markers[unit_id] = marker
                run.ran.append(unit_id)
                run.items_run += int(marker.get("items", 0))
                bar.advance(1, items=int(marker.get("items", 0)))
                if on_commit is not None:
                    on_commit(by_id[unit_id], marker)
        run.elapsed_s = time.monotonic() - t0
    total = Counts()
    for u in units:
        total = total + Counts.from_dict(markers[u.id]["counts"])
    run.counts = total.check(description)
    return run
