"""Frames -> an H.264 MP4 (PyAV + libx264), written atomically. Choices and measurements: :mod:`pipeline.video`.

The target may be a local path or an object-store URI: the encoder always writes a local file (PyAV
needs one); for a URI it is uploaded when complete (:func:`pipeline.storage.atomic_local_path`), so no
reader ever sees a partial MP4 and an upload that fails after retries raises StorageError.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from dataclasses import dataclass
from fractions import Fraction

import av
import numpy as np

from pipeline import storage


@dataclass(frozen=True)
class EncodeInfo:
    path: str
    num_frames: int
    width: int
    height: int
    fps: float
    codec: str
    pix_fmt: str  # yuv420p (even sizes) or yuv444p (odd width or height)
    crf: int
    gop: int  # keyframe interval in frames
    bytes: int


def default_gop(fps: float) -> int:
    """One keyframe per second of video, at least every 2 and at most every 30 frames."""
    return int(min(30, max(2, round(fps))))


def _frames(frames: np.ndarray | Iterable[np.ndarray]) -> Iterable[np.ndarray]:
    if isinstance(frames, np.ndarray):
        if frames.ndim != 4:
            raise ValueError(f"frames must be [T, H, W, 3], got shape {frames.shape}")
        return iter(frames)
    return iter(frames)


def _check(frame: np.ndarray, shape: tuple[int, ...] | None, i: int) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame {i}: expected uint8 [H, W, 3] RGB, got {frame.dtype} {frame.shape}")
    if shape is not None and frame.shape != shape:
        raise ValueError(f"frame {i}: shape {frame.shape} differs from the first frame's {shape}")
    return np.ascontiguousarray(frame)


def encode_mp4(
    frames: np.ndarray | Iterable[np.ndarray],
    path: str,
    fps: float,
    *,
    crf: int = 18,
    preset: str = "veryfast",
    codec: str = "libx264",
    gop: int | None = None,
    uploads: storage.Uploads | None = None,
) -> EncodeInfo:
    """Encode RGB frames to ``path`` (H.264 MP4); the file appears under its name only when complete.

    ``frames``: uint8 [T, H, W, 3] or an iterable of [H, W, 3] (streamed: one frame in memory at a time).
    ``gop``: keyframe interval (default :func:`default_gop`). Raises ValueError for empty or malformed
    input; on any error no file is left at ``path`` and the temporary file is removed. ``uploads``: for
    an object-store ``path``, upload in the background (the caller waits on it before relying on the
    file); without it the upload finishes before this returns.
    """
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    it = _frames(frames)
    try:
        first = _check(next(it), None, 0)
    except StopIteration:
        raise ValueError(f"{path}: no frames to encode") from None
    if storage.is_remote(path) and uploads is not None:  # encode locally; the upload overlaps what follows
        local = uploads.local_file(path)
        try:
            info = _encode(first, it, local, fps, crf, preset, codec, gop)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(local)
            raise
        uploads.upload(local, path)
        return EncodeInfo(**{**info.__dict__, "path": path})
    if storage.is_remote(path):  # object store: encode to a local temporary file, then upload it
        with storage.atomic_local_path(path) as local:
            info = _encode(first, it, local, fps, crf, preset, codec, gop)
        return EncodeInfo(**{**info.__dict__, "path": path})
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = storage.tmp_name(path)  # same directory, so os.replace is an atomic rename
    try:
        info = _encode(first, it, tmp, fps, crf, preset, codec, gop)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and storage.is_infrastructure(exc):  # PyAV's names no file
            raise storage.StorageError(path, "write", exc) from exc
        raise
    return EncodeInfo(**{**info.__dict__, "path": path})


def _encode(
    first: np.ndarray,
    rest: Iterable[np.ndarray],
    out: str,
    fps: float,
    crf: int,
    preset: str,
    codec: str,
    gop: int | None,
) -> EncodeInfo:
    h, w = first.shape[:2]
    pix_fmt = "yuv420p" if h % 2 == 0 and w % 2 == 0 else "yuv444p"
    rate = Fraction(fps).limit_denominator(1001)
    g = int(gop) if gop else default_gop(fps)
    container = av.open(out, "w", format="mp4", options={"movflags": "+faststart"})
    try:
        stream = container.add_stream(codec, rate=rate)
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        opts = {"g": str(g), "bf": "0"}
        if codec in ("libx264", "libx265"):
            opts.update(crf=str(int(crf)), preset=preset)
        # One encoder thread: x264's output depends on its thread count (which defaults to the machine's
        # core count), so the same frames would give different bytes on different nodes, and a unit redone
        # after a kill could differ from the first try. Units run in parallel instead (docs/reliability.md).
        if codec == "libx264":
            opts["threads"] = "1"
        elif codec == "libx265":
            opts["x265-params"] = "pools=none:frame-threads=1"
        stream.options = opts
        tb = Fraction(1) / rate
        n = 0
        for i, frame in enumerate(_chain(first, rest)):
            frame = _check(frame, first.shape, i)
            vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
            vf.pts, vf.time_base = i, tb
            for packet in stream.encode(vf):
                container.mux(packet)
            n += 1
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    return EncodeInfo(
        path=out,
        num_frames=n,
        width=w,
        height=h,
        fps=float(rate),
        codec=codec,
        pix_fmt=pix_fmt,
        crf=int(crf),
        gop=g,
        bytes=os.path.getsize(out),
    )


def _chain(first: np.ndarray, rest: Iterable[np.ndarray]) -> Iterable[np.ndarray]:
    yield first
    yield from rest
