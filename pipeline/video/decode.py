"""Frames out of a video: :func:`read_frames` (a clip, or chosen frames of it) and :func:`iter_frames` (streaming).

Which decoder: measured on this 2-core machine, which other jobs share (load average in brackets; the
numbers move by 2x between runs, so read the ratios). Raw decoders, frames/s, best of 3 [load ~1]:

    file                          PyAV AUTO  PyAV default  decord get_batch  decord next()
    bikes.mp4  640x272 250 fr        1801       1361           1194            1534
    x264 640x480 300 fr (crf 23)     1370       1418            797             960

Through this module, best of 5 interleaved runs [load 3]; "store" = encode_mp4 output (gop 25-30):

    file                      all frames, fr/s:            10 indices spread   8 indices in a
                              pyav / decord / iter_frames  over the file, ms   3 s window, ms
                                                           decord / pyav       decord / pyav
    bikes.mp4 (camera GOPs)   1195 / 1030 / 1368           163 / 134            87 / 68
    bikes.mp4 re-encoded      1135 /  695 / 1205           158 / 155            97 / 83
    x264 640x480 300 fr        509 /  586 / 1149           179 / 168           161 / 165
    store 320x240 3000 fr     1162 / 1777 / 3307            98 / 567            47 / 19

and all frames, 4 alternating runs [load 8-12]: 3000-frame store file PyAV 1.7-5.1 s vs decord
3.2-10.7 s; 640x480 PyAV 1.1-1.8 s vs decord 3.7-7.7 s. So a full sequential decode goes to PyAV with
``thread_type="AUTO"`` (faster raw and far less hurt by a busy machine; ``read_frames`` of all frames
is bound by writing the big output array, ``iter_frames`` avoids it). Chosen ``indices`` go to decord:
it seeks to the keyframe before each wanted frame, so indices spread over a
long video cost ~one GOP each (6x faster than decoding through, last row); inside one short window
PyAV is as fast or faster (decord indexes the whole file on open), a loss small enough to keep the
rule simple. Whatever decord cannot open or decode (AV1 in this decord build, a frame count that
disagrees with the packet index) falls back to PyAV, and the other way round;
``DecodedFrames.decoder`` names the one that served and ``fallback_reason`` says why.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import av  # noqa: F401  (before decord, always: see _decord())
import cv2
import numpy as np

from pipeline.errors import BadInput
from pipeline.video.probe import TIME_EPS, Clock, clip_range, open_video, stream_fps, times_of
from pipeline.video.source import Version, local_path, version

log = logging.getLogger(__name__)

_DECORD_CHUNK = 32  # frames per decord get_batch: bounds peak memory at full resolution


@dataclass
class DecodedFrames:
    frames: np.ndarray  # uint8 [N, H, W, 3] RGB (H, W = ``size`` when given)
    decoder: str  # "decord" | "pyav": the one that served
    fps: float  # the stream's average frame rate
    timestamps: np.ndarray  # float64 [N] seconds on the file's timeline
    indices: np.ndarray  # int64 [N] frame indices within the clip
    fallback_reason: str | None = None  # set when the first-choice decoder failed


def _resize(frame: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or frame.shape[:2] == tuple(size):
        return frame
    return cv2.resize(frame, (int(size[1]), int(size[0])), interpolation=cv2.INTER_AREA)


def _check_range(uri: str, start_s: float, end_s: float | None) -> None:
    if start_s < 0 or (end_s is not None and end_s <= start_s):
        raise BadInput("bad_range", f"{uri}: clip [{start_s}, {end_s}) is empty or starts before 0", uri)


def _empty_clip(uri: str, start_s: float, end_s: float | None) -> BadInput:
    return BadInput("bad_range", f"{uri}: no frame lies in [{start_s}, {end_s}) s", uri)


def read_frames(
    uri: str,
    indices: Sequence[int] | None = None,
    *,
    start_s: float = 0.0,
    end_s: float | None = None,
    size: tuple[int, int] | None = None,
    decoder: str = "auto",
) -> DecodedFrames:
    """The clip's frames (all, or those at ``indices`` within the clip, in the order asked).

    Clip = frames with ``start_s <= t < end_s`` (``end_s=None``: to the end of the file). ``size=(h, w)``
    resizes with cv2.INTER_AREA. ``decoder``: "auto" (PyAV for all frames, decord for indices, each
    falling back to the other), "decord" or "pyav" (forced, no fallback). Errors: BadInput
    ``missing_file``/``zero_byte``/``undecodable_video``, ``bad_range`` for a clip with no frames;
    IndexError for an index outside the clip. A remote file is decoded from the node's local cache (one
    GET); one that cannot be fetched raises StorageError, never BadInput.
    """
    v = version(uri)
    _check_range(uri, start_s, end_s)
    want = None if indices is None else np.asarray(list(indices), dtype=np.int64).reshape(-1)
    if want is not None and len(want) and want.min() < 0:
        raise IndexError(f"{uri}: negative frame index {int(want.min())}")
    if decoder not in ("auto", "decord", "pyav"):
        raise ValueError(f"decoder must be 'auto', 'decord' or 'pyav', not {decoder!r}")
    order = (["pyav", "decord"] if want is None else ["decord", "pyav"]) if decoder == "auto" else [decoder]
    with local_path(uri, v) as path:
        return _read_with(order, _Src(uri, path, v), want, start_s, end_s, size)


@dataclass(frozen=True)
class _Src:
    """A video being decoded: ``uri`` for messages, ``path`` a local file with its bytes, ``v`` its version."""

    uri: str
    path: str
    v: Version

    def times(self) -> np.ndarray:
        return times_of(self.v, self.path)


def _read_with(order: list[str], src: _Src, want, start_s, end_s, size) -> DecodedFrames:
    """The first decoder of ``order`` that serves the clip; the later ones are fallbacks."""
    uri = src.uri
    reason = None
    for name in order:
        try:
            fn = _read_decord if name == "decord" else _read_pyav
            out = fn(src, want, start_s, end_s, size)
        except (_DecoderFailed, BadInput) as exc:
            if isinstance(exc, BadInput) and exc.reason != "undecodable_video":
                raise
            if name == order[-1]:
                if isinstance(exc, BadInput):
                    if reason:
                        exc.message += f"; earlier: {reason}"
                    raise BadInput(exc.reason, exc.message, uri) from None
                raise BadInput(
                    "undecodable_video", f"{uri}: {exc}" + (f"; earlier: {reason}" if reason else ""), uri
                ) from None
            reason = f"{name}: {exc}"
            log.info("%s: %s failed, falling back (%s)", uri, name, exc)
            continue
        out.fallback_reason = reason
        return out
    raise AssertionError("unreachable")


class _DecoderFailed(Exception):
    """The decoder could not serve this file (the other may)."""


def _decord():
    """decord, imported on first use. Not at the top of the file, on purpose: decord bundles its own FFmpeg
    libraries, and when they load before PyAV's, PyAV's libvpx-vp9 encoder fails to open (avcodec_open2
    returns EINVAL; measured with this environment's wheels). Importing it after PyAV avoids the clash,
    and processes that only encode never load the second FFmpeg."""
    import decord

    return decord


def _read_decord(src: _Src, want, start_s, end_s, size) -> DecodedFrames:
    uri = src.uri
    times = src.times()
    a, b = clip_range(times, start_s, end_s)
    if b == a:
        raise _empty_clip(uri, start_s, end_s)
    local = np.arange(b - a, dtype=np.int64) if want is None else want
    if len(local) and local.max() >= b - a:
        raise IndexError(f"{uri}: frame index {int(local.max())} outside the clip's {b - a} frames")
    decord = _decord()
    try:
        vr = decord.VideoReader(src.path, ctx=decord.cpu(0))
        if len(vr) != len(times):
            raise _DecoderFailed(f"decord counts {len(vr)} frames, the packet index {len(times)}")
        uniq, inverse = np.unique(local + a, return_inverse=True)
        frames = None
        for i in range(0, len(uniq), _DECORD_CHUNK):
            batch = vr.get_batch(uniq[i : i + _DECORD_CHUNK].tolist()).asnumpy()
            for k, f in enumerate(batch):
                f = _resize(f, size)
                if frames is None:
                    frames = np.empty((len(uniq), *f.shape), np.uint8)
                frames[i + k] = f
        fps = float(vr.get_avg_fps())
        del vr
    except _DecoderFailed:
        raise
    except Exception as exc:  # decord.DECORDError, RuntimeError: cannot open / decode
        raise _DecoderFailed(f"decord cannot read it ({str(exc).splitlines()[0][:300]})") from None
    if frames is None:
        frames = np.zeros((0, *(size or (0, 0)), 3), np.uint8)
    ts = np.asarray(times[uniq], dtype=np.float64)
    if len(uniq) != len(local) or not np.array_equal(uniq, local + a):  # asked unsorted or with repeats
        frames, ts = frames[inverse], ts[inverse]
    return DecodedFrames(frames=frames, decoder="decord", fps=fps, timestamps=ts, indices=local)


def _decode_clip(
    src: _Src, start_s: float, end_s: float | None, thread: bool = True
) -> Iterator[tuple[int, float, object, float]]:
    """(clip index, time, av.VideoFrame, fps) for each frame of the clip, in order (PyAV)."""
    uri = src.uri
    container, stream = open_video(src.path, uri)
    try:
        if thread:
            stream.thread_type = "AUTO"
        clock, fps = Clock(stream), stream_fps(stream)
        seek = start_s > 0
        while True:
            if seek:
                container.seek(max(clock.pts(start_s), clock.t0), stream=stream, backward=True)
            i, first = 0, True
            restart = False
            try:
                for frame in container.decode(stream):
                    if frame.pts is None:
                        continue
                    t = clock.seconds(frame.pts)
                    if first and seek and t > start_s + TIME_EPS:
                        restart = True  # the seek overshot: frames in [start_s, t) may be skipped
                        break
                    first = False
                    if t < start_s - TIME_EPS:
                        continue
                    if end_s is not None and t >= end_s - TIME_EPS:
                        return
                    yield i, t, frame, fps
                    i += 1
            except Exception as exc:  # av.error.FFmpegError: corrupt or truncated data
                raise BadInput(
                    "undecodable_video", f"{uri}: decoding failed after {i} clip frames ({exc})", uri
                ) from None
            if not restart:
                return
            seek = False
            container.seek(clock.t0, stream=stream, backward=True)
    finally:
        container.close()


class _Buffer:
    """Frames written into one preallocated array (grown by doubling): no list + np.stack copy."""

    def __init__(self, capacity: int):
        self.cap, self.arr, self.n = max(1, capacity), None, 0

    def add(self, frame: np.ndarray) -> None:
        if self.arr is None:
            self.arr = np.empty((self.cap, *frame.shape), np.uint8)
        elif self.n == len(self.arr):
            self.arr = np.concatenate([self.arr, np.empty_like(self.arr)])
        self.arr[self.n] = frame
        self.n += 1

    def result(self, size: tuple[int, int] | None) -> np.ndarray:
        if self.arr is None:
            return np.zeros((0, *(size or (0, 0)), 3), np.uint8)
        return self.arr[: self.n] if self.n * 2 > len(self.arr) else self.arr[: self.n].copy()


def _read_pyav(src: _Src, want, start_s, end_s, size) -> DecodedFrames:
    uri = src.uri
    wanted = None if want is None else set(want.tolist())
    last = None if want is None else (int(want.max()) if len(want) else -1)
    if want is None:
        try:
            capacity = int(np.subtract(*clip_range(src.times(), start_s, end_s)[::-1]))
        except BadInput:
            capacity = 64
    else:
        capacity = len(wanted)
    buf, times, got, fps, n = _Buffer(capacity), [], [], 0.0, 0
    if last != -1:
        for i, t, frame, fps in _decode_clip(src, start_s, end_s):  # noqa: B007  (the last fps is returned)
            n = i + 1
            if wanted is None or i in wanted:
                buf.add(_resize(frame.to_ndarray(format="rgb24"), size))
                times.append(t)
                got.append(i)
            if last is not None and i >= last:
                break
        if n == 0:
            raise _empty_clip(uri, start_s, end_s)
    frames, ts = buf.result(size), np.asarray(times, np.float64)
    if want is None:
        return DecodedFrames(frames=frames, decoder="pyav", fps=fps, timestamps=ts, indices=np.asarray(got, np.int64))
    if len(want) and last >= n:
        raise IndexError(f"{uri}: frame index {last} outside the clip's {n} frames")
    sel = np.searchsorted(np.asarray(got, np.int64), want)  # got is sorted: position of each asked index
    if not np.array_equal(sel, np.arange(len(got))):
        frames, ts = frames[sel], ts[sel]
    return DecodedFrames(frames=frames, decoder="pyav", fps=fps, timestamps=ts, indices=want)


class FrameStream:
    """Iterator over (clip index, uint8 [H, W, 3] RGB frame); one frame in memory at a time.

    Always served by PyAV (sequential decode is its strength): ``decoder`` is "pyav". Use as a context
    manager, or call ``close()``, to release the file early when not iterating to the end.
    """

    decoder = "pyav"

    def __init__(
        self,
        uri: str,
        start_s: float,
        end_s: float | None,
        size: tuple[int, int] | None,
        every: int,
        threaded: bool = True,
    ):
        if every < 1:
            raise ValueError(f"every must be >= 1, not {every}")
        self._v = version(uri)
        _check_range(uri, start_s, end_s)
        self.uri = uri
        self._gen = self._run(start_s, end_s, size, every, threaded)

    def _run(self, start_s, end_s, size, every, threaded):
        n = 0
        with local_path(self.uri, self._v) as path:  # a remote file stays in the cache while the stream is open
            for i, _, frame, _ in _decode_clip(_Src(self.uri, path, self._v), start_s, end_s, threaded):
                n = i + 1
                if i % every == 0:
                    yield i, _resize(frame.to_ndarray(format="rgb24"), size)
        if n == 0:
            raise _empty_clip(self.uri, start_s, end_s)

    def __iter__(self) -> FrameStream:
        return self

    def __next__(self) -> tuple[int, np.ndarray]:
        return next(self._gen)

    def close(self) -> None:
        self._gen.close()

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def iter_frames(
    uri: str,
    *,
    start_s: float = 0.0,
    end_s: float | None = None,
    size: tuple[int, int] | None = None,
    every: int = 1,
    threaded: bool = True,
) -> FrameStream:
    """Stream the clip's frames as (index within the clip, frame), keeping every ``every``-th (index % every == 0).

    Memory is one decoded frame (plus the decoder's few reference frames), whatever the video length.
    Same clip rule and errors as :func:`read_frames`; errors surface on iteration for decode failures.
    ``threaded=False``: FFmpeg's own slice threads instead of frame threads ("AUTO"): slower for one
    stream alone, but 10-45 % less CPU per frame on small frames (``benchmarks/decoders.py``), which
    is what counts where every core already runs a decode task or an actor.
    """
    return FrameStream(uri, start_s, end_s, size, every, threaded)
