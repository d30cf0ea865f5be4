"""The quality stage's committed outputs: per-unit parts behind markers, and the dataset's record.

    <root>/quality/<dataset>/scores/part-<unit>.parquet      schema quality: every episode, kept ones too
    <root>/quality/<dataset>/segments/part-<unit>.parquet    schema segment: kept [start_step, end_step)
    <root>/quality/<dataset>/_units/<unit>.json              decide-pass markers (pipeline/engine/ledger.py)
    <root>/quality/<dataset>/_done.json                      the dataset's record, written last

(paths from :class:`pipeline.layout.StoreLayout`). Readers take a table's files from the decide-pass
markers, never from a directory listing, and only once ``_done.json`` is there: a half-written or
stale result is never read as if it were complete, on a local disk as on an object store.
"""

from __future__ import annotations

import json
from typing import Any

import pyarrow as pa

from pipeline import schema, storage
from pipeline.engine import Counts, UnitLedger, UnitOutcome, WorkUnit, commit_unit
from pipeline.errors import VillaxError
from pipeline.fingerprint import stable_id
from pipeline.layout import QUALITY_TABLES, StoreLayout

SCHEMAS = {"scores": "quality", "segments": "segment"}
# Stamped into every record: a ``_done.json`` of another format (written before parts were committed
# through markers) does not count as a completed run, so its dataset is never read as complete but empty.
RESULTS_FORMAT = 2


def decide_ledger(root: str, dataset_id: str) -> UnitLedger:
    """Markers of the decide pass: they list each unit's scores and segments parts."""
    layout = StoreLayout(root)
    return UnitLedger(layout.quality_units(dataset_id), base=layout.quality_dir(dataset_id))


def measure_ledger(root: str, dataset_id: str) -> UnitLedger:
    """Markers of the measure pass: each lists its unit's measurement part and holds its fingerprint."""
    return UnitLedger(StoreLayout(root).measure_units(dataset_id))


# ---- writing --------------------------------------------------------------------------------------------
def write_parts(
    root: str, dataset_id: str, unit_id: str, scores: list[dict[str, Any]], segments: list[dict[str, Any]]
) -> dict[str, list[str]]:
    """Write one decide unit's two parts (each atomically; empty ones too, so no older part survives).
    Returns the files by table, for the unit's marker."""
    layout = StoreLayout(root)
    files: dict[str, list[str]] = {}
    for table, rows in (("scores", scores), ("segments", segments)):
        uri = layout.quality_part(table, dataset_id, unit_id)
        schema.write(schema.table_from_rows(rows, SCHEMAS[table], uri), uri, SCHEMAS[table])
        files[table] = [uri]
    return files


def commit_result(
    root: str,
    dataset_id: str,
    unit_key: str,
    scores: list[dict[str, Any]],
    segments: list[dict[str, Any]],
    fingerprint: str = "",
) -> dict[str, Any]:
    """Write one unit's parts, then its marker, in this process (test stores and tools that assemble
    results themselves; the stage's units do the same through :func:`pipeline.engine.run_units`)."""
    unit = WorkUnit(stable_id(unit_key), unit_key, fingerprint)
    kept = sum(1 for r in scores if r["decision"] != "drop")

    def work(_: WorkUnit) -> UnitOutcome:
        files = write_parts(root, dataset_id, unit.id, scores, segments)
        return UnitOutcome(
            files=files, counts=Counts(read=len(scores), written=kept, dropped=len(scores) - kept), items=len(scores)
        )

    return commit_unit(decide_ledger(root, dataset_id), work, unit)


def write_done(root: str, dataset_id: str, record: dict[str, Any]) -> None:
    """The dataset's record (fingerprint, settings, counts per decision and reason): written last."""
    doc = {**record, "results_format": RESULTS_FORMAT}
    storage.write_text(StoreLayout(root).quality_done(dataset_id), json.dumps(doc, sort_keys=True, indent=1))


def clear_done(root: str, dataset_id: str) -> None:
    """Take the record away before a rerun rewrites units: readers then see no completed run."""
    storage.delete(StoreLayout(root).quality_done(dataset_id))


# ---- reading --------------------------------------------------------------------------------------------
def done_record(root: str, dataset_id: str) -> dict[str, Any] | None:
    """The record of the dataset's last finished quality run (None if never finished, or finished by a
    version that wrote another results format)."""
    try:
        rec = json.loads(storage.read_text(StoreLayout(root).quality_done(dataset_id)))
    except FileNotFoundError:
        return None
    return rec if isinstance(rec, dict) and rec.get("results_format") == RESULTS_FORMAT else None


def datasets(root: str) -> list[str]:
    """Datasets with a completed quality run under ``root``."""
    return [d for d in storage.list_dirs(StoreLayout(root).quality_root()) if done_record(root, d) is not None]


def _require_done(root: str, dataset_id: str) -> dict[str, Any]:
    rec = done_record(root, dataset_id)
    if rec is None:
        raise VillaxError(
            f"{StoreLayout(root).quality_dir(dataset_id)}: no completed quality run for dataset "
            f"'{dataset_id}' (run: villax quality --datasets {dataset_id} --root {root})"
        )
    return rec


def files(root: str, dataset_id: str, table: str) -> list[str]:
    """URIs of ``table``'s committed part files (``scores`` or ``segments``) of a completed run."""
    assert table in QUALITY_TABLES, table
    _require_done(root, dataset_id)
    return decide_ledger(root, dataset_id).files(table)


def _concat(uris: list[str], schema_id: str) -> pa.Table:
    parts = [schema.read(u, schema_id) for u in uris]
    return pa.concat_tables(parts) if parts else schema.load(schema_id).arrow.empty_table()


def kept_segments(root: str, dataset_id: str) -> pa.Table:
    """Every kept segment ``[start_step, end_step)`` (schema segment), sorted by episode_id, segment_index."""
    t = _concat(files(root, dataset_id, "segments"), "segment")
    return t.sort_by([("episode_id", "ascending"), ("segment_index", "ascending")]) if len(t) else t


def quality_table(root: str, dataset_id: str) -> pa.Table:
    """One row per episode (kept ones too) with metrics, decision and reason (schema quality), sorted by episode_id."""
    t = _concat(files(root, dataset_id, "scores"), "quality")
    return t.sort_by("episode_id") if len(t) else t
