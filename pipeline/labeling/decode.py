"""CPU decode tasks: one episode group -> model-resolution frame chunks, with the IDM windows to run on them.

Decoding. Each episode's clip is streamed once, sequentially (PyAV through ``pipeline.video.iter_frames``;
with H.264 GOPs longer than the stride every frame has to be decoded anyway), and only the frames some
pending (segment, phase) sequence needs are kept, resized at once to the model resolution with the
model's own ``villax_models.lam.preprocess.resize`` (torchvision-exact antialiased bilinear + round, one
frame at a time). That resize is per frame, so resizing here and letting ``idm`` resize the full-resolution
sequence give the same uint8 pixels: exact mode stays equal to ``idm`` on the decoded segment while only
model-resolution frames travel through Ray. Nothing else is resized (``video``'s cv2 INTER_AREA path
would not match the model's preprocessing).

Windows. A sequence of n frames gets the whole-sequence window plan of its mode (``exact``: the release's
rule, ``idm_window_plan``; ``fast``: non-overlapping windows, ``fast_window_plan``). Long sequences are
cut into chunks of at most ``max_chunk_frames`` frames along that plan (consecutive windows, chunks
overlap by the windows' shared context), so memory per row is bounded and the concatenated outputs are
the whole-sequence result. Sequences sampled for the fast-vs-exact agreement check travel as one chunk.

Bad input vs. a storage failure. An episode whose content cannot be used (missing from the store, no
video, a missing/empty/corrupt file, fewer frames than its steps) yields one ``status="bad"`` row per
sequence carrying its transition count, so the driver can quarantine it and still reconcile eligible =
labeled + quarantined. A video that cannot be *fetched* (the object store or the disk failing, after
the storage layer's retries) is not bad data: the task raises :class:`DecodeStorageError`, naming the
unit and the object, and the job fails; a rerun after the outage redoes the unit.
"""

from __future__ import annotations

import pickle
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from pipeline import storage, video
from pipeline.errors import BadInput, VillaxError
from pipeline.frames import video_ref
from pipeline.labeling.plan import DecodeJob, LabelSequence, is_check_sample
from villax_models.idm_windows import IdmWindow, idm_window_plan
from villax_models.lam.preprocess import resize

ROW_SCHEMA = pa.schema(
    [
        ("dataset_id", pa.string()),
        ("unit_id", pa.string()),
        ("episode_id", pa.string()),
        ("segment_index", pa.int32()),
        ("phase", pa.int32()),
        ("stride", pa.int32()),
        ("t0", pa.int64()),  # step of the sequence's first frame (segment start + phase)
        ("lo", pa.int32()),  # sequence-local index of the chunk's first frame
        ("n_frames", pa.int32()),  # frames in this chunk
        ("seq_frames", pa.int32()),  # frames in the whole sequence
        ("resolution", pa.int32()),
        ("frames", pa.large_binary()),  # uint8 [n_frames, 3, res, res], C order
        ("windows", pa.list_(pa.int32())),  # flat (start_local, length, keep_from, first_transition) per window
        ("check", pa.bool_()),  # also run the exact plan and report agreement (fast mode)
        ("transitions", pa.int64()),  # rows this chunk yields (or loses, when bad)
        ("status", pa.string()),  # "ok" | "bad"
        ("reason", pa.string()),
        ("message", pa.string()),
        ("source_uri", pa.string()),
    ]
)


def fast_window_plan(n: int, d_t: int) -> list[IdmWindow]:
    """Non-overlapping windows: each pass yields d_t - 1 new transitions (windows share their edge frame).

    Window k starts at k*(d_t - 1); the last one is moved back to end at the last frame (so every window
    has d_t frames and full context) and keeps only the transitions not yet covered. n <= d_t: one window
    over all frames, the same as exact mode. About (n - 1)/(d_t - 1) passes instead of n - d_t + 1.
    """
    if n < 2:
        return []
    if n <= d_t:
        return [IdmWindow(0, n, 0, 0)]
    plan, covered = [], 0
    while covered < n - 1:
        s = min(covered, n - d_t)
        plan.append(IdmWindow(s, d_t, covered - s, covered))
        covered = s + d_t - 1
    return plan


def window_plan(mode: str, n: int, d_t: int) -> list[IdmWindow]:
    return idm_window_plan(n, d_t) if mode == "exact" else fast_window_plan(n, d_t)


def chunk_plan(plan: list[IdmWindow], max_frames: int) -> list[tuple[int, int, list[IdmWindow]]]:
    """Split a plan into runs of consecutive windows spanning <= max_frames frames: [(lo, hi, windows)]."""
    chunks: list[tuple[int, int, list[IdmWindow]]] = []
    cur: list[IdmWindow] = []
    lo = hi = 0
    for w in plan:
        if cur and max(hi, w.stop) - lo > max_frames:
            chunks.append((lo, hi, cur))
            cur = []
        if not cur:
            lo, hi = w.start, w.stop
        cur.append(w)
        hi = max(hi, w.stop)
    if cur:
        chunks.append((lo, hi, cur))
    return chunks


class DecodeStorageError(VillaxError):
    """A decode task could not fetch its input (storage failure after retries): the job fails, loudly."""

    def __init__(self, unit_key: str, uri: str, error: str):
        self.unit_key, self.uri, self.error = unit_key, uri, error
        super().__init__(f"unit {unit_key}: {self.detail}")

    @property
    def detail(self) -> str:
        """The error, naming the object (a StorageError's text already starts with it)."""
        return self.error if self.error.startswith(self.uri) else f"{self.uri}: {self.error}"

    def __reduce__(self):  # Ray ships exceptions between processes by pickling them
        return (DecodeStorageError, (self.unit_key, self.uri, self.error))


@dataclass
class _Pending:
    """A sequence being collected from the stream: its chunks and the frames still needed."""

    unit_id: str
    seq: LabelSequence
    chunks: list[tuple[int, int, list[IdmWindow]]]
    check: bool
    frames: dict[int, np.ndarray]


def _row(dataset_id: str, resolution: int, unit_id: str, seq: LabelSequence, **kw: Any) -> dict[str, Any]:
    base = dict(
        dataset_id=dataset_id,
        unit_id=unit_id,
        episode_id=seq.episode_id,
        segment_index=seq.segment_index,
        phase=seq.phase,
        stride=seq.stride,
        t0=seq.start + seq.phase,
        lo=0,
        n_frames=0,
        seq_frames=seq.n_frames,
        resolution=resolution,
        frames=b"",
        windows=[],
        check=False,
        transitions=seq.transitions,
        status="ok",
        reason="",
        message="",
        source_uri="",
    )
    base.update(kw)
    return base


def chunk_row(
    dataset_id: str,
    unit_id: str,
    seq: LabelSequence,
    lo: int,
    hi: int,
    wins: list[IdmWindow],
    frames: np.ndarray,
    check: bool = False,
    uri: str = "",
) -> dict[str, Any]:
    """The row for frames [lo, hi) of a sequence (``frames``: uint8 [hi-lo, 3, res, res]) and its windows."""
    if frames.shape[0] != hi - lo or frames.dtype != np.uint8:
        raise ValueError(f"chunk [{lo}, {hi}) needs uint8 [{hi - lo}, 3, res, res] frames, got {frames.shape}")
    flat = [v for w in wins for v in (w.start - lo, w.length, w.keep_from, w.first_transition)]
    return _row(
        dataset_id,
        int(frames.shape[-1]),
        unit_id,
        seq,
        lo=lo,
        n_frames=hi - lo,
        frames=np.ascontiguousarray(frames).tobytes(),
        windows=flat,
        check=check,
        transitions=sum(w.count for w in wins),
        source_uri=uri,
    )


def rows_from_frames(
    dataset_id: str,
    unit_id: str,
    seq: LabelSequence,
    frames: np.ndarray,
    mode: str,
    d_t: int,
    max_chunk_frames: int = 256,
    check: bool = False,
) -> list[dict[str, Any]]:
    """Rows for a sequence already decoded at model resolution (uint8 [n, 3, res, res]): tests, benchmarks."""
    plan = window_plan(mode, seq.n_frames, d_t)
    chunks = [(0, seq.n_frames, plan)] if check else chunk_plan(plan, max_chunk_frames)
    return [chunk_row(dataset_id, unit_id, seq, lo, hi, wins, frames[lo:hi], check) for lo, hi, wins in chunks]


def _bad_rows(job: DecodeJob, seqs: list[tuple[str, LabelSequence]], bad: BadInput, uri: str) -> list[dict]:
    return [
        _row(
            job.dataset_id,
            job.resolution,
            uid,
            s,
            status="bad",
            reason=bad.reason,
            message=bad.message,
            source_uri=bad.path or uri,
        )
        for uid, s in seqs
    ]


def resize_frame(frame: np.ndarray, res: int) -> np.ndarray:
    """uint8 [H, W, 3] -> uint8 [3, res, res] with the model's resize (torchvision-exact)."""
    x = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)
    return resize(x, res).numpy()


def _by_episode(job: DecodeJob) -> dict[str, list[tuple[str, LabelSequence]]]:
    by_ep: dict[str, list[tuple[str, LabelSequence]]] = {}
    for u in job.units:
        for s in u.sequences:
            by_ep.setdefault(s.episode_id, []).append((u.unit_id, s))
    return by_ep


def _unit_keys(job: DecodeJob, seqs: list[tuple[str, LabelSequence]]) -> str:
    ids = {uid for uid, _ in seqs}
    return ", ".join(u.key for u in job.units if u.unit_id in ids)


def iter_job_rows(
    job: DecodeJob, mode: str, d_t: int, max_chunk_frames: int = 256, check_fraction: float = 0.0
) -> Iterator[dict[str, Any]]:
    """Rows (schema ``ROW_SCHEMA``) for every pending sequence of the job, episode by episode.

    Raises :class:`DecodeStorageError` when a video cannot be fetched (never a bad row)."""
    if max_chunk_frames < d_t:
        raise ValueError(f"max_chunk_frames ({max_chunk_frames}) must be >= d_t ({d_t})")
    for eid, seqs in sorted(_by_episode(job).items()):
        ep = job.episodes.get(eid)
        if ep is None:
            yield from _bad_rows(
                job,
                seqs,
                BadInput(
                    "missing_episode",
                    f"episode {eid} of {job.dataset_id} is in the kept segments but not in the episode store",
                    "",
                    eid,
                ),
                "",
            )
            continue
        uri = ""
        try:
            ref = video_ref(ep, job.camera)
            uri = ref["uri"]
            out = _episode_rows(job, ref, seqs, mode, d_t, max_chunk_frames, check_fraction)
        except BadInput as bad:
            bad.episode = bad.episode or eid
            yield from _bad_rows(job, seqs, bad, uri)
            continue
        except Exception as exc:
            if storage.is_infrastructure(exc):  # the store failed, not the video: fail the job
                text = str(exc) if isinstance(exc, storage.StorageError) else f"{type(exc).__name__}: {exc}"
                raise DecodeStorageError(_unit_keys(job, seqs), uri or eid, text) from exc
            # a decoder bug must not stop a multi-day run, but it must be visible
            tb = traceback.format_exc(limit=3).splitlines()
            msg = f"{uri or eid}: {type(exc).__name__}: {exc} | {tb[-2].strip() if len(tb) > 1 else ''}"
            yield from _bad_rows(job, seqs, BadInput("unexpected_error", msg, uri, eid), uri)
            continue
        yield from out


def _pending(
    job: DecodeJob,
    seqs: list[tuple[str, LabelSequence]],
    mode: str,
    d_t: int,
    max_chunk_frames: int,
    check_fraction: float,
) -> dict[int, list[tuple[_Pending, int]]]:
    """step -> [(pending sequence, local frame index)]: one pass over the clip feeds every sequence."""
    need: dict[int, list[tuple[_Pending, int]]] = {}
    for uid, s in seqs:
        check = mode == "fast" and (
            is_check_sample(s, job.dataset_id, check_fraction) or (check_fraction > 0 and s.key() in job.always_check)
        )
        plan = window_plan(mode, s.n_frames, d_t)
        chunks = [(0, s.n_frames, plan)] if check else chunk_plan(plan, max_chunk_frames)
        p = _Pending(uid, s, chunks, check, {})
        for k, step in enumerate(s.frames):
            need.setdefault(step, []).append((p, k))
    return need


def _episode_rows(
    job: DecodeJob,
    ref: dict[str, Any],
    seqs: list[tuple[str, LabelSequence]],
    mode: str,
    d_t: int,
    max_chunk_frames: int,
    check_fraction: float,
) -> list[dict[str, Any]]:
    """Every chunk row of one episode's sequences (BadInput when its clip cannot serve them)."""
    uri = ref["uri"]
    need = _pending(job, seqs, mode, d_t, max_chunk_frames, check_fraction)
    last = max(need)
    times = video.frame_times(uri)
    a, b = video.clip_range(times, ref["start_s"], ref["end_s"])
    if last >= min(int(ref["num_frames"]), b - a):
        raise BadInput(
            "frame_count_mismatch",
            f"{uri}: the clip has {b - a} frames ({ref['num_frames']} steps) but segment step {last} is needed",
            uri,
        )
    out: list[dict[str, Any]] = []
    for f0, stop, every in _passes([s for _, s in seqs], need):
        start_s = float(times[a + f0])
        end_s = float(times[a + stop]) if a + stop < b else ref["end_s"]
        out += _decode_pass(job, uri, start_s, end_s, f0, stop, every, need)
    return out


def _decode_pass(
    job: DecodeJob,
    uri: str,
    start_s: float,
    end_s: float | None,
    f0: int,
    stop: int,
    every: int,
    need: dict[int, list[tuple[_Pending, int]]],
) -> list[dict[str, Any]]:
    """Stream steps [f0, stop) keeping every ``every``-th frame; emit each chunk as soon as its last frame is in."""
    want = [st for st in range(f0, stop, every) if st in need]
    out: list[dict[str, Any]] = []
    seen = 0
    # one decode task per core already: frame threads would only add CPU per frame
    with video.iter_frames(uri, start_s=start_s, end_s=end_s, every=every, threaded=False) as stream:
        for i, frame in stream:
            step = f0 + i
            if step not in need:
                continue
            seen += 1
            small = resize_frame(frame, job.resolution)
            for p, k in need[step]:
                p.frames[k] = small
                while p.chunks and k == p.chunks[0][1] - 1:
                    lo, hi, wins = p.chunks.pop(0)
                    arr = np.stack([p.frames[j] for j in range(lo, hi)])
                    out.append(chunk_row(job.dataset_id, p.unit_id, p.seq, lo, hi, wins, arr, p.check, uri))
                    keep = p.chunks[0][0] if p.chunks else hi
                    for j in [j for j in p.frames if j < keep]:
                        del p.frames[j]
            if step >= want[-1]:
                break
    if seen != len(want):
        raise BadInput(
            "frame_count_mismatch",
            f"{uri}: decoded {seen} of the {len(want)} frames needed in steps [{f0}, {stop})",
            uri,
        )
    return out


def _passes(seqs: list[LabelSequence], need: dict[int, Any]) -> list[tuple[int, int, int]]:
    """Decode passes (first step, stop step, keep every) for one episode's sequences.

    One phase pending: a pass per sequence that keeps every K-th frame from its first frame (the
    decoder converts only those to RGB: ~30 % faster at K = 3). Several phases: one pass over the
    needed span converting every frame (decoding is shared by all phases)."""
    if len({s.phase for s in seqs}) == 1:
        return [(s.start + s.phase, s.end, s.stride) for s in sorted(seqs, key=lambda s: s.start)]
    return [(min(need), max(need) + 1, 1)]


def decode_batch(
    batch: pa.Table,
    mode: str,
    d_t: int,
    max_chunk_frames: int = 256,
    check_fraction: float = 0.0,
    block_bytes: int = 8 << 20,
    block_rows: int = 8,
) -> Iterator[pa.Table]:
    """Ray Data UDF: a batch of pickled ``DecodeJob``s -> tables of rows, flushed every ~block_bytes or
    block_rows rows (one actor batch), so the actors start before a whole job is decoded."""
    rows: list[dict[str, Any]] = []
    size = 0
    for blob in batch.column("job").to_pylist():
        job: DecodeJob = pickle.loads(blob)
        for r in iter_job_rows(job, mode, d_t, max_chunk_frames, check_fraction):
            rows.append(r)
            size += len(r["frames"])
            if size >= block_bytes or len(rows) >= block_rows:
                yield pa.Table.from_pylist(rows, schema=ROW_SCHEMA)
                rows, size = [], 0
    if rows:
        yield pa.Table.from_pylist(rows, schema=ROW_SCHEMA)
