"""The episode store: the canonical form every later stage reads (layout in docs/store.md).

One ingest work unit (a shard file, a video, an episode folder) owns exactly one part file of each
table (``episodes``, ``steps``, ``quarantine``) and the MP4s it encoded, all named after the unit or
its episodes, so a rerun overwrites instead of duplicating. The unit's marker (``_units/<unit>.json``,
:mod:`pipeline.engine.ledger`) is written last and lists those files: readers see a unit's rows only
once its marker is there, on a local disk as on an object store.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from pipeline import schema, storage
from pipeline.engine import Counts, UnitLedger, UnitOutcome, WorkUnit, commit_unit
from pipeline.fingerprint import stable_id
from pipeline.layout import EPISODE_TABLES, StoreLayout

_SCHEMAS = {"episodes": "episode", "steps": "step", "quarantine": "quarantine"}


def episode_id_for(dataset_id: str, source_key: str) -> str:
    """Deterministic from the source, so re-ingesting the same data yields the same ids."""
    return stable_id(f"{dataset_id}|{source_key}")


def unit_id_for(unit: str) -> str:
    return stable_id(unit)


@dataclass(frozen=True)
class EpisodeStore:
    root: str

    @property
    def layout(self) -> StoreLayout:
        return StoreLayout(self.root)

    # --- layout -------------------------------------------------------------------------------
    def dataset_dir(self, dataset_id: str) -> str:
        return self.layout.dataset_dir(dataset_id)

    def part_uri(self, dataset_id: str, table: str, unit: str) -> str:
        """The part file of ``table`` owned by ingest unit ``unit`` (its key, as in ``ingest_unit``)."""
        return self.layout.episode_part(table, dataset_id, unit_id_for(unit))

    def video_uri(self, dataset_id: str, camera: str, episode_id: str) -> str:
        return self.layout.video(dataset_id, camera, episode_id)

    def ledger(self, dataset_id: str) -> UnitLedger:
        return UnitLedger(self.layout.ingest_units(dataset_id), base=self.dataset_dir(dataset_id))

    # --- writing ------------------------------------------------------------------------------
    def write_parts(
        self, dataset_id: str, unit: str, episodes: list[dict], steps: list[dict], quarantine: list[dict]
    ) -> dict[str, list[str]]:
        """Write the unit's three parts (each atomically; empty ones too, so no older part survives a
        rerun). Returns the files by table, for the unit's marker."""
        src = f"{dataset_id}/{unit}"
        files: dict[str, list[str]] = {}
        for table, rows in (("steps", steps), ("episodes", episodes), ("quarantine", quarantine)):
            uri = self.part_uri(dataset_id, table, unit)
            schema.write(schema.table_from_rows(rows, _SCHEMAS[table], src), uri, _SCHEMAS[table])
            files[table] = [uri]
        return files

    def commit_unit(
        self,
        dataset_id: str,
        unit: str,
        episodes: list[dict],
        steps: list[dict],
        quarantine: list[dict],
        details: dict[str, Any] | None = None,
        fingerprint: str = "",
        videos: Iterable[str] = (),
    ) -> dict[str, Any]:
        """Write one unit's parts and then its marker, in this process (what ingest does per unit)."""

        def work(_: WorkUnit) -> UnitOutcome:
            files = self.write_parts(dataset_id, unit, episodes, steps, quarantine)
            files["videos"] = sorted(videos)
            return UnitOutcome(
                files=files,
                counts=Counts(read=len(episodes) + len(quarantine), written=len(episodes), quarantined=len(quarantine)),
                details=dict(details or {}),
            )

        return commit_unit(self.ledger(dataset_id), work, WorkUnit(unit_id_for(unit), unit, fingerprint))

    # --- reading ------------------------------------------------------------------------------
    def datasets(self) -> list[str]:
        return storage.list_dirs(self.layout.datasets_dir())

    def files(self, dataset_id: str, table: str) -> list[str]:
        """The committed part files of ``table`` (units with a marker only)."""
        assert table in EPISODE_TABLES, table
        return self.ledger(dataset_id).files(table)

    def _concat(self, dataset_id: str, table: str, columns: list[str] | None = None, filters: Any = None) -> pa.Table:
        sid = _SCHEMAS[table]
        parts = [schema.read(u, sid, columns=columns, filters=filters) for u in self.files(dataset_id, table)]
        if not parts:
            empty = schema.load(sid).arrow.empty_table()
            return empty.select(columns) if columns else empty
        return pa.concat_tables(parts)

    def episodes(self, dataset_id: str, columns: list[str] | None = None) -> pa.Table:
        """All committed episode rows of a dataset, sorted by episode_id (stable order)."""
        t = self._concat(
            dataset_id, "episodes", columns if columns is None or "episode_id" in columns else [*columns, "episode_id"]
        )
        t = t.sort_by("episode_id") if len(t) else t
        return t.select(columns) if columns else t

    def steps(self, dataset_id: str, episode_ids: Iterable[str] | None = None) -> pa.Table:
        flt = None if episode_ids is None else pc.field("episode_id").isin(sorted(set(episode_ids)))
        return self._concat(dataset_id, "steps", filters=flt)

    def quarantine(self, dataset_id: str) -> pa.Table:
        return self._concat(dataset_id, "quarantine")

    def episode_steps(self, dataset_id: str, episode_id: str, ingest_unit: str | None = None) -> pa.Table:
        """Steps of one episode, ordered; reads only the episode's own unit part."""
        unit = ingest_unit or self.episode_row(dataset_id, episode_id)["ingest_unit"]
        t = schema.read(self.part_uri(dataset_id, "steps", unit), "step", filters=pc.field("episode_id") == episode_id)
        return t.sort_by("step_index")

    def episode_row(self, dataset_id: str, episode_id: str) -> dict[str, Any]:
        t = self.episodes(dataset_id)
        rows = t.filter(pc.equal(t["episode_id"], episode_id)).to_pylist()
        if not rows:
            raise KeyError(f"{self.dataset_dir(dataset_id)}: no episode '{episode_id}'")
        return rows[0]
