"""Per-dataset clip index: every clip of d_t frames at stride K that fits inside one kept segment.

A clip starting at step t0 shows frames t0, t0+K, ..., t0+(d_t-1)K and carries the native-rate
states of steps t0 ... t0+(d_t-1)K ((d_t-1)K+1 rows) and the actions of steps t0 ... t0+(d_t-1)K-1
((d_t-1)K rows): for transition j the proprio-FDM targets q_{t+1..t+K} and a_{t..t+K-1}, t = t0+jK.
Clip starts are ``hop`` steps apart inside a segment (default: the clip span (d_t-1)K, so no
transition is repeated).

The index depends only on (kept segments, episode lengths, K, d_t, hop), so it is cached in the
mixture folder (``MixtureLayout.clip_index``: ``clip_index/<dataset_id>-<fp>.parquet``) and reused by
every edit that keeps those.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import schema, storage
from pipeline.errors import VillaxError
from pipeline.fingerprint import fingerprint
from pipeline.layout import MixtureLayout
from pipeline.quality import kept_segments

CLIP_INDEX_VERSION = "1"
_VERSION_KEY, _REPORT_KEY = b"villax.clip_index_version", b"villax.report"
CLIP_SCHEMA = pa.schema(
    [
        pa.field("dataset_id", pa.string(), nullable=False),
        pa.field("episode_id", pa.string(), nullable=False),
        pa.field("segment_index", pa.int32(), nullable=False),
        pa.field("t0", pa.int64(), nullable=False),
    ]
)


@dataclass(frozen=True)
class ClipParams:
    clip_frames: int  # d_t
    stride: int  # K
    hop: int | None = None

    @property
    def span(self) -> int:
        """Native steps a clip covers: (d_t-1)K + 1."""
        return (self.clip_frames - 1) * self.stride + 1

    @property
    def step(self) -> int:
        return self.hop or (self.clip_frames - 1) * self.stride


@dataclass
class SegmentSource:
    """Kept segments of one dataset, or why there are none (``table`` None: no completed quality run)."""

    table: pa.Table | None
    note: str = ""


@dataclass
class ClipIndex:
    dataset_id: str
    table: pa.Table
    uri: str
    fingerprint: str
    segments_fingerprint: str
    reused: bool
    report: dict[str, Any] = field(default_factory=dict)


def load_segments(root: str, dataset_id: str, episodes: pa.Table, source: str = "quality") -> SegmentSource:
    """Kept segments from the quality stage (:func:`pipeline.quality.kept_segments`), or one whole
    segment per stored episode with ``source='whole_episodes'``. A storage failure propagates: it says
    nothing about the dataset."""
    if source == "whole_episodes":
        n = len(episodes)
        t = pa.table(
            {
                "dataset_id": pa.array([dataset_id] * n, pa.string()),
                "episode_id": episodes["episode_id"],
                "segment_index": pa.array(np.zeros(n, np.int32)),
                "start_step": pa.array(np.zeros(n, np.int64)),
                "end_step": episodes["num_steps"].cast(pa.int64()),
                "reason": pa.array(["whole"] * n, pa.string()),
            }
        )
        return SegmentSource(schema.validate(t, "segment", "whole_episodes"))
    try:
        return SegmentSource(kept_segments(root, dataset_id))
    except storage.StorageError:
        raise
    except VillaxError as exc:  # no completed quality run: never read a half-written result
        return SegmentSource(None, f"{exc}; run the quality stage (or set `segments: whole_episodes` in the spec)")


def _hash_update(h: hashlib._Hash, arr: pa.ChunkedArray | pa.Array) -> None:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        h.update("\x1f".join(arr.to_pylist()).encode())
    else:
        h.update(np.ascontiguousarray(arr.to_numpy(zero_copy_only=False)).tobytes())
    h.update(b"\x1e")


def fingerprint_inputs(segments: pa.Table, episodes: pa.Table) -> str:
    """Content hash of what the index depends on: the segments and the stored episode lengths."""
    h = hashlib.sha256(f"clip-index-v{CLIP_INDEX_VERSION}".encode())
    s = segments.sort_by([("episode_id", "ascending"), ("segment_index", "ascending")])
    for col in ("episode_id", "segment_index", "start_step", "end_step"):
        _hash_update(h, s[col])
    e = episodes.select(["episode_id", "num_steps"]).sort_by("episode_id")
    for col in ("episode_id", "num_steps"):
        _hash_update(h, e[col])
    return h.hexdigest()[:16]


def index_fingerprint(segments_fp: str, params: ClipParams) -> str:
    return fingerprint(segments_fp, params.clip_frames, params.stride, params.step, CLIP_INDEX_VERSION)


def build_clips(
    dataset_id: str, segments: pa.Table, episodes: pa.Table, params: ClipParams
) -> tuple[pa.Table, dict[str, Any]]:
    """The clip table (sorted by episode, segment, t0) and a report of what yielded no clips and why."""
    lengths = dict(zip(episodes["episode_id"].to_pylist(), episodes["num_steps"].to_pylist()))
    s = segments.sort_by([("episode_id", "ascending"), ("segment_index", "ascending")])
    eids = s["episode_id"].to_pylist()
    seg = s["segment_index"].to_numpy().astype(np.int32)
    start = s["start_step"].to_numpy().astype(np.int64)
    end = s["end_step"].to_numpy().astype(np.int64)
    known = np.array([e in lengths for e in eids], dtype=bool)
    n_steps = np.array([lengths.get(e, 0) for e in eids], dtype=np.int64)
    clamped = known & (end > n_steps)
    end = np.where(clamped, n_steps, end)
    length = np.where(known, end - np.maximum(start, 0), 0)
    n_clips = np.where(length >= params.span, (length - params.span) // params.step + 1, 0)
    n_clips = np.maximum(n_clips, 0)
    rep = np.repeat(np.arange(len(eids)), n_clips)
    offs = np.arange(int(n_clips.sum())) - np.repeat(np.cumsum(n_clips) - n_clips, n_clips)
    t0 = np.maximum(start, 0)[rep] + offs * params.step
    table = pa.table(
        {
            "dataset_id": pa.array([dataset_id] * len(rep), pa.string()),
            "episode_id": pa.array([eids[i] for i in rep], pa.string()),
            "segment_index": pa.array(seg[rep], pa.int32()),
            "t0": pa.array(t0, pa.int64()),
        },
        schema=CLIP_SCHEMA,
    )
    eps_with_segments = {e for e, k in zip(eids, known) if k}
    eps_with_clips = {eids[i] for i in np.unique(rep)} if len(rep) else set()
    short = sorted(eps_with_segments - eps_with_clips)
    report = dict(
        episodes=len(lengths),
        episodes_with_segments=len(eps_with_segments),
        episodes_without_segments=len(set(lengths) - eps_with_segments),
        segments=int(known.sum()),
        segments_too_short=int((known & (n_clips == 0)).sum()),
        episodes_too_short=len(short),
        too_short_examples=short[:3],
        segments_unknown_episode=int((~known).sum()),
        segments_clamped=int(clamped.sum()),
        clips=len(rep),
        clip_span=params.span,
        stride=params.stride,
        clip_frames=params.clip_frames,
        hop=params.step,
    )
    return table, report


def ensure_clip_index(
    mixture_dir: str, dataset_id: str, segments: pa.Table, episodes: pa.Table, params: ClipParams, write: bool = True
) -> ClipIndex:
    """Reuse the mixture's clip index file for these inputs when it exists, else build (and write) it."""
    seg_fp = fingerprint_inputs(segments, episodes)
    fp = index_fingerprint(seg_fp, params)
    uri = MixtureLayout(mixture_dir).clip_index(dataset_id, fp)
    cached = _cached(uri)
    if cached is not None:
        return ClipIndex(dataset_id, cached[0], uri, fp, seg_fp, True, cached[1])
    table, report = build_clips(dataset_id, segments, episodes, params)
    if write:
        t = table.replace_schema_metadata(
            {_VERSION_KEY: CLIP_INDEX_VERSION.encode(), _REPORT_KEY: json.dumps(report, sort_keys=True).encode()}
        )
        storage.write_with(uri, lambda fs, path: pq.write_table(t, path, filesystem=fs))
    return ClipIndex(dataset_id, table, uri, fp, seg_fp, False, report)


def read_clip_index(uri: str) -> pa.Table:
    """The clips of a clip index file (one a preparation marker lists: it exists)."""
    fs, path = storage.filesystem(uri)
    t = storage.call("read", uri, lambda: pq.read_table(path, filesystem=fs))
    return t.replace_schema_metadata(None).cast(CLIP_SCHEMA)


def _cached(uri: str) -> tuple[pa.Table, dict[str, Any]] | None:
    """(clips, report) of a cached clip index file of this code's version, None if there is none."""
    if not storage.exists(uri):
        return None
    fs, path = storage.filesystem(uri)
    t = storage.call("read", uri, lambda: pq.read_table(path, filesystem=fs))
    meta = t.schema.metadata or {}
    if meta.get(_VERSION_KEY, b"").decode() != CLIP_INDEX_VERSION:
        return None
    return t.replace_schema_metadata(None).cast(CLIP_SCHEMA), json.loads(meta.get(_REPORT_KEY, b"{}"))
