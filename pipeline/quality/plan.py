"""The quality stage's work units and what each pass's outputs depend on (their fingerprints).

A *unit* is a group of at most ``episodes_per_unit`` episodes of one ingest unit (sorted by episode_id);
its id is ``stable_id("<ingest_unit>#<k>")``. Both passes use the same units: a unit owns one part of
each of its tables (measurements; scores and segments), named by its id, so a rerun overwrites instead
of duplicating. A unit carries its episode rows as Arrow IPC bytes (compact in the driver, one small
payload per Ray task) and the committed step parts of its ingest unit (from the ingest unit's marker).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline import __version__
from pipeline.fingerprint import fingerprint, stable_id
from pipeline.quality.config import Resolved
from pipeline.quality.decide import DECIDE_VERSION

# the episode columns the passes read
EPISODE_COLUMNS = [
    "dataset_id",
    "episode_id",
    "kind",
    "num_steps",
    "control_hz",
    "fps",
    "language",
    "videos",
    "has_state",
    "has_action",
    "state_dim",
    "action_dim",
    "ingest_unit",
    "source_key",
]


@dataclass(frozen=True)
class QualityUnit:
    """One unit of both passes (see the module docstring); ``content`` fingerprints its episode rows."""

    id: str
    key: str
    ingest_unit: str
    offset: int
    length: int
    content: str


def plan_units(episodes: pa.Table, per_unit: int) -> tuple[pa.Table, list[QualityUnit]]:
    """Group episodes by ingest unit, chunk each (sorted by episode_id) into units of <= per_unit.

    Returns the sorted episode table and the units; rows are materialised only per unit
    (:func:`unit_rows`, :func:`unit_ipc`), so the driver holds the episode table in Arrow form."""
    t = episodes.select([c for c in EPISODE_COLUMNS if c in episodes.column_names])
    t = t.sort_by([("ingest_unit", "ascending"), ("episode_id", "ascending")])
    iu = t["ingest_unit"].to_numpy(zero_copy_only=False)
    units: list[QualityUnit] = []
    if not len(t):
        return t, units
    bounds = np.flatnonzero(np.r_[True, iu[1:] != iu[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        for k, start in enumerate(range(int(a), int(b), per_unit)):
            stop = min(int(b), start + per_unit)
            key = f"{iu[a]}#{k}"
            units.append(
                QualityUnit(
                    stable_id(key),
                    key,
                    str(iu[a]),
                    start,
                    stop - start,
                    fingerprint(t.slice(start, stop - start).to_pylist()),
                )
            )
    return t, units


def unit_rows(table: pa.Table, unit: QualityUnit) -> list[dict[str, Any]]:
    return table.slice(unit.offset, unit.length).to_pylist()


def unit_ipc(table: pa.Table, unit: QualityUnit) -> bytes:
    """The unit's episode rows as Arrow IPC stream bytes (only its slice's buffers)."""
    sink = pa.BufferOutputStream()
    part = table.slice(unit.offset, unit.length).combine_chunks()
    with pa.ipc.new_stream(sink, part.schema) as w:
        w.write_table(part)
    return sink.getvalue().to_pybytes()


def rows_of(ipc: bytes) -> list[dict[str, Any]]:
    return pa.ipc.open_stream(ipc).read_all().to_pylist()


# ---- fingerprints -------------------------------------------------------------------------------------
def settings_fingerprint(res: Resolved) -> str:
    """What the decisions depend on besides the data: measurement settings, thresholds, rules, code."""
    return fingerprint(
        {
            "analysis": res.analysis_fingerprint(),
            "thresholds": res.thresholds.model_dump(),
            "decide": DECIDE_VERSION,
            "code": __version__,
        }
    )


def measure_fingerprint(res: Resolved, unit: QualityUnit) -> str:
    return fingerprint("quality.measure", res.analysis_fingerprint(), unit.content)


def decide_fingerprint(res: Resolved, context_hash: str, unit: QualityUnit, measured: str) -> str:
    """``measured``: the digest of the unit's measurement part, so new measurements are decided again."""
    return fingerprint("quality.decide", settings_fingerprint(res), context_hash, unit.content, measured)


def dataset_fingerprint(res: Resolved, requires_language: bool, units: list[QualityUnit], stride: int = 1) -> str:
    """The whole dataset's result (``_done.json``): a matching record skips the dataset."""
    return fingerprint(settings_fingerprint(res), requires_language, stride, [(u.id, u.content) for u in units])
