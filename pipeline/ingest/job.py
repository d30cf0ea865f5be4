"""One source into the episode store: plan the units, run them through the engine, sum up.

One work unit per file / episode of the source (the reader's ``list_units``), each a Ray task (pinned
to the driver's node when the source is a local folder on a cluster of several nodes, since only it can
read the folder); with a remote root, referenced source videos are then byte-copied into the store
(:mod:`pipeline.ingest.writer`).

Counts reconcile exactly: episodes read = written + quarantined. A unit whose reader fails as a
whole counts as one episode read and quarantined (the reader could not say how many it held). A
storage failure is not a property of the data: it fails the unit (and the stage, with ``UnitFailed``
naming the unit and the object), never becomes a quarantine row; a rerun redoes only that unit.
"""

from __future__ import annotations

import sys
import traceback
from collections import Counter
from dataclasses import dataclass
from typing import Any

from pipeline import __version__, storage
from pipeline.engine import Counts, RunContext, StageResult, UnitOutcome, WorkUnit, run_units
from pipeline.errors import BadInput, ConfigError
from pipeline.fingerprint import fingerprint
from pipeline.ingest import reader_for
from pipeline.ingest.writer import EpisodeWriter
from pipeline.registry import DatasetSpec
from pipeline.store import EpisodeStore, unit_id_for

# Bumped when the store's files change shape for the same inputs: every unit is redone.
STORE_FORMAT = 2


def _quarantine_row(dataset_id: str, unit: str, bad: BadInput) -> dict[str, Any]:
    return dict(
        dataset_id=dataset_id,
        stage="ingest",
        unit=unit,
        source_uri=bad.path or unit,
        episode=bad.episode or "",
        reason=bad.reason,
        message=bad.message,
    )


def _unexpected_row(dataset_id: str, unit: str, exc: Exception) -> dict[str, Any]:
    where = traceback.format_exc(limit=3).splitlines()[-2].strip()
    return dict(
        dataset_id=dataset_id,
        stage="ingest",
        unit=unit,
        source_uri=unit,
        episode="",
        reason="unexpected_error",
        message=f"{unit}: {type(exc).__name__}: {exc} | {where}",
    )


@dataclass(frozen=True)
class IngestWork:
    """The work of one ingest unit, shipped to a Ray task: read, check, encode, write the unit's parts.

    Content faults become quarantine rows; a storage failure (StorageError after retries) propagates
    and fails the unit loudly, because a file we could not read says nothing about the data."""

    root: str
    spec_json: str
    fmt: str
    crf: int
    preset: str

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        spec = DatasetSpec.model_validate_json(self.spec_json)
        store = EpisodeStore(self.root)
        writer = EpisodeWriter(store, spec, unit.key, crf=self.crf, preset=self.preset, background_uploads=True)
        try:
            read, quarantine = self._read(spec, unit, writer)
            writer.finish()  # every MP4 and media copy uploaded before the parts and the marker
            files = store.write_parts(spec.dataset_id, unit.key, writer.episodes, writer.steps, quarantine)
            writer.synced()  # ... and every local MP4 fsynced before the marker
        finally:
            writer.close()
        files["videos"] = sorted(writer.videos)
        if writer.media:
            files["media"] = sorted(writer.media)
        details = dict(
            steps=len(writer.steps),
            frames=writer.frames_written,
            reasons=dict(Counter(q["reason"] for q in quarantine)),
        )
        return UnitOutcome(
            files=files,
            counts=Counts(read=read, written=len(writer.episodes), quarantined=len(quarantine)),
            details=details,
            items=writer.frames_written,
            sizes=writer.uploaded,
        )

    def _read(self, spec: DatasetSpec, unit: WorkUnit, writer: EpisodeWriter) -> tuple[int, list[dict[str, Any]]]:
        """Every episode of the unit into ``writer``; returns (episodes read, quarantine rows)."""
        quarantine: list[dict[str, Any]] = []
        read = 0
        try:
            for item in reader_for(spec, self.fmt).read_unit(unit.key):
                read += 1
                if isinstance(item, BadInput):
                    quarantine.append(_quarantine_row(spec.dataset_id, unit.key, item))
                    continue
                try:
                    writer.add(item)
                except BadInput as bad:
                    bad.path, bad.episode = bad.path or item.source_uri, bad.episode or item.source_key
                    quarantine.append(_quarantine_row(spec.dataset_id, unit.key, bad))
        except BadInput as bad:
            read += 1
            quarantine.append(_quarantine_row(spec.dataset_id, unit.key, bad))
        except Exception as exc:
            if storage.is_infrastructure(exc):
                raise
            # a reader bug must not stop a multi-day run, but it must be visible
            read += 1
            quarantine.append(_unexpected_row(spec.dataset_id, unit.key, exc))
        return read, quarantine


def run_ingest(
    spec: DatasetSpec,
    source: str,
    root: str,
    ctx: RunContext,
    *,
    fmt: str | None = None,
    crf: int = 18,
    preset: str = "veryfast",
    max_units: int | None = None,
) -> StageResult:
    """Ingest ``source`` (a local folder or a URI) as dataset ``spec`` into the store at ``root``."""
    fmt = fmt or spec.source_format
    if not storage.exists(source):
        raise ConfigError(source, "source", f"source for dataset '{spec.dataset_id}' not found")
    keys = reader_for(spec, fmt).list_units(source)
    if max_units:
        keys = keys[:max_units]
    settings = fingerprint(spec.model_dump(), fmt, crf, preset, __version__, STORE_FORMAT)
    units = [WorkUnit(unit_id_for(k), k, settings) for k in keys]
    store = EpisodeStore(root)
    work = IngestWork(root, spec.model_dump_json(), fmt, crf, preset)
    run = run_units(
        units,
        work,
        store.ledger(spec.dataset_id),
        ctx.tasks(num_cpus=1, local_source=source),
        description=f"ingest {spec.dataset_id}",
        item_name="frames",
        quiet=ctx.quiet,
        on_commit=warn_unexpected,
    )
    reasons: Counter = Counter()
    for m in run.markers.values():
        reasons.update(m["details"]["reasons"])
    c = run.counts
    return StageResult(
        count_in=c.read,
        count_out=c.written,
        count_quarantined=c.quarantined,
        throughput=run.rate,
        throughput_unit="frames/s",
        details=dict(
            dataset=spec.dataset_id,
            units=len(units),
            units_run=len(run.ran),
            steps=sum(m["details"]["steps"] for m in run.markers.values()),
            quarantine_reasons=dict(reasons),
            store=store.dataset_dir(spec.dataset_id),
        ),
    )


def warn_unexpected(unit: WorkUnit, marker: dict[str, Any]) -> None:
    """After each committed unit: a reader bug is quarantined, and said on stderr at once."""
    if marker["details"]["reasons"].get("unexpected_error"):
        print(f"warning: ingest: unexpected reader error in {unit.key} (see quarantine)", file=sys.stderr)
