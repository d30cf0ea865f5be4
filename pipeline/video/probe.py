"""What a video file is (:func:`probe`) and when its frames are (:func:`frame_times`), without decoding it all.

Timeline: a frame's time is ``(pts - stream.start_time) * time_base`` seconds, so the first frame of a
normal file is at 0.0. Both decoders and :func:`frame_times` use this one formula (integer arithmetic,
one division), so the same frame gets the same float everywhere. Clip rule (:func:`clip_range`): frame i
of a clip is the i-th frame with ``start_s <= t < end_s``; a frame within ``TIME_EPS`` of a boundary
counts as *on* it (kept at the start, dropped at the end), which absorbs float noise in annotation times.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from fractions import Fraction

import av
import numpy as np

from pipeline.errors import BadInput
from pipeline.video.source import Version, local_path, version

TIME_EPS = 1e-6  # s; far below any frame interval (1 ms at 1000 fps)


@dataclass(frozen=True)
class VideoInfo:
    fps: float  # the stream's average frame rate (container header)
    num_frames: int  # header sample count (MP4) or counted packets (WebM/MKV)
    width: int
    height: int
    duration_s: float  # last frame's time + one frame interval when the tail was decoded, else declared
    codec: str  # FFmpeg decoder name: h264, hevc, vp9, av1, mpeg4, ...
    # the video stream's own header duration (the container's when it holds nothing else), 0.0 when the
    # header gives none: kept apart from duration_s so a header that lies can be compared with the frames
    declared_s: float = 0.0


def check_file(uri: str) -> None:
    """BadInput ``missing_file`` / ``zero_byte`` before any decoder sees the file (StorageError if unreachable)."""
    version(uri)


def open_video(path: str, name: str | None = None):
    """(PyAV input container, its first video stream) of the LOCAL file ``path``; messages name ``name``.

    BadInput ``undecodable_video`` if it opens as no video or its sample index points past its end."""
    uri = name or path
    try:
        container = av.open(path, metadata_errors="replace")
    except Exception as exc:  # av.error.FFmpegError subclasses, OSError
        raise BadInput(
            "undecodable_video",
            f"{uri}: cannot open as a video: truncated (MP4 index missing) or not a video ({exc})",
            uri,
        ) from None
    if not container.streams.video:
        container.close()
        raise BadInput("undecodable_video", f"{uri}: the file has no video stream", uri)
    stream = container.streams.video[0]
    entries, size = stream.index_entries, os.path.getsize(path)
    n = len(entries)  # MP4: the sample index; its last samples must lie inside the file (else: truncated)
    end = max((entries[i].pos + entries[i].size for i in range(max(0, n - 64), n)), default=0) if n > 1 else 0
    if end > size:
        container.close()
        raise BadInput(
            "undecodable_video",
            f"{uri}: truncated: the sample index refers to byte {end} but the file has {size} bytes",
            uri,
        )
    return container, stream


def stream_fps(stream) -> float:
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    return float(rate) if rate else 0.0


class Clock:
    """pts -> seconds on the file's timeline (see the module docstring)."""

    def __init__(self, stream):
        tb = stream.time_base or Fraction(1, 1)
        self.num, self.den = tb.numerator, tb.denominator
        self.t0 = int(stream.start_time) if stream.start_time is not None else 0

    def seconds(self, pts: int) -> float:
        return ((int(pts) - self.t0) * self.num) / self.den

    def seconds_array(self, pts: np.ndarray) -> np.ndarray:
        return ((pts.astype(np.int64) - self.t0) * self.num) / self.den

    def pts(self, seconds: float) -> int:
        return self.t0 + int(seconds * self.den / self.num)


def clip_range(times: np.ndarray, start_s: float = 0.0, end_s: float | None = None) -> tuple[int, int]:
    """[a, b): the frames of ``times`` (sorted seconds) with start_s <= t < end_s (TIME_EPS tolerant)."""
    a = int(np.searchsorted(times, start_s - TIME_EPS, side="left"))
    b = len(times) if end_s is None else int(np.searchsorted(times, end_s - TIME_EPS, side="left"))
    return a, max(a, b)


_TIMES_MAX = 32
_times_cache: OrderedDict[Version, np.ndarray] = OrderedDict()
_times_lock = threading.Lock()


def frame_times(uri: str) -> np.ndarray:
    """float64 [num_frames] seconds of every frame in presentation order, from packet pts (no decoding).

    Cost: one demux pass over the file (reads it, decodes nothing: ~3 ms for 300 packets here); an
    object-store file is fetched once into the node's cache. Cached per file version (path or URI, size,
    mtime); the returned array is read-only.
    """
    return times_of(version(uri))


def times_of(v: Version, path: str | None = None) -> np.ndarray:
    """:func:`frame_times` of a file version, read from ``path`` (its local copy) when not cached."""
    with _times_lock:
        hit = _times_cache.get(v)
        if hit is not None:
            _times_cache.move_to_end(v)
            return hit
    if path is None:
        with local_path(v.uri, v) as local:
            times = _read_times(local, v.uri)
    else:
        times = _read_times(path, v.uri)
    with _times_lock:
        _times_cache[v] = times
        while len(_times_cache) > _TIMES_MAX:
            _times_cache.popitem(last=False)
    return times


def _read_times(path: str, uri: str) -> np.ndarray:
    container, stream = open_video(path, uri)
    try:
        clock = Clock(stream)
        pts, missing = [], 0
        try:
            for packet in container.demux(stream):
                if packet.size == 0:  # the demuxer's end-of-stream flush packet
                    continue
                if packet.pts is None:
                    missing += 1
                else:
                    pts.append(packet.pts)
        except Exception as exc:
            raise BadInput("undecodable_video", f"{uri}: cannot read packets ({exc})", uri) from None
        if missing:  # rare (raw streams in AVI/MKV): fall back to decoding for exact frame times
            container.seek(0, stream=stream)
            pts = [f.pts for f in container.decode(stream) if f.pts is not None]
    except BadInput:
        raise
    except Exception as exc:
        raise BadInput("undecodable_video", f"{uri}: cannot decode ({exc})", uri) from None
    finally:
        container.close()
    times = clock.seconds_array(np.sort(np.asarray(pts, dtype=np.int64)))
    times.setflags(write=False)
    return times


def probe(uri: str, *, check_tail: bool = True) -> VideoInfo:
    """Header facts of a video, after checking that it opens, decodes and is not truncated.

    Checks, cheapest first: file exists and is not empty; the container opens and has a video stream;
    the MP4 sample index does not point past the end of the file (an exact truncation test for MP4 with
    the index first); the first frame decodes; with ``check_tail``, the last GOP decodes and (for
    containers without a sample index, e.g. WebM) reaches the declared duration. Cost: one GOP of
    decoding at each end. Any failure of the content -> ``BadInput("undecodable_video", "<file>: ...")``;
    a remote file that cannot be fetched -> StorageError.
    """
    v = version(uri)
    with local_path(uri, v) as path:
        container, stream = open_video(path, uri)
        try:
            return _probe(uri, path, v, container, stream, check_tail)
        except BadInput:
            raise
        except Exception as exc:
            raise BadInput("undecodable_video", f"{uri}: cannot decode ({type(exc).__name__}: {exc})", uri) from None
        finally:
            container.close()


def _probe(uri: str, path: str, v: Version, container, stream, check_tail: bool) -> VideoInfo:
    def bad(why: str) -> BadInput:
        return BadInput("undecodable_video", f"{uri}: {why}", uri)

    fps = stream_fps(stream)
    if fps <= 0:
        raise bad("no frame rate in the header")
    ctx = stream.codec_context
    size = v.size
    entries = stream.index_entries
    if len(entries) > 1:
        end = max(e.pos + e.size for e in entries)
        if end > size:
            raise bad(f"truncated: the sample index refers to byte {end} but the file has {size} bytes")
    try:
        first = next(iter(container.decode(stream)), None)
    except Exception as exc:
        raise bad(f"cannot decode the first frame ({exc})") from None
    if first is None:
        raise bad("no frame decodes")
    width, height = int(first.width), int(first.height)
    clock = Clock(stream)
    tb = float(stream.time_base) if stream.time_base else 0.0
    declared = stream.duration * tb if stream.duration else (container.duration / 1e6 if container.duration else 0.0)
    duration = declared
    if check_tail:
        target = clock.t0 + (stream.duration - 1 if stream.duration else int(declared / tb) if tb else 0)
        try:
            container.seek(max(target, clock.t0), stream=stream, backward=True)
            last = None
            for frame in container.decode(stream):
                if frame.pts is not None:
                    last = frame.pts
        except Exception as exc:
            raise bad(f"truncated or corrupt near the end ({exc})") from None
        if last is None:
            raise bad("truncated: no frame decodes after seeking to the last keyframe")
        duration = clock.seconds(last) + 1.0 / fps
        one_stream = len(container.streams) == 1
        if not len(entries) > 1 and one_stream and declared - duration > max(2.0 / fps, 0.1):
            raise bad(f"truncated: frames end at {duration:.3f} s but the header declares {declared:.3f} s")
    num_frames = int(stream.frames) if stream.frames else len(times_of(v, path))
    if num_frames == 0:
        raise bad("no frames")
    own = stream.duration * tb if stream.duration else (declared if len(container.streams) == 1 else 0.0)
    return VideoInfo(
        fps=fps,
        num_frames=num_frames,
        width=width,
        height=height,
        duration_s=float(duration),
        codec=str(ctx.name),
        declared_s=float(own),
    )
