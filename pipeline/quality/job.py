"""The quality stage's work: each dataset through plan, measure, context, decide, record.

Both passes go through the work-unit engine (:func:`pipeline.engine.run_units`) with their own
ledger: measure markers under ``StoreLayout.measure_units``, decide markers under
``StoreLayout.quality_units``. A unit whose marker matches its fingerprint is skipped, so changing only
thresholds re-decides from the stored measurements without decoding, and a killed run redoes only
unfinished units. ``_done.json`` (:func:`pipeline.quality.results.write_done`) is written last; a
dataset whose record matches is skipped as a whole, and a rerun first takes the record away.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from pipeline import storage
from pipeline.engine import StageResult, UnitLedger, UnitRun, WorkUnit, run_units
from pipeline.engine.executors import Executor
from pipeline.errors import ConfigError
from pipeline.layout import StoreLayout, unit_id_of
from pipeline.quality import results
from pipeline.quality.config import QualityConfig, Resolved
from pipeline.quality.context import build_context
from pipeline.quality.facts import DatasetContext
from pipeline.quality.finalize import DecideWork
from pipeline.quality.plan import (
    QualityUnit,
    dataset_fingerprint,
    decide_fingerprint,
    measure_fingerprint,
    plan_units,
    settings_fingerprint,
    unit_ipc,
)
from pipeline.quality.scan import MeasureWork
from pipeline.registry import DatasetSpec, Registry
from pipeline.store import EpisodeStore, unit_id_for

# (local_source) -> where units run: Ray tasks, pinned to the driver's node when they read local files
ExecutorFor = Callable[[str | None], Executor]


@dataclass
class QualityPlan:
    """What both passes work on: the dataset's settings, its episodes (Arrow) and its units."""

    dataset_id: str
    spec: DatasetSpec
    res: Resolved
    episodes: pa.Table
    units: list[QualityUnit]
    steps: dict[str, list[str]]  # ingest unit key -> its committed step parts
    fingerprint: str

    def payload(self, unit: QualityUnit) -> dict[str, Any]:
        return dict(
            episodes=unit_ipc(self.episodes, unit),
            steps=self.steps.get(unit.ingest_unit, []),
            ingest_unit=unit.ingest_unit,
        )


def plan_dataset(root: str, spec: DatasetSpec, qcfg: QualityConfig, per_unit: int) -> QualityPlan:
    store = EpisodeStore(root)
    ds = spec.dataset_id
    res = qcfg.resolve(ds, spec.kind)
    table, units = plan_units(store.episodes(ds), per_unit)
    ledger = store.ledger(ds)
    markers = ledger.markers({unit_id_for(u.ingest_unit) for u in units})
    steps = {m["key"]: ledger.files("steps", {uid: m}) for uid, m in markers.items()}
    fp = dataset_fingerprint(res, spec.requires_language, units, spec.frame_stride)
    return QualityPlan(ds, spec, res, table, units, steps, fp)


def local_source(root: str, episodes: pa.Table) -> str | None:
    """A local path the units read (the root, or a video referenced in place), if any: a multi-node run
    then keeps the units on the driver's node, the only one that can read it."""
    if not storage.is_remote(root):
        return root
    if not len(episodes):
        return None
    uris = pc.struct_field(pc.list_flatten(episodes["videos"]), "uri")
    remote = pc.and_(pc.match_substring(uris, "://"), pc.invert(pc.starts_with(uris, "file://")))
    local = pc.filter(uris, pc.invert(remote))
    return local[0].as_py() if len(local) else None


def prune(root: str, ds: str, keep: set[str]) -> int:
    """Delete the units (markers, then files) no longer in the plan, and part files no marker owns
    whose unit is not planned (left by a run killed under another plan). Returns the files deleted."""
    layout = StoreLayout(root)
    n = 0
    for ledger in (results.measure_ledger(root, ds), results.decide_ledger(root, ds)):
        markers = ledger.markers()
        n += sum(len(fs) for uid, m in markers.items() if uid not in keep for fs in m.get("files", {}).values())
        ledger.prune(keep, markers)
    folders = [
        layout.folder("quality.measure", dataset=ds),
        *(layout.quality_table_dir(t, ds) for t in results.SCHEMAS),
    ]
    for folder in folders:
        for uri in storage.list_files(folder, ".parquet"):
            if unit_id_of(uri) not in keep:
                storage.delete(uri)
                n += 1
    return n


def _in_order(ledger: UnitLedger, run: UnitRun, units: list[QualityUnit], table: str) -> list[str]:
    """``table``'s files of the plan's units, in plan order (as the context must read them)."""
    return [f for u in units for f in ledger.files(table, {u.id: run.markers[u.id]})]


def measure(root: str, plan: QualityPlan, executor: Executor | None, force: bool, quiet: bool) -> UnitRun:
    units = [WorkUnit(u.id, u.key, measure_fingerprint(plan.res, u), plan.payload(u)) for u in plan.units]
    work = MeasureWork(root, plan.dataset_id, plan.res.analysis.model_dump_json())
    return run_units(
        units,
        work,
        results.measure_ledger(root, plan.dataset_id),
        executor,
        description=f"quality {plan.dataset_id}: measure",
        item_name="frames",
        quiet=quiet,
        force=force,
    )


def decide(
    root: str, plan: QualityPlan, measured: UnitRun, executor: Executor | None, force: bool, quiet: bool
) -> tuple[UnitRun, DatasetContext, str]:
    ds = plan.dataset_id
    mledger = results.measure_ledger(root, ds)
    ctx, chash = build_context(
        _in_order(mledger, measured, plan.units, "measure"),
        plan.res,
        plan.spec.requires_language,
        plan.spec.frame_stride,
    )
    units = []
    for u in plan.units:
        m = measured.markers[u.id]
        payload = plan.payload(u)
        eids = plan.episodes.slice(u.offset, u.length)["episode_id"].to_pylist()
        payload.update(
            measure=mledger.files("measure", {u.id: m})[0],
            duplicates={e: ctx.duplicates[e] for e in eids if e in ctx.duplicates},
        )
        units.append(WorkUnit(u.id, u.key, decide_fingerprint(plan.res, chash, u, m["details"]["digest"]), payload))
    work = DecideWork(root, ds, plan.res.thresholds.model_dump_json(), replace(ctx, duplicates={}))
    run = run_units(
        units,
        work,
        results.decide_ledger(root, ds),
        executor,
        description=f"quality {ds}: decide",
        item_name="episodes",
        quiet=quiet,
        force=force,
    )
    return run, ctx, chash


def _add(markers: list[dict[str, Any]], key: str) -> dict[str, int]:
    total: dict[str, int] = {}
    for m in markers:
        for k, v in m["details"].get(key, {}).items():
            total[k] = total.get(k, 0) + int(v)
    return total


def record_of(
    plan: QualityPlan, qcfg: QualityConfig, decided: UnitRun, ctx: DatasetContext, chash: str
) -> dict[str, Any]:
    """The dataset's ``_done.json``: fingerprints, settings and the counts of every unit of the plan."""
    markers = [decided.markers[u.id] for u in plan.units]
    c = decided.counts
    if c.read != len(plan.episodes):
        raise AssertionError(f"quality {plan.dataset_id}: {c.read} episodes decided, {len(plan.episodes)} planned")
    res = plan.res
    return dict(
        dataset_id=plan.dataset_id,
        kind=plan.spec.kind,
        fingerprint=plan.fingerprint,
        config_fingerprint=settings_fingerprint(res),
        analysis_fingerprint=res.analysis_fingerprint(),
        context=chash,
        config_files=qcfg.paths,
        settings=res.to_dict(),
        units=len(plan.units),
        episodes=c.read,
        kept=c.written,
        dropped=c.dropped,
        segments=sum(m["details"]["segments"] for m in markers),
        kept_steps=sum(m["details"]["kept_steps"] for m in markers),
        total_steps=int(pc.sum(plan.episodes["num_steps"]).as_py() or 0),
        decisions=_add(markers, "decisions"),
        reasons=_add(markers, "reasons"),
        removed_steps=_add(markers, "removed_steps"),
        duplicates=len(ctx.duplicates),
        blur_median=ctx.blur_median,
        finished_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )


def run_dataset(
    root: str,
    spec: DatasetSpec,
    qcfg: QualityConfig,
    executor_for: ExecutorFor,
    *,
    episodes_per_unit: int,
    remeasure: bool = False,
    quiet: bool = False,
) -> dict[str, Any]:
    """Both passes over one dataset; returns what the stage reports for it."""
    plan = plan_dataset(root, spec, qcfg, episodes_per_unit)
    ds, layout = plan.dataset_id, StoreLayout(root)
    base = dict(
        scores=layout.quality_table_dir("scores", ds),
        segments=layout.quality_table_dir("segments", ds),
        done=layout.quality_done(ds),
        units=len(plan.units),
    )
    rec = results.done_record(root, ds)
    if rec and rec.get("fingerprint") == plan.fingerprint and not remeasure:
        return dict(
            base,
            skipped=True,
            units_measured=0,
            units_decided=0,
            episodes=rec["episodes"],
            kept=rec["kept"],
            dropped=rec["dropped"],
            decisions=rec["decisions"],
            reasons=rec["reasons"],
        )
    results.clear_done(root, ds)
    stale = prune(root, ds, {u.id for u in plan.units})
    executor = executor_for(local_source(root, plan.episodes)) if plan.units else None
    measured = measure(root, plan, executor, remeasure, quiet)
    decided, ctx, chash = decide(root, plan, measured, executor, remeasure, quiet)
    record = record_of(plan, qcfg, decided, ctx, chash)
    results.write_done(root, ds, record)
    return dict(
        base,
        skipped=False,
        units_measured=len(measured.ran),
        units_decided=len(decided.ran),
        stale_parts_removed=stale,
        episodes=record["episodes"],
        kept=record["kept"],
        dropped=record["dropped"],
        decisions=record["decisions"],
        reasons=record["reasons"],
        frames_measured=measured.items_run,
        measure_s=measured.elapsed_s,
        measure_errors=sum(measured.markers[u]["details"]["errors"] for u in measured.ran),
    )


def select_datasets(root: str, requested: list[str] | None, qcfg: QualityConfig, registry: Registry) -> list[str]:
    """The datasets to run (``None``: every dataset in the store), after checking the quality YAML and the
    request against the registry and the store."""
    for d in sorted(qcfg.dataset_ids()):
        if d not in registry:
            raise ConfigError(qcfg.paths[-1], f"datasets.{d}", "not a dataset of the registry")
    present = EpisodeStore(root).datasets()
    wanted = requested if requested is not None else present
    for d in wanted:
        if d not in present:
            raise ConfigError(
                root, "datasets", f"no dataset '{d}' in the episode store (has: {', '.join(present) or 'none'})"
            )
    return list(wanted)


def run_quality(
    root: str,
    requested: list[str] | None,
    qcfg: QualityConfig,
    registry: Registry,
    executor_for: ExecutorFor,
    *,
    episodes_per_unit: int,
    remeasure: bool = False,
    quiet: bool = False,
) -> StageResult:
    """The quality stage over the requested datasets: each through both passes, the counts summed."""
    datasets = select_datasets(root, requested, qcfg, registry)
    per = {
        ds: run_dataset(
            root,
            registry.get(ds),
            qcfg,
            executor_for,
            episodes_per_unit=episodes_per_unit,
            remeasure=remeasure,
            quiet=quiet,
        )
        for ds in datasets
    }
    frames = sum(r.get("frames_measured", 0) for r in per.values())
    measure_s = sum(r.get("measure_s", 0.0) for r in per.values())
    reasons, decisions = Counter(), Counter()
    for r in per.values():
        reasons.update(r["reasons"])
        decisions.update(r["decisions"])
    layout = StoreLayout(root)
    return StageResult(
        count_in=sum(r["episodes"] for r in per.values()),
        count_out=sum(r["kept"] for r in per.values()),
        count_dropped=sum(r["dropped"] for r in per.values()),
        throughput=frames / measure_s if measure_s else None,
        throughput_unit="frames/s",
        details=dict(
            reasons=dict(reasons),
            decisions=dict(decisions),
            datasets=per,
            outputs={ds: layout.quality_dir(ds) for ds in datasets},
        ),
    )
