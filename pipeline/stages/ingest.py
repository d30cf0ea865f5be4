"""``ingest``: a source folder -> the episode store. One Ray task per work unit (file / episode).

Source and root may each be a local path or an object-store URI. A local source on a cluster of
several nodes pins the units to the driver's node (only it can read the folder); with a remote root,
referenced source videos are then byte-copied into the store (:mod:`pipeline.ingest.writer`).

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

from pydantic import Field

from pipeline import __version__, storage
from pipeline.engine import Counts, UnitOutcome, WorkUnit, run_units
from pipeline.errors import BadInput, ConfigError
from pipeline.fingerprint import fingerprint
from pipeline.ingest import reader_for
from pipeline.ingest.writer import EpisodeWriter
from pipeline.registry import DatasetSpec
from pipeline.stages.base import RunContext, Stage, StageConfig, StageResult, register
from pipeline.store import EpisodeStore, unit_id_for

# Bumped when the store's files change shape for the same inputs: every unit is redone.
STORE_FORMAT = 2


class IngestConfig(StageConfig):
    dataset: str = Field(description="registry dataset_id")
    source: str = Field(description="source folder/file (format-specific)")
    root: str = Field(description="episode store root")
    format: str | None = Field(default=None, description="override the registry's source_format")
    crf: int = Field(default=18, ge=0, le=51, description="H.264 CRF for image streams encoded to MP4")
    preset: str = Field(default="veryfast", description="x264 preset for image streams encoded to MP4 (speed vs size)")
    max_units: int | None = Field(default=None, ge=1, description="ingest only the first N units (smoke runs)")


def _quarantine_row(dataset_id: str, unit: str, bad: BadInput) -> dict[str, Any]:
    return dict(dataset_id=dataset_id, stage="ingest", unit=unit, source_uri=bad.path or unit,
                episode=bad.episode or "", reason=bad.reason, message=bad.message)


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
        writer = EpisodeWriter(store, spec, unit.key, crf=self.crf, preset=self.preset)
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
            msg = f"{unit.key}: {type(exc).__name__}: {exc} | {traceback.format_exc(limit=3).splitlines()[-2].strip()}"
            quarantine.append(dict(dataset_id=spec.dataset_id, stage="ingest", unit=unit.key, source_uri=unit.key,
                                   episode="", reason="unexpected_error", message=msg))
        files = store.write_parts(spec.dataset_id, unit.key, writer.episodes, writer.steps, quarantine)
        files["videos"] = sorted(writer.videos)
        if writer.media:
            files["media"] = sorted(writer.media)
        details = dict(steps=len(writer.steps), frames=writer.frames_written,
                       reasons=dict(Counter(q["reason"] for q in quarantine)))
        return UnitOutcome(files=files, counts=Counts(read=read, written=len(writer.episodes),
                                                      quarantined=len(quarantine)),
                           details=details, items=writer.frames_written)


@register
class IngestStage(Stage):
    name = "ingest"
    Config = IngestConfig

    def run(self, config: IngestConfig, ctx: RunContext) -> StageResult:
        spec = ctx.registry().get(config.dataset)
        fmt = config.format or spec.source_format
        if not storage.exists(config.source):
            raise ConfigError(config.source, "source", f"source for dataset '{config.dataset}' not found")
        keys = reader_for(spec, fmt).list_units(config.source)
        if config.max_units:
            keys = keys[: config.max_units]
        settings = fingerprint(spec.model_dump(), fmt, config.crf, config.preset, __version__, STORE_FORMAT)
        units = [WorkUnit(unit_id_for(k), k, settings) for k in keys]
        store = EpisodeStore(config.root)
        work = IngestWork(config.root, spec.model_dump_json(), fmt, config.crf, config.preset)
        run = run_units(units, work, store.ledger(spec.dataset_id), ctx.tasks(num_cpus=1, local_source=config.source),
                        description=f"ingest {spec.dataset_id}", item_name="frames", quiet=ctx.quiet,
                        on_commit=_warn_unexpected)
        reasons: Counter = Counter()
        for m in run.markers.values():
            reasons.update(m["details"]["reasons"])
        c = run.counts
        return StageResult(count_in=c.read, count_out=c.written, count_quarantined=c.quarantined,
                           throughput=run.rate, throughput_unit="frames/s",
                           details=dict(dataset=spec.dataset_id, units=len(units), units_run=len(run.ran),
                                        steps=sum(m["details"]["steps"] for m in run.markers.values()),
                                        quarantine_reasons=dict(reasons), store=store.dataset_dir(spec.dataset_id)))


def _warn_unexpected(unit: WorkUnit, marker: dict[str, Any]) -> None:
    if marker["details"]["reasons"].get("unexpected_error"):
        print(f"warning: ingest: unexpected reader error in {unit.key} (see quarantine)", file=sys.stderr)
