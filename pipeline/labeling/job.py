"""The labelling job: plan -> Ray Data (decode tasks -> IDM actor pool) -> per-unit commits in the driver.

    run_label(cfg, ctx)
      open the set     load the checkpoint (a folder or a URI), create the manifest or check it is ours
      plan             every dataset's units; skip those whose marker matches (the unit ledger); prune
                       units the plan no longer has
      execute          from_items(decode jobs) -> map_batches(decode_batch)        CPU tasks, one per episode group
                                               -> map_batches(IdmActor, ActorPool)  windows batched across episodes
                                               -> iter_batches in the driver         UnitBuffer per unit -> commit
      result           counts from the markers of every planned unit (reused ones too), then the manifest

A unit is committed as soon as all of its rows (labelled or quarantined) have arrived, so memory holds only
the units in flight and a kill loses at most those. Nothing a task or an actor is given is a path on the
driver's disk: episodes name their videos by URI, the checkpoint travels as a URI or as bytes in Ray's
object store (:mod:`pipeline.labeling.checkpoint`), and decode tasks are pinned to the driver's node only
when the store itself is a local folder on a cluster of several nodes. A storage failure (after the
storage layer's retries) anywhere fails the job with :class:`~pipeline.engine.UnitFailed` naming the unit
and the object; nothing is quarantined for it, and a rerun redoes exactly the units without a marker.
"""

from __future__ import annotations

import pickle
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import pyarrow.compute as pc
import ray
from ray.data import ActorPoolStrategy, DataContext, TaskPoolStrategy
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from pipeline import faults, quality, storage
from pipeline.engine import RunContext, StageResult, UnitFailed, driver_node_id
from pipeline.errors import ConfigError, VillaxError
from pipeline.labeling import checkpoint, labelset, manifest
from pipeline.labeling.decode import DecodeStorageError, decode_batch
from pipeline.labeling.infer import IdmActor
from pipeline.labeling.plan import (
    PLAN_EPISODE_COLUMNS,
    DecodeJob,
    LabelPlan,
    LabelUnit,
    decode_jobs,
    first_check_key,
    plan_dataset,
)
from pipeline.labeling.writer import AGREEMENT_KEYS, LabelWriter, UnitBuffer
from pipeline.layout import StoreLayout
from pipeline.progress import progress
from pipeline.ray_env import cluster_cores, job_env
from pipeline.store import EpisodeStore


@dataclass
class LabelWork:
    """The plan of one run: every dataset's plan, the markers of reused units, what is left to do."""

    plans: dict[str, LabelPlan] = field(default_factory=dict)
    done: dict[str, dict[str, Any]] = field(default_factory=dict)  # unit id -> marker
    pending: list[LabelUnit] = field(default_factory=list)
    jobs: list[DecodeJob] = field(default_factory=list)
    stale: dict[str, int] = field(default_factory=dict)  # dataset -> units pruned


@dataclass
class RunStats:
    rows: int = 0
    run_s: float = 0.0
    timing: dict[str, Any] = field(default_factory=dict)
    markers: dict[str, dict[str, Any]] = field(default_factory=dict)


def run_label(cfg: Any, ctx: RunContext) -> StageResult:
    """Run the ``label`` stage (``cfg``: ``pipeline.stages.label.LabelConfig``)."""
    t_start = time.monotonic()
    ckpt = checkpoint.load(cfg.checkpoint)
    man = open_label_set(cfg, ckpt)
    lam = ckpt.model.config
    ckpt.model = None  # the driver needs only its config from here on; the actors load their own
    work = plan_work(cfg, ctx, ckpt.hash, lam)
    run = execute(cfg, ctx, lam, ckpt, work) if work.jobs else RunStats()
    work.done.update(run.markers)
    result = _result(cfg, work, ckpt.hash, run, time.monotonic() - t_start)
    _update_manifest(cfg, man, work, result)
    return result


def open_label_set(cfg: Any, ckpt: checkpoint.LoadedCheckpoint) -> dict[str, Any]:
    """The set's manifest: created (its identity, before any label) or checked to belong to this checkpoint."""
    existing = manifest.read(cfg.root, cfg.label_set)
    if existing is not None:
        manifest.check_compatible(existing, ckpt.hash, cfg.mode, cfg.root, cfg.label_set)
        return existing
    man = manifest.identity(cfg.label_set, ckpt, cfg.mode, cfg.store_vectors, cfg.store_tokens)
    manifest.write(cfg.root, cfg.label_set, man)
    return man


# ---------------------------------------------------------------------------------------------- plan
def plan_work(cfg: Any, ctx: RunContext, ckpt_hash: str, lam: Any) -> LabelWork:
    """Plan every dataset, take the units whose marker matches as done, prune units no longer planned."""
    registry = ctx.registry()
    datasets = list(cfg.datasets) if cfg.datasets else quality.datasets(cfg.root)
    if not datasets:
        raise VillaxError(
            f"{cfg.root}: no dataset with a completed quality run to label "
            "(run the quality stage first, or name --datasets)"
        )
    store = EpisodeStore(cfg.root)
    extra = dict(
        mode=cfg.mode,
        checkpoint=ckpt_hash,
        camera=cfg.camera,
        vectors=cfg.store_vectors,
        tokens=cfg.store_tokens,
        d_t=lam.d_t,
        resolution=lam.resolution,
    )
    markers = labelset.ledger(cfg.root, cfg.label_set).markers()
    work = LabelWork()
    for ds in datasets:
        t = store.episodes(ds)
        eps = t.select([c for c in PLAN_EPISODE_COLUMNS if c in t.column_names]).to_pylist()
        segs = (
            quality.kept_segments(cfg.root, ds)
            .select(["episode_id", "segment_index", "start_step", "end_step"])
            .to_pylist()
        )
        try:
            plan = plan_dataset(ds, segs, eps, registry.get(ds).frame_stride, cfg.phases, cfg.episodes_per_unit, extra)
        except ValueError as exc:
            raise ConfigError("label", "phases", str(exc)) from None
        work.plans[ds] = plan
        todo = []
        for u in plan.units:
            m = markers.get(u.unit_id)
            if _reusable(m, u, cfg.retry_quarantined):
                work.done[u.unit_id] = m
            else:
                todo.append(u)
        work.pending += todo
        forced = first_check_key(plan) if cfg.mode == "fast" and cfg.agreement_fraction > 0 else frozenset()
        work.jobs += decode_jobs(plan, todo, {e["episode_id"]: e for e in eps}, cfg.camera, lam.resolution, forced)
    planned = {ds: ({u.unit_id for u in p.units}, set(p.phases)) for ds, p in work.plans.items()}
    work.stale = labelset.prune(cfg.root, cfg.label_set, planned, markers)
    return work


def _reusable(marker: dict[str, Any] | None, unit: LabelUnit, retry_quarantined: bool) -> bool:
    if marker is None or marker.get("fingerprint") != unit.fingerprint:
        return False
    return not (retry_quarantined and marker["counts"].get("quarantined"))


# ---------------------------------------------------------------------------------------------- execute
def _worker_args(cfg: Any, jobs: list[DecodeJob]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Ray options for (decode tasks, IDM actors).

    Both get the driver's storage settings when they differ from those the Ray job was started with (a
    DAG run or a test session that started Ray before them). Decode tasks read the store and the videos:
    pinned to the driver's node when either is a local folder and the cluster has several nodes."""
    common: dict[str, Any] = {}
    want = job_env()
    have = (ray.get_runtime_context().runtime_env or {}).get("env_vars") or {}
    if any(have.get(k) != v for k, v in want.items()):
        common["runtime_env"] = {"env_vars": want}
    decode = dict(common)
    videos = (v.get("uri", "") for j in jobs for ep in j.episodes.values() if ep for v in ep.get("videos") or [])
    local = not storage.is_remote(cfg.root) or any(not storage.is_remote(u) for u in videos)
    if local and sum(1 for n in ray.nodes() if n.get("Alive")) > 1:
        decode["scheduling_strategy"] = NodeAffinitySchedulingStrategy(driver_node_id(), soft=False)
    return decode, common


def _pipeline(cfg: Any, lam: Any, source: checkpoint.CheckpointSource, jobs: list[DecodeJob]) -> tuple[Any, dict]:
    """The Ray Data dataset of actor outputs, and the facts for the run's timing."""
    dctx = DataContext.get_current()
    dctx.enable_progress_bars = False
    dctx.execution_options.preserve_order = False
    gpus = float(ray.cluster_resources().get("GPU", 0) or 0)
    # One actor per GPU; on CPUs one single-threaded actor per core (intra-op threads of one process
    # stall whenever a decode task takes one of their cores; separate processes just share them).
    threads = cfg.model_threads or 1
    actors = cfg.num_actors or (max(1, int(gpus)) if gpus >= 1 else max(1, cluster_cores() // threads))
    decode_tasks = cfg.decode_tasks or max(1, min(len(jobs), int(ray.cluster_resources().get("CPU", 2)) // 2))
    decode_args, actor_args = _worker_args(cfg, jobs)
    items = [{"job": pickle.dumps(j)} for j in jobs]
    ds = ray.data.from_items(items, override_num_blocks=len(items))
    ds = ds.map_batches(
        decode_batch,
        batch_size=1,
        batch_format="pyarrow",
        num_cpus=cfg.decode_num_cpus,
        compute=TaskPoolStrategy(size=decode_tasks),
        fn_kwargs=dict(
            mode=cfg.mode,
            d_t=lam.d_t,
            max_chunk_frames=cfg.max_chunk_frames,
            check_fraction=cfg.agreement_fraction if cfg.mode == "fast" else 0.0,
            block_rows=cfg.chunks_per_batch,
        ),
        **decode_args,
    )
    if gpus >= 1:
        actor_args["num_gpus"] = 1
    ds = ds.map_batches(
        IdmActor,
        batch_size=cfg.chunks_per_batch,
        batch_format="pyarrow",
        compute=ActorPoolStrategy(size=actors),
        num_cpus=cfg.actor_num_cpus,
        fn_constructor_kwargs=dict(
            checkpoint=source,
            window_batch=cfg.window_batch,
            store_vectors=cfg.store_vectors,
            store_tokens=cfg.store_tokens,
            num_threads=cfg.model_threads,
            precision=cfg.precision,
        ),
        **actor_args,
    )
    return ds, dict(device="cuda" if gpus >= 1 else "cpu", actors=actors, decode_tasks=decode_tasks)


def execute(cfg: Any, ctx: RunContext, lam: Any, ckpt: checkpoint.LoadedCheckpoint, work: LabelWork) -> RunStats:
    """Stream the pending units through Ray Data and commit each as soon as all of its rows are in."""
    ctx.ensure_ray()
    source = checkpoint.CheckpointSource.for_actors(ckpt)  # held here: its object lives while the job runs
    ds, timing = _pipeline(cfg, lam, source, work.jobs)
    writer = LabelWriter(cfg.root, cfg.label_set, ckpt.hash, cfg.mode, lam.num_learned_tokens, lam.latent_dim)
    buffers = {u.unit_id: UnitBuffer(u) for u in work.pending}
    stats = RunStats()
    first_s, first_rows = None, 0  # seconds to the first output batch (start-up), rows in it
    total = sum(u.eligible for u in work.pending)
    batches = ds.iter_batches(batch_format="pyarrow", batch_size=None)
    with progress(f"label {cfg.label_set} ({cfg.mode}, {len(work.pending)} units)", total, "rows", ctx.quiet) as bar:
        try:
            for batch in batches:
                is_first = first_s is None
                if is_first:
                    first_s = bar.elapsed
                for uid in pc.unique(batch["unit_id"]).to_pylist():
                    buf = buffers[uid]
                    n, ok = buf.add(batch.filter(pc.equal(batch["unit_id"], uid)))
                    faults.point("label.batch")  # rows buffered, the unit not yet committed
                    stats.rows += ok
                    bar.advance(n, items=n)
                    if buf.complete:
                        stats.markers[uid] = _commit(cfg, writer, buf)
                        del buffers[uid]
                if is_first:
                    first_rows = stats.rows
        except Exception as exc:
            failure = _failure(cfg, exc)
            if failure is exc:
                raise
            raise failure from exc
        finally:
            close = getattr(batches, "close", None)
            if close is not None:  # stops the Ray Data executor (its tasks and actors) on a failure
                close()
        stats.run_s = bar.elapsed
    if buffers:
        raise VillaxError(
            f"label {cfg.label_set}: {len(buffers)} unit(s) did not receive all their rows "
            f"(e.g. {[buffers[u].unit.key for u in sorted(buffers)[:5]]}); rerun to redo them"
        )
    stats.timing = dict(timing, run_s=stats.run_s, first_output_s=first_s, first_output_rows=first_rows)
    return stats


def _commit(cfg: Any, writer: LabelWriter, buf: UnitBuffer) -> dict[str, Any]:
    try:
        return writer.commit(buf)
    except storage.StorageError as exc:
        raise UnitFailed(f"label {cfg.label_set}", buf.unit.key, str(exc)) from exc


def _causes(exc: BaseException):
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [getattr(e, "cause", None), e.__cause__, e.__context__]


def _failure(cfg: Any, exc: BaseException) -> BaseException:
    """What a failure inside the Ray Data pipeline becomes: storage failures name their unit and object."""
    if isinstance(exc, (UnitFailed, storage.StorageError)):
        return exc
    for e in _causes(exc):
        if isinstance(e, DecodeStorageError):
            return UnitFailed(f"label {cfg.label_set}", e.unit_key, e.detail)
    for e in _causes(exc):
        if isinstance(e, storage.StorageError):
            return VillaxError(f"label {cfg.label_set}: {e}")
    return exc


# ---------------------------------------------------------------------------------------------- result
def _dataset_summary(cfg: Any, plan: LabelPlan, work: LabelWork, ran: set[str]) -> tuple[dict[str, Any], Counter]:
    ms = [work.done[u.unit_id] for u in plan.units]
    eligible, labeled, quarantined = (sum(m["counts"][k] for m in ms) for k in ("read", "written", "quarantined"))
    if labeled + quarantined != eligible or eligible != plan.eligible:
        raise AssertionError(
            f"label {plan.dataset_id}: labeled {labeled} + quarantined {quarantined} != eligible {plan.eligible}"
        )
    reasons: Counter = Counter()
    agree: Counter = Counter()
    for m in ms:
        reasons.update(m["details"].get("reasons", {}))
        agree.update({k: int((m["details"].get("agreement") or {}).get(k, 0)) for k in AGREEMENT_KEYS})
    entry = dict(
        stride=plan.stride,
        phases=plan.phases,
        phases_skipped=plan.phases_skipped,
        segments=plan.segments,
        units=len(plan.units),
        units_run=sum(1 for u in plan.units if u.unit_id in ran),
        eligible=eligible,
        labeled=labeled,
        quarantined=quarantined,
        quarantined_episodes=sum(m["details"].get("quarantined_episodes", 0) for m in ms),
        quarantine_reasons=dict(reasons),
        not_eligible=dict(plan.not_eligible),
        missing_episodes=len(plan.missing_episodes),
        stale_parts_removed=work.stale.get(plan.dataset_id, 0),
        output=StoreLayout(cfg.root).label_dataset_dir(cfg.label_set, plan.dataset_id),
    )
    return entry, agree


def _result(cfg: Any, work: LabelWork, ckpt_hash: str, run: RunStats, wall: float) -> StageResult:
    per: dict[str, Any] = {}
    not_eligible: Counter = Counter()
    reasons: Counter = Counter()
    agree: Counter = Counter(dict.fromkeys(AGREEMENT_KEYS, 0))
    for ds, plan in work.plans.items():
        per[ds], a = _dataset_summary(cfg, plan, work, set(run.markers))
        agree.update(a)
        reasons.update(per[ds]["quarantine_reasons"])
        not_eligible.update(plan.not_eligible)
    count_in, count_out, count_q = (sum(p[k] for p in per.values()) for k in ("eligible", "labeled", "quarantined"))
    layout = StoreLayout(cfg.root)
    details: dict[str, Any] = dict(
        label_set=cfg.label_set,
        mode=cfg.mode,
        checkpoint=cfg.checkpoint,
        checkpoint_hash=ckpt_hash,
        output=layout.label_set_dir(cfg.label_set),
        manifest=layout.label_manifest(cfg.label_set),
        datasets=per,
        frames_eligible=count_in,
        frames_labeled=count_out,
        frames_quarantined=count_q,
        reconciles=count_in == count_out + count_q,
        not_eligible=dict(not_eligible),
        quarantine_reasons=dict(reasons),
        rows_this_run=run.rows,
        run_s=round(run.run_s, 3),
        wall_s=round(wall, 3),
        rows_per_s=round(run.rows / run.run_s, 3) if run.run_s else None,
        device=run.timing.get("device"),
        units=sum(len(p.units) for p in work.plans.values()),
        units_run=sum(p["units_run"] for p in per.values()),
        timing=run.timing,
    )
    if cfg.mode == "fast":
        details["agreement"] = _agreement(dict(agree), cfg.agreement_fraction)
    return StageResult(
        count_in=count_in,
        count_out=count_out,
        count_quarantined=count_q,
        throughput=run.rows / run.run_s if run.run_s else None,
        throughput_unit="frames/s",
        details=details,
    )


def _agreement(totals: dict[str, int], fraction: float) -> dict[str, Any]:
    def rate(a: str, b: str) -> float | None:
        return round(totals[a] / totals[b], 6) if totals.get(b) else None

    return dict(
        totals,
        sample_fraction=fraction,
        transition_agreement=rate("transitions_agree", "transitions"),
        token_agreement=rate("tokens_agree", "tokens"),
        ctx_transition_agreement=rate("ctx_transitions_agree", "ctx_transitions"),
        note="fast vs exact codes on the sampled sequences; 'ctx' = transitions j >= d_t-1, the only "
        "ones whose windows differ (the first d_t-1 transitions use the same window in both modes)",
    )


def _update_manifest(cfg: Any, man: dict[str, Any], work: LabelWork, result: StageResult) -> None:
    current = manifest.read(cfg.root, cfg.label_set) or man
    dsets = current.setdefault("datasets", {})
    for ds, plan in work.plans.items():
        entry = dsets.setdefault(ds, {"phases": {}})
        entry["stride"] = plan.stride
        for p in plan.phases:
            cs = [work.done[u.unit_id]["counts"] for u in plan.units if u.phase == p]
            entry["phases"][str(p)] = dict(
                units=len(cs),
                eligible=sum(c["read"] for c in cs),
                labeled=sum(c["written"] for c in cs),
                quarantined=sum(c["quarantined"] for c in cs),
            )
        ph = entry["phases"].values()
        entry.update(
            eligible=sum(x["eligible"] for x in ph),
            labeled=sum(x["labeled"] for x in ph),
            quarantined=sum(x["quarantined"] for x in ph),
            units=sum(x["units"] for x in ph),
            not_eligible=dict(plan.not_eligible),
        )
    if "agreement" in result.details:
        current["agreement"] = result.details["agreement"]
    current["columns"] = dict(code_vectors=cfg.store_vectors, tokens=cfg.store_tokens)  # of the latest run
    current["updated_at"] = datetime.now(UTC).isoformat(timespec="seconds")
    current["last_run"] = dict(
        rows=result.details["rows_this_run"],
        run_s=result.details["run_s"],
        rows_per_s=result.details["rows_per_s"],
        device=result.details["device"],
    )
    manifest.write(cfg.root, cfg.label_set, current)
