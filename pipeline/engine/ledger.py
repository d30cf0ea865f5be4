"""Completion markers: the one commit protocol, safe on local disks and on object stores.

A scope (one dataset's ingest, one label set, one mixture's shards, one DAG) keeps a marker per unit in
its ``_units/`` folder. Committing a unit is, in this order:

1. :meth:`UnitLedger.begin` deletes the unit's old marker, so from here on no reader counts the unit;
2. the worker writes the unit's files, each atomically, under names the unit owns;
3. :meth:`UnitLedger.publish` writes the marker, last: the unit's fingerprint, its counts and every
   file it owns with its size.

Readers take a table's files from the markers (:meth:`UnitLedger.files`), never from a directory listing,
so a half-written unit (files written, no marker) is invisible on a file system without atomic rename,
and a unit being redone is absent rather than half old, half new. A kill anywhere leaves at worst a unit
without a marker, which the next run redoes, overwriting its own files: no duplicates, no gaps.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any

from pipeline import faults, storage
from pipeline.engine.units import Counts, UnitOutcome, WorkUnit
from pipeline.layout import scope_kind, unit_id_of

MARKER_VERSION = 2
_READ_THREADS = 16  # markers are small: reading them is latency-bound on object stores


class UnitLedger:
    """The markers of one scope. ``base`` is the scope's folder; file paths in markers are relative to it."""

    def __init__(self, units_dir: str, base: str | None = None):
        self.units_dir = units_dir.rstrip("/")
        self.base = (base or storage.parent(self.units_dir)).rstrip("/")

    # ---- paths
    def marker_uri(self, unit_id: str) -> str:
        return storage.join(self.units_dir, f"{unit_id}.json")

    def _rel(self, uri: str) -> str:
        prefix = self.base + "/"
        return uri[len(prefix) :] if uri.startswith(prefix) else uri

    def resolve(self, rel: str) -> str:
        return rel if storage.is_remote(rel) or rel.startswith("/") else storage.join(self.base, rel)

    # ---- reading
    def read(self, unit_id: str) -> dict[str, Any] | None:
        uri = self.marker_uri(unit_id)
        try:
            doc = json.loads(storage.read_text(uri))
        except FileNotFoundError:
            return None
        except json.JSONDecodeError:  # cannot come from our writes (atomic); treat as not complete
            return None
        return doc if doc.get("marker_version") == MARKER_VERSION else None

    def markers(self, unit_ids: Iterable[str] | None = None) -> dict[str, dict[str, Any]]:
        """Markers by unit id: of ``unit_ids`` (absent ones left out), or of every unit in the scope.

        One listing of the folder first (a LIST per 1000 markers on an object store), then one read per
        marker that exists: asking for a unit that never ran costs nothing."""
        present = {unit_id_of(u) for u in storage.list_files(self.units_dir, ".json")}
        ids = sorted(present if unit_ids is None else present.intersection(unit_ids))
        if not ids:
            return {}
        with ThreadPoolExecutor(min(_READ_THREADS, len(ids))) as pool:
            docs = list(pool.map(self.read, ids))
        return {i: d for i, d in zip(ids, docs) if d is not None}

    def current(self, unit: WorkUnit) -> dict[str, Any] | None:
        """The unit's marker if it is complete for this fingerprint, else None."""
        m = self.read(unit.id)
        return m if m is not None and m.get("fingerprint") == unit.fingerprint else None

    def files(self, table: str, markers: dict[str, dict[str, Any]] | None = None) -> list[str]:
        """URIs of ``table``'s committed files in the scope, in unit-id order."""
        ms = self.markers() if markers is None else markers
        out: list[str] = []
        for uid in sorted(ms):
            out.extend(self.resolve(f["path"]) for f in ms[uid].get("files", {}).get(table, []))
        return out

    # ---- writing
    def begin(self, unit: WorkUnit) -> None:
        """Take the unit out of what readers see before its files are rewritten."""
        storage.delete(self.marker_uri(unit.id))

    def publish(self, unit: WorkUnit, outcome: UnitOutcome, sizes: bool = True) -> dict[str, Any]:
        """Write the unit's marker (last): its files with their sizes, counts and details."""

        def size_of(uri: str) -> int | None:
            return outcome.sizes[uri] if uri in outcome.sizes else (storage.size(uri) if sizes else None)

        files = {
            table: [dict(path=self._rel(u), size=size_of(u)) for u in uris]
            for table, uris in sorted(outcome.files.items())
        }
        missing = [f["path"] for fs in files.values() for f in fs if sizes and f["size"] is None]
        if missing:
            raise AssertionError(
                f"{self.units_dir}: unit {unit.key}: files not written before the marker: {missing[:3]}"
            )
        marker = dict(
            marker_version=MARKER_VERSION,
            unit_id=unit.id,
            key=unit.key,
            fingerprint=unit.fingerprint,
            counts=outcome.counts.to_dict(),
            items=outcome.items,
            files=files,
            details=outcome.details,
            committed_at=datetime.now(UTC).isoformat(timespec="seconds"),
        )
        kind = scope_kind(self.units_dir)
        faults.point(f"marker.{kind}.before")  # the unit's files are all written, its marker is not
        storage.write_text(self.marker_uri(unit.id), json.dumps(marker, sort_keys=True, default=str))
        faults.point(f"marker.{kind}.after")  # committed; the caller has not heard of it yet
        return marker

    def prune(self, keep: set[str], markers: dict[str, dict[str, Any]] | None = None) -> int:
        """Delete the markers, then the files, of units not in ``keep`` (a plan that no longer has them).

        A file that a kept unit lists too (a source video several units reference) stays."""
        ms = self.markers() if markers is None else markers
        kept_files = {
            f["path"] for uid, m in ms.items() if uid in keep for fs in m.get("files", {}).values() for f in fs
        }
        n = 0
        for uid, m in sorted(ms.items()):
            if uid in keep:
                continue
            storage.delete(self.marker_uri(uid))
            for fs in m.get("files", {}).values():
                for f in fs:
                    if f["path"] not in kept_files:
                        storage.delete(self.resolve(f["path"]))
            n += 1
        return n


def counts_of(markers: Iterable[dict[str, Any]]) -> Counts:
    total = Counts()
    for m in markers:
        total = total + Counts.from_dict(m.get("counts", {}))
    return total
