"""Exactly-once output: a unit's label part (and quarantine part) through the engine's marker-last commit.

A commit (:func:`pipeline.engine.commit_unit`) takes the unit's old marker away, writes its label part
(``schema.write``: atomic), its quarantine part when some episode was bad (or removes a stale one), then
publishes the marker listing both (:mod:`pipeline.labeling.labelset`). A unit whose marker is missing or
whose fingerprint differs is redone on the next run and overwrites its own part (the name is fixed by the
unit id), so a kill at any point leaves no visible duplicate and, after a rerun, no gap. ``LabelWriter``
re-reads the manifest before the first commit and refuses a set made by another checkpoint.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import schema, storage
from pipeline.engine import Counts, UnitOutcome, commit_unit
from pipeline.labeling import labelset, manifest
from pipeline.labeling.plan import LabelUnit
from pipeline.layout import StoreLayout

# Test hook: seconds to sleep between a unit's part and its marker (the kill test lands a SIGKILL there).
COMMIT_DELAY_ENV = "VILLAX_LABEL_COMMIT_DELAY_S"
AGREEMENT_KEYS = (
    "transitions",
    "transitions_agree",
    "tokens",
    "tokens_agree",
    "ctx_transitions",
    "ctx_transitions_agree",
)


# schema latent_label 1.1: code_0 ... code_7, each token's code again as a plain int16 column (readers that
# scan per position, the label_codes view, read them instead of unnesting ``codes``; see docs/decisions.md)
CODE_COLUMNS = tuple(f.name for f in schema.load("latent_label").arrow if f.name.removeprefix("code_").isdigit())


def code_columns(codes: np.ndarray, n_tokens: int) -> dict[str, pa.Array]:
    """The per-position columns of ``codes`` (int16, the flat values of n_tokens codes per label): code_j =
    token j's code for j < n_tokens, NULL beyond; all NULL when n_tokens exceeds the columns (readers then
    use ``codes``)."""
    m = len(codes) // n_tokens if n_tokens else 0
    v = np.asarray(codes, np.int16).reshape(m, n_tokens) if n_tokens <= len(CODE_COLUMNS) else None
    return {
        name: pa.array(v[:, j]) if v is not None and j < n_tokens else pa.nulls(m, pa.int16())
        for j, name in enumerate(CODE_COLUMNS)
    }


def _list(values: np.ndarray, width: int, typ: pa.DataType) -> pa.Array:
    n = len(values) // width if width else 0
    offsets = pa.array(np.arange(n + 1, dtype=np.int32) * width)
    return pa.ListArray.from_arrays(offsets, pa.array(values, type=typ))


class UnitBuffer:
    """Outputs of one unit as they arrive from the actors; complete when every eligible row is accounted for."""

    def __init__(self, unit: LabelUnit):
        self.unit = unit
        self.parts: list[pa.RecordBatch | pa.Table] = []
        self.labeled = 0
        self.quarantined = 0
        self.bad: dict[str, dict[str, Any]] = {}  # episode_id -> quarantine row
        self.chk = np.zeros(6, np.int64)

    def add(self, rows: pa.Table) -> tuple[int, int]:
        """Add actor output rows of this unit; returns (transitions accounted for, of which labelled)."""
        n = ok_n = 0
        for r in rows.select(["episode_id", "status", "reason", "message", "source_uri", "transitions"]).to_pylist():
            n += r["transitions"]
            if r["status"] == "ok":
                self.labeled += r["transitions"]
                ok_n += r["transitions"]
            else:
                self.quarantined += r["transitions"]
                self.bad.setdefault(
                    r["episode_id"],
                    dict(
                        dataset_id=self.unit.dataset_id,
                        stage="label",
                        unit=self.unit.unit_id,
                        source_uri=r["source_uri"] or "",
                        episode=r["episode_id"],
                        reason=r["reason"],
                        message=r["message"],
                    ),
                )
        ok = rows.filter(pc.equal(rows["status"], "ok"))
        if len(ok):
            self.parts.append(ok)
        chk_cols = [
            "chk_transitions",
            "chk_transitions_agree",
            "chk_tokens",
            "chk_tokens_agree",
            "chk_ctx_transitions",
            "chk_ctx_transitions_agree",
        ]
        self.chk += np.array([pc.sum(rows[c]).as_py() or 0 for c in chk_cols], np.int64)
        return n, ok_n

    @property
    def complete(self) -> bool:
        return self.labeled + self.quarantined >= self.unit.eligible


def label_table(buf: UnitBuffer, label_set: str, ckpt_hash: str, n_tokens: int, dim: int) -> pa.Table:
    """Actor outputs -> rows of schema latent_label, sorted by (episode_id, segment_index, t)."""
    unit = buf.unit
    if not buf.parts:
        return schema.load("latent_label").arrow.empty_table()
    out = pa.concat_tables([p if isinstance(p, pa.Table) else pa.Table.from_batches([p]) for p in buf.parts])
    counts = np.asarray(pc.list_value_length(out["t"]).to_numpy(zero_copy_only=False), np.int64)
    rep = np.repeat(np.arange(len(out)), counts)
    t = np.asarray(pc.list_flatten(out["t"]).to_numpy(), np.int64)
    stride = np.asarray(out["stride"].to_numpy(), np.int64)[rep]
    total = len(t)
    codes = np.asarray(pc.list_flatten(out["codes"]).to_numpy(), np.int16)
    cols: dict[str, Any] = dict(
        label_set=pa.array([label_set] * total, pa.string()),
        dataset_id=pa.array([unit.dataset_id] * total, pa.string()),
        episode_id=pc.take(out["episode_id"], pa.array(rep)),
        segment_index=pc.take(out["segment_index"], pa.array(rep)),
        t=pa.array(t),
        t_next=pa.array(t + stride),
        stride=pa.array(stride.astype(np.int32)),
        phase=pc.take(out["phase"], pa.array(rep)),
        codes=_list(codes, n_tokens, pa.int16()),
        checkpoint_hash=pa.array([ckpt_hash] * total, pa.string()),
        unit=pa.array([unit.unit_id] * total, pa.string()),
        **code_columns(codes, n_tokens),
    )
    for name in ("code_vectors", "tokens"):
        if out[name].null_count < len(out):
            vals = np.asarray(pc.list_flatten(out[name]).to_numpy(), np.float32)
            cols[name] = _list(vals, dim, pa.float32())
    table = pa.table(cols)
    return table.sort_by([("episode_id", "ascending"), ("segment_index", "ascending"), ("t", "ascending")])


class LabelWriter:
    """Commits units of one label set as their buffers complete (in the driver)."""

    def __init__(self, root: str, label_set: str, ckpt_hash: str, mode: str, n_tokens: int, dim: int):
        self.root, self.label_set, self.ckpt_hash, self.mode = root, label_set, ckpt_hash, mode
        self.n_tokens, self.dim = n_tokens, dim
        self.layout = StoreLayout(root)
        self.ledger = labelset.ledger(root, label_set)
        self._checked = False
        self._delay = float(os.environ.get(COMMIT_DELAY_ENV, "0") or 0)

    def _check_owner(self) -> None:
        m = manifest.read(self.root, self.label_set)
        if m is None:
            raise RuntimeError(
                f"{self.layout.label_manifest(self.label_set)}: missing; the manifest is written before any label"
            )
        manifest.check_compatible(m, self.ckpt_hash, self.mode, self.root, self.label_set)
        self._checked = True

    def commit(self, buf: UnitBuffer) -> dict[str, Any]:
        """begin -> write the parts -> publish the marker; returns the marker."""
        if not self._checked:
            self._check_owner()
        return commit_unit(self.ledger, lambda _: self._write(buf), buf.unit.work_unit())

    def _write(self, buf: UnitBuffer) -> UnitOutcome:
        unit = buf.unit
        table = label_table(buf, self.label_set, self.ckpt_hash, self.n_tokens, self.dim)
        if len(table) != buf.labeled:
            raise AssertionError(f"unit {unit.key}: {len(table)} rows for {buf.labeled} labelled transitions")
        if len(table):  # no duplicate (episode, segment, t) inside a unit
            ep = table["episode_id"].to_numpy(zero_copy_only=False)
            if len(set(zip(ep.tolist(), np.asarray(table["t"].to_numpy()).tolist()))) != len(table):
                raise AssertionError(f"unit {unit.key}: duplicate (episode_id, t) rows")
        part = self.layout.label_part(self.label_set, unit.dataset_id, unit.unit_id)
        schema.write(table, part, "latent_label")
        files = {labelset.LABELS: [part]}
        q_uri = self.layout.label_quarantine(self.label_set, unit.unit_id)
        qrows = [buf.bad[e] for e in sorted(buf.bad)]
        if qrows:
            schema.write(schema.table_from_rows(qrows, "quarantine", q_uri), q_uri, "quarantine")
            files[labelset.QUARANTINE] = [q_uri]
        else:
            storage.delete(q_uri)  # of an earlier attempt of this unit: not listed, but nobody should find it
        if self._delay:
            time.sleep(self._delay)
        details = dict(
            dataset_id=unit.dataset_id,
            group=unit.group,
            phase=unit.phase,
            stride=unit.stride,
            checkpoint_hash=self.ckpt_hash,
            mode=self.mode,
            sequences=len(unit.sequences),
            episodes=len(unit.episodes),
            quarantined_episodes=len(qrows),
            reasons=_reasons(qrows),
            agreement=dict(zip(AGREEMENT_KEYS, buf.chk.tolist())),
        )
        return UnitOutcome(
            files=files,
            counts=Counts(read=unit.eligible, written=buf.labeled, quarantined=buf.quarantined),
            details=details,
            items=buf.labeled,
        )


def _reasons(rows: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in rows:
        out[r["reason"]] = out.get(r["reason"], 0) + 1
    return out
