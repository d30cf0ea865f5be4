"""Pass 1: decode each episode once at the analysis size and measure it (one work unit per group of episodes).

Streams frames (:func:`pipeline.video.iter_frames`, local paths and object-store URIs alike): one
decoded frame in memory at a time, whatever the episode length. Each unit writes one measurement part
(per-frame measurements, perceptual hashes, small samples of the low-dimensional data); its marker
(:mod:`pipeline.engine.ledger`) holds the unit's fingerprint, so a rerun skips units whose settings
and episodes are unchanged.

Bad data vs. broken infrastructure: a video that was read but cannot be decoded is recorded in the
episode's ``error`` (the decide pass drops it as ``undecodable``); a storage failure (a video or a step
part that cannot be *downloaded*, :func:`pipeline.storage.is_infrastructure`) raises and fails the unit.
"""

from __future__ import annotations

import io
import time
import traceback
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline import faults, schema, storage, video
from pipeline import frames as F
from pipeline.engine import Counts, UnitOutcome, WorkUnit
from pipeline.errors import BadInput, SchemaError
from pipeline.fingerprint import bytes_digest
from pipeline.layout import StoreLayout
from pipeline.quality import metrics as M
from pipeline.quality.config import Analysis
from pipeline.quality.plan import rows_of
from pipeline.quality.scorer import FrameScorer

STATE_SIG_POINTS = 4
SCORE_BATCH = 16  # downscaled frames handed from the decoding thread to the scoring one at a time (~16 x 60 kB)

MEASURE_SCHEMA = pa.schema(
    [
        pa.field("episode_id", pa.string(), nullable=False),
        pa.field("num_steps", pa.int64()),
        pa.field("num_frames", pa.int64()),
        pa.field("width", pa.int32()),
        pa.field("height", pa.int32()),
        pa.field("error", pa.string()),
        pa.field("decode_s", pa.float64()),
    ]
    + [pa.field(k, pa.list_(pa.float32())) for k in M.FRAME_FIELDS]
    + [
        pa.field("cuts", pa.list_(pa.int64())),
        pa.field("hash_pos", pa.list_(pa.int64())),
        pa.field("hashes", pa.list_(pa.int64())),
        pa.field("nonfinite_count", pa.int64()),
        pa.field("state_sample", pa.list_(pa.list_(pa.float32()))),
        pa.field("action_sample", pa.list_(pa.list_(pa.float32()))),
        pa.field("state_sig", pa.list_(pa.list_(pa.float32()))),
    ]
)

LowDim = tuple[np.ndarray | None, np.ndarray | None]


# --- low-dimensional data of a unit -----------------------------------------------------------------
def _matrix(col: pa.ChunkedArray | pa.Array) -> np.ndarray | None:
    """list<float32> column -> float32 [T, D] (None when every row is null; null rows become NaN)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if len(arr) == 0 or arr.null_count == len(arr):
        return None
    if arr.null_count == 0:
        lens = np.diff(arr.offsets.to_numpy())
        if len(lens) and (lens == lens[0]).all():
            return arr.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(arr), int(lens[0]))
    rows = arr.to_pylist()
    d = max((len(r) for r in rows if r is not None), default=0)
    out = np.full((len(rows), d), np.nan, np.float32)
    for i, r in enumerate(rows):
        if r is not None:
            out[i, : len(r)] = np.asarray([np.nan if v is None else v for v in r], np.float32)
    return out


def read_lowdim(step_parts: list[str], episode_ids: list[str]) -> dict[str, LowDim]:
    """episode_id -> (states [T, Ds] | None, actions [T, Da] | None), from the ingest unit's committed step
    parts (one filtered read each: only the unit's episodes, only four columns)."""
    if not episode_ids or not step_parts:
        return {}
    flt = pc.field("episode_id").isin(sorted(set(episode_ids)))
    cols = ["episode_id", "step_index", "state", "action"]
    t = pa.concat_tables([schema.read(u, "step", columns=cols, filters=flt) for u in step_parts])
    if not len(t):
        return {}
    t = t.sort_by([("episode_id", "ascending"), ("step_index", "ascending")])
    eids = t["episode_id"].to_numpy(zero_copy_only=False)
    out = {}
    bounds = np.flatnonzero(np.r_[True, eids[1:] != eids[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        sl = t.slice(int(a), int(b - a))
        out[str(eids[a])] = (_matrix(sl["state"]), _matrix(sl["action"]))
    return out


def _rows(x: np.ndarray | None, positions: list[int]) -> list[list[float]] | None:
    if x is None or not len(x):
        return None
    return x[[p for p in positions if p < len(x)]].astype(np.float32).tolist()


# --- one episode --------------------------------------------------------------------------------------
def _lowdim_record(lowdim: LowDim, analysis: Analysis) -> dict[str, Any]:
    states, actions = lowdim
    pos = M.hash_positions(
        len(states) if states is not None else (len(actions) if actions is not None else 0), analysis.lowdim_sample_rows
    )
    sig = _rows(states, M.hash_positions(len(states), STATE_SIG_POINTS)) if states is not None else None
    return dict(
        nonfinite_count=M.nonfinite_count(states) + M.nonfinite_count(actions),
        state_sample=_rows(states, pos),
        action_sample=_rows(actions, pos),
        state_sig=sig,
    )


def _score_video(ep: dict[str, Any], analysis: Analysis, scorer: FrameScorer) -> None:
    """Stream the episode's video into ``scorer``: downscaled at once, scored in small batches (the
    decoder and the metrics then take turns on warm caches instead of evicting each other per frame).

    In this thread: decoding in a second one was faster where a core is free, but a fetch that the
    object store never answers then outlived the stage's lease (the fault suite's outage test) instead
    of failing with the storage error."""
    n = int(ep["num_steps"])
    ref = F.video_ref(ep, analysis.camera)
    hw = None
    buf: list[np.ndarray] = []
    try:
        with video.iter_frames(ref["uri"], start_s=float(ref["start_s"]), end_s=ref["end_s"]) as stream:
            for i, frame in stream:
                if i >= n:
                    break
                if hw is None:
                    scorer.set_native_size(frame.shape[0], frame.shape[1])
                    hw = scorer.analysis_hw
                buf.append(M.downscale(frame, hw))
                if len(buf) == SCORE_BATCH:
                    batch, buf = buf, []  # a scoring failure leaves nothing to score twice below
                    for f in batch:
                        scorer.add(f)
    finally:
        for f in buf:  # frames decoded before a decoding error are scored too
            scorer.add(f)


def measure_episode(ep: dict[str, Any], analysis: Analysis, lowdim: LowDim = (None, None)) -> dict[str, Any]:
    """The pass-1 record of one episode (a row of the measurement table).

    A decode failure is recorded in ``error``; a storage failure raises (it says nothing about the data)."""
    faults.point("quality.episode")  # the measure pass is part-way through a unit
    rec: dict[str, Any] = dict(
        episode_id=ep["episode_id"],
        num_steps=int(ep["num_steps"]),
        num_frames=0,
        width=None,
        height=None,
        error=None,
        decode_s=None,
        cuts=None,
        hash_pos=[],
        hashes=[],
    )
    rec.update(_lowdim_record(lowdim, analysis))
    t0 = time.perf_counter()
    scorer = FrameScorer(int(ep["num_steps"]), float(ep.get("fps") or ep.get("control_hz") or 30.0), analysis)
    try:
        _score_video(ep, analysis, scorer)
    except BadInput as exc:
        rec["error"] = f"{exc.reason}: {exc.message}"
    except Exception as exc:
        if storage.is_infrastructure(exc):
            raise
        # a decoder bug must not stop the run; it is recorded and the episode dropped
        rec["error"] = f"unexpected: {type(exc).__name__}: {exc} | {traceback.format_exc(limit=2).splitlines()[-1]}"
    s = scorer.finish()
    rec["decode_s"] = time.perf_counter() - t0
    rec.update(
        num_frames=s.num_frames,
        width=s.width or None,
        height=s.height or None,
        cuts=s.cuts,
        hash_pos=s.hash_positions,
        hashes=s.hashes,
    )
    for k in M.FRAME_FIELDS:
        rec[k] = s.frames[k]
    return rec


def measure_table(records: list[dict[str, Any]]) -> pa.Table:
    cols = {}
    for f in MEASURE_SCHEMA:
        vals = [r.get(f.name) for r in records]
        if f.name in M.FRAME_FIELDS:
            cols[f.name] = pa.array([np.asarray(v, np.float32) for v in vals], type=f.type)
        else:
            cols[f.name] = pa.array(vals, type=f.type)
    return pa.Table.from_pydict(cols, schema=MEASURE_SCHEMA)


def parquet_bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def measure_digest(table: pa.Table) -> str:
    """The measurements' content hash, timings left out: measuring the same episodes again gives the same."""
    return bytes_digest(parquet_bytes(table.drop_columns(["decode_s"])))


@dataclass(frozen=True)
class MeasureWork:
    """The measure pass of one unit, shipped to a Ray task: decode and measure its episodes, write its part.

    ``unit.payload``: ``episodes`` (Arrow IPC bytes of the unit's episode rows) and ``steps`` (the
    committed step parts of its ingest unit). The marker's details carry ``digest``, the measurement
    part's content hash, which the decide pass's fingerprint includes."""

    root: str
    dataset_id: str
    analysis_json: str

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        analysis = Analysis.model_validate_json(self.analysis_json)
        t0 = time.perf_counter()
        episodes = rows_of(unit.payload["episodes"])
        need = [e["episode_id"] for e in episodes if e.get("has_state") or e.get("has_action")]
        lowdim = read_lowdim(unit.payload["steps"], need) if need else {}
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # tiny frames: cv2's thread pool costs more than it saves, and tasks run side by side
        try:
            records = [measure_episode(ep, analysis, lowdim.get(ep["episode_id"], (None, None))) for ep in episodes]
        finally:
            cv2.setNumThreads(threads)
        table = measure_table(records)
        data = parquet_bytes(table)
        uri = StoreLayout(self.root).measure_part(self.dataset_id, unit.id)
        storage.write_bytes(uri, data)  # complete in memory first: one PUT, never a half-written part
        frames = int(sum(r["num_frames"] for r in records))
        details = dict(
            ingest_unit=unit.payload["ingest_unit"],
            digest=measure_digest(table),
            frames=frames,
            errors=sum(1 for r in records if r["error"]),
            seconds=time.perf_counter() - t0,
        )
        return UnitOutcome(
            files={"measure": [uri]},
            counts=Counts(read=len(records), written=len(records)),
            details=details,
            items=frames,
        )


def read_measure(uri: str, columns: list[str] | None = None) -> pa.Table:
    """A measurement part (StorageError when it cannot be fetched, SchemaError when it cannot be read).

    Parts are small (tens of bytes per frame): fetched whole in one GET rather than as a footer and
    column chunks, which costs several requests each on an object store."""
    data = storage.read_bytes(uri)
    try:
        return pq.read_table(pa.BufferReader(data), columns=columns)
    except (OSError, pa.ArrowInvalid) as exc:
        raise SchemaError(uri, None, f"cannot read quality measurements: {exc}") from None


def record_from_row(row: dict[str, Any]) -> dict[str, Any]:
    """A measurement row (as read back) -> the ``scan`` dict :func:`pipeline.quality.decide.decide_episode` expects."""
    frames = {k: np.asarray(row[k] if row.get(k) is not None else [], np.float32) for k in M.FRAME_FIELDS}
    return dict(
        num_frames=row["num_frames"],
        width=row["width"],
        height=row["height"],
        error=row["error"],
        cuts=row["cuts"],
        nonfinite_count=row["nonfinite_count"],
        frames=frames,
    )
