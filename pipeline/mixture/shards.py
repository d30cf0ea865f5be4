"""WebDataset shard writing: one tar per shard, byte-identical for the same inputs, as a work unit.

A sample's members are :mod:`pipeline.mixture.codec`'s (frames, state.npy, action.npy, json; key
``<dataset_index>_<episode_id>_<t0>_r<rep>``). Determinism: tar headers carry mtime 0, uid/gid 0,
uname/gname "villax", mode 0444 (USTAR); the codec's bytes are canonical. The tar is written to a local
file (``storage.atomic_local_path``: renamed into place locally, uploaded when complete to an object
store), its sha256 computed while writing; its member index (``codec.member_index``) is written beside
it. :class:`ShardWork` is one shard as a work unit (:mod:`pipeline.engine`): its marker, written after
both files, lists them with the shard's sha256 and counts.

Requests per shard on an object store do not grow with its samples: each steps part a shard needs is
read once (only its episodes' rows), each video once (:func:`pipeline.storage.local_copy`, held while
the shard needs it, within half the cache's budget), and the shard, its index and its marker are one
upload each. Samples are decoded in the calling thread and encoded (JPEG), appended and hashed by a
second one, in order, so the two overlap; memory: a few samples' frames (``ENCODE_AHEAD`` + 1) plus the
shard's step rows. A sample whose steps or video are bad (content) is left out and reported; a storage
failure fails the shard (and the build) loudly.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import sys
from collections import Counter, OrderedDict, defaultdict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc

import pipeline.frames
import pipeline.video.decode
from pipeline import __version__, faults, schema, storage
from pipeline.engine import Counts, UnitOutcome, WorkUnit
from pipeline.errors import BadInput, SchemaError
from pipeline.fingerprint import bytes_digest, fingerprint
from pipeline.frames import read_episode_frames
from pipeline.layout import MixtureLayout
from pipeline.mixture import codec
from pipeline.mixture.draws import SplitShards
from pipeline.storage.cache import cache_budget
from pipeline.store import EpisodeStore

SHARD_FORMAT_VERSION = "1"
TAR_USER = "villax"

Steps = dict[tuple[str, str], "tuple[np.ndarray | None, np.ndarray | None] | BadInput"]


class _HashingWriter:
    """File-like wrapper: counts and hashes every byte on its way to ``raw``."""

    def __init__(self, raw):
        self.raw, self.sha, self.bytes = raw, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.bytes += len(b)
        return self.raw.write(b)

    def flush(self) -> None:
        self.raw.flush()


def frame_indices(t0: int, clip_frames: int, stride: int) -> list[int]:
    return [int(t0 + j * stride) for j in range(clip_frames)]


# ------------------------------------------------------------------------------------------ inputs
def load_steps(root: str, samples: list[dict[str, Any]]) -> Steps:
    """States/actions [num_steps, D] of every episode the shard needs, reading each step part once
    (only the needed episodes' rows). A part that is missing or unreadable fails its samples (content);
    a storage failure propagates."""
    store = EpisodeStore(root)
    need: dict[tuple[str, str], set[str]] = defaultdict(set)
    for s in samples:
        if s["has_state"] or s["has_action"]:
            need[(s["dataset_id"], s["ingest_unit"])].add(s["episode_id"])
    out: Steps = {}
    for (ds, unit), eids in sorted(need.items()):
        uri = store.part_uri(ds, "steps", unit)
        try:
            t = schema.read(
                uri,
                "step",
                columns=["episode_id", "step_index", "state", "action"],
                filters=pc.field("episode_id").isin(sorted(eids)),
            )
        except (SchemaError, FileNotFoundError) as exc:
            for e in eids:
                out[(ds, e)] = BadInput("unreadable_steps", f"{uri}: {exc}", uri, e)
            continue
        t = t.sort_by([("episode_id", "ascending"), ("step_index", "ascending")])
        ids = t["episode_id"].to_numpy(zero_copy_only=False)
        bounds = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1], True]) if len(ids) else np.array([0])
        for a, b in zip(bounds[:-1], bounds[1:]):
            eid = str(ids[a])
            out[(ds, eid)] = _episode_arrays(t.slice(int(a), int(b - a)), uri, eid)
    return out


def _episode_arrays(part, uri: str, eid: str) -> Any:
    """(states, actions) of one episode's step rows, or the BadInput that makes them unusable."""
    if not np.array_equal(part["step_index"].to_numpy(), np.arange(len(part))):
        return BadInput("step_gap", f"{uri}: episode {eid}: step_index is not 0..{len(part) - 1}", uri, eid)
    arrs = []
    for col in ("state", "action"):
        c = part[col].combine_chunks()
        if c.null_count == len(c):
            arrs.append(None)
            continue
        if c.null_count:
            return BadInput("null_steps", f"{uri}: episode {eid} has {c.null_count} null {col} row(s)", uri, eid)
        flat = c.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        arrs.append(flat.reshape(len(c), -1))
    return arrs[0], arrs[1]


class _ShardVideos:
    """The videos a shard reads, each fetched once (a local path as it is; a remote file through the node's
    bounded cache) and held while the shard needs it, so reading a clip costs no request. What is held
    stays under half the cache's budget: beyond it the least recently used video is let go (a later
    clip of it finds it in the cache, or fetches it again)."""

    def __init__(self):
        self.held: OrderedDict[str, tuple[contextlib.ExitStack, int]] = OrderedDict()
        self.local: dict[str, str | BadInput] = {}  # every video seen: its local path, or why it has none
        self.budget = cache_budget() // 2

    def _fetch(self, uri: str, episode_id: str) -> str:
        if uri in self.held:
            self.held.move_to_end(uri)
        elif not isinstance(self.local.get(uri), BadInput):
            stack = contextlib.ExitStack()
            try:
                path = stack.enter_context(storage.local_copy(uri))
            except FileNotFoundError:  # a missing video is bad data; one that cannot be fetched is not
                self.local[uri] = BadInput("missing_file", f"{uri}: video file not found", uri, episode_id)
            else:
                self.local[uri] = path
                self.held[uri] = (stack, os.path.getsize(path) if storage.is_remote(uri) else 0)
                while len(self.held) > 1 and sum(n for _, n in self.held.values()) > self.budget:
                    self.held.popitem(last=False)[1][0].close()
        got = self.local[uri]
        if isinstance(got, BadInput):
            raise got
        return got

    def episode(self, ep: dict[str, Any]) -> dict[str, Any]:
        """The episode with its video refs pointing at the local copies."""
        return dict(ep, videos=[dict(v, uri=self._fetch(v["uri"], ep["episode_id"])) for v in ep["videos"]])

    def named(self, message: str) -> str:
        """A decoder's message, naming the store's URIs rather than the local copies."""
        for uri, local in self.local.items():
            if isinstance(local, str) and local != uri:
                message = message.replace(local, uri)
        return message

    def close(self) -> None:
        while self.held:
            self.held.popitem()[1][0].close()


# ------------------------------------------------------------------------------------------ one sample
def sample_record(s: dict[str, Any], mixture: str, split: str) -> dict[str, Any]:
    """The JSON metadata of a sample, validated against the shard_sample schema."""
    rec = dict(
        sample_key=s["key"],
        mixture=mixture,
        split=split,
        dataset_id=s["dataset_id"],
        dataset_index=s["dataset_index"],
        control_hz=float(s["control_hz"]),
        stride=s["stride"],
        language=s["language"],
        has_proprio=bool(s["state_dim"] or s["action_dim"]),
        episode_id=s["episode_id"],
        segment_index=s["segment_index"],
        frame_indices=frame_indices(s["t0"], s["clip_frames"], s["stride"]),
        state_dim=s["state_dim"],
        action_dim=s["action_dim"],
        camera=s["camera"],
        t0=int(s["t0"]),
    )
    return schema.validate_record(rec, "shard_sample", f"sample {s['key']}")


def sample_frames(s: dict[str, Any], image: dict[str, Any]) -> np.ndarray:
    """The sample's clip frames, decoded from its episode's video at the spec's size."""
    return read_episode_frames(
        s["episode"],
        frame_indices(int(s["t0"]), s["clip_frames"], s["stride"]),
        camera=s["camera"],
        size=tuple(image["size"]),
    )


def encode_sample(
    s: dict[str, Any], frames: np.ndarray, steps: Steps, image: dict[str, Any], mixture: str, split: str
) -> dict[str, bytes | str]:
    """One sample's tar members from its decoded ``frames`` (:func:`sample_frames`) and its episode's steps."""
    d, K, t0 = s["clip_frames"], s["stride"], int(s["t0"])
    span = (d - 1) * K + 1
    got = steps.get((s["dataset_id"], s["episode_id"]))
    if isinstance(got, BadInput):
        raise got
    if got is None and (s["has_state"] or s["has_action"]):
        raise BadInput(
            "missing_steps", f"episode {s['episode_id']} has state/action but no step rows", "", s["episode_id"]
        )
    st, ac = got if got is not None else (None, None)
    state = st[t0 : t0 + span] if st is not None else np.zeros((span, 0), np.float32)
    action = ac[t0 : t0 + span - 1] if ac is not None else np.zeros((span - 1, 0), np.float32)
    if len(state) != span or len(action) != span - 1:
        rows = len(st) if st is not None else 0
        raise BadInput(
            "short_steps",
            f"episode {s['episode_id']}: step table has {rows} rows, clip needs steps {t0}..{t0 + span - 1}",
            "",
            s["episode_id"],
        )
    rec = sample_record(dict(s, state_dim=int(state.shape[1]), action_dim=int(action.shape[1])), mixture, split)
    try:
        return codec.encode_members(s["key"], frames, state, action, rec, image["encoding"], image["quality"])
    except ValueError as exc:  # a frame the encoder refuses
        raise BadInput("encode_failed", str(exc), "", s["episode_id"]) from exc


def sample_members(
    s: dict[str, Any], steps: Steps, image: dict[str, Any], mixture: str, split: str
) -> dict[str, bytes | str]:
    """One sample's tar members (frames decoded from its episode's video at the spec's size)."""
    return encode_sample(s, sample_frames(s, image), steps, image, mixture, split)


# ------------------------------------------------------------------------------------------ one shard
ENCODE_AHEAD = 2  # decoded samples waiting for the encoding thread (memory: a few clips' frames)


class _Appender:
    """Samples encoded and appended to the tar by one thread of its own, in the order they are given, while
    the calling thread decodes the next ones (decord and OpenCV's JPEG encoder release the GIL, so the two
    overlap wherever a core is free; the tar's bytes are those of a single thread: one writer, FIFO).

    ``add`` hands over a decoded sample (or the error that kept it from being decoded) and returns the
    outcomes of the samples now done, oldest first, at most ``ENCODE_AHEAD`` pending: each ``(s, None)``
    when written, ``(s, exc)`` when left out (content: BadInput, IndexError); any other exception (a bug, a
    storage failure) is raised here. ``finish`` waits for the rest."""

    def __init__(self, tw: codec.ShardTarWriter, encode):
        self.tw, self.encode = tw, encode
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="shard-encode")
        self.pending: deque[tuple[dict[str, Any], Future | Exception]] = deque()
        self.failed: BaseException | None = None  # read and written by the encoding thread only

    def _append(self, s: dict[str, Any], frames: np.ndarray) -> None:
        if self.failed is not None:  # the shard has failed (raised where its sample is collected): stop writing
            raise self.failed
        try:
            self.tw.write(self.encode(s, frames))
            faults.point("mixture.sample")  # a shard half written (to its temporary file)
        except (BadInput, IndexError):  # content, found before anything of the sample was written
            raise
        except BaseException as exc:
            self.failed = exc
            raise

    def add(self, s: dict[str, Any], frames: np.ndarray | Exception) -> list[tuple[dict[str, Any], Exception | None]]:
        if isinstance(frames, Exception):
            self.pending.append((s, frames))
        else:
            self.pending.append((s, self.pool.submit(self._append, s, frames)))
        done = []
        while self.pending and (len(self.pending) > ENCODE_AHEAD or not isinstance(self.pending[0][1], Future)):
            done.append(self._outcome(*self.pending.popleft()))
        return done

    def finish(self) -> list[tuple[dict[str, Any], Exception | None]]:
        return [self._outcome(*self.pending.popleft()) for _ in range(len(self.pending))]

    @staticmethod
    def _outcome(s: dict[str, Any], job: Future | Exception) -> tuple[dict[str, Any], Exception | None]:
        if not isinstance(job, Future):
            return s, job
        try:
            job.result()
        except (BadInput, IndexError) as exc:
            return s, exc
        return s, None

    def close(self) -> None:
        """Stop: samples not started are dropped, the one being encoded is waited for."""
        self.pool.shutdown(wait=True, cancel_futures=True)


def write_shard(
    uri: str,
    index_uri: str,
    samples: list[dict[str, Any]],
    *,
    root: str,
    image: dict[str, Any],
    mixture: str,
    split: str,
) -> dict[str, Any]:
    """Write one tar and its member index; a sample that cannot be read is left out and reported (never a
    half-written tar). Returns the shard's facts (samples, bytes, sha256, per-dataset counts, errors).

    Samples are decoded in this thread and encoded + appended by a second one (:class:`_Appender`), in order."""
    steps = load_steps(root, samples)
    errors: list[str] = []
    per_dataset: Counter = Counter()
    videos = _ShardVideos()

    def count(outcomes: list[tuple[dict[str, Any], Exception | None]]) -> None:
        for s, exc in outcomes:
            if exc is None:
                per_dataset[s["dataset_id"]] += 1
            else:
                errors.append(f"{s['dataset_id']}/{s['episode_id']}@{s['t0']}: {videos.named(str(exc))}")

    with contextlib.closing(videos):
        with storage.atomic_local_path(uri) as tmp:
            with open(tmp, "wb") as raw:
                hw = _HashingWriter(raw)
                tw = codec.ShardTarWriter(hw, user=TAR_USER)
                encode = functools.partial(encode_sample, steps=steps, image=image, mixture=mixture, split=split)
                try:
                    with contextlib.closing(_Appender(tw, encode)) as appender:
                        for s in samples:
                            try:
                                frames = sample_frames(dict(s, episode=videos.episode(s["episode"])), image)
                            except (BadInput, IndexError) as exc:
                                frames = exc
                            count(appender.add(s, frames))
                        count(appender.finish())
                except BaseException:
                    tw.abort()
                    raise
                tw.close()
            sha256 = hw.sha.hexdigest()
            index = codec.member_index(tmp, uri, hw.bytes, sha256)
    storage.write_text(index_uri, index)
    return dict(
        num_samples=sum(per_dataset.values()),
        bytes=hw.bytes,
        sha256=sha256,
        per_dataset=dict(per_dataset),
        errors=errors,
    )


@lru_cache(maxsize=1)
def code_hash() -> str:
    """Hash of the code that decides a shard's bytes (this module, the codec, frame reading, video decoding)."""
    mods = (sys.modules[__name__], codec, pipeline.frames, pipeline.video.decode)
    return fingerprint(SHARD_FORMAT_VERSION, [bytes_digest(Path(m.__file__).read_bytes()) for m in mods])


def shard_fingerprint(samples: list[dict[str, Any]], image: dict[str, Any], mixture: str, split: str) -> str:
    """What a shard's bytes depend on besides the stored data: its samples (with their episodes'
    video refs), the image settings, the writing code. A rebuild reuses a shard whose marker matches."""
    rows = [[{k: v for k, v in s.items() if k != "episode"}, s["episode"]["videos"]] for s in samples]
    return fingerprint(code_hash(), __version__, mixture, split, image, rows, length=32)


@dataclass(frozen=True)
class ShardWork:
    """Writing one shard as a work unit (a Ray task): ``unit.payload`` = (split, k). The split's
    :class:`SplitShards` travel with the work once (Ray's object store), not with every unit."""

    root: str
    mixture_dir: str
    image: dict[str, Any]
    mixture: str
    shards: dict[str, SplitShards]

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        split, k = unit.payload
        samples = self.shards[split].samples(k)
        layout = MixtureLayout(self.mixture_dir)
        uri, index_uri = layout.shard(unit.id), layout.shard_index(unit.id)
        info = write_shard(uri, index_uri, samples, root=self.root, image=self.image, mixture=self.mixture, split=split)
        n = info["num_samples"]
        return UnitOutcome(
            files={"shards": [uri], "index": [index_uri]},
            counts=Counts(read=len(samples), written=n, dropped=len(samples) - n),
            details=dict(info, split=split),
            items=n,
        )
