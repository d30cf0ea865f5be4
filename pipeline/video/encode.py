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
import cv2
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


# Motion analysis of the store's x264 encodes at the default preset (veryfast), on top of it: diamond
# search, one subpixel refinement pass, no partitions below 16x16, no weighted prediction. Measured
# (docs/decisions.md, "Ingest: encoding"): 0.53-0.83x the encode time of plain veryfast on real footage
# and the fixtures, 7-16 % larger files at the same crf, the same reconstruction error and decode speed.
# Any other preset is used as x264 defines it (a slower one is asked for its better compression).
STORE_X264_ANALYSIS = "me=dia:subme=1:partitions=none:weightp=0"
_STORE_ANALYSIS_PRESETS = ("veryfast",)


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


# BT.601 full-range chroma (OpenCV's RGB -> YCrCb) -> limited range (16..240): c' = 128 + (c - 128) * 224 / 255
_CHROMA_TO_LIMITED = np.clip(np.round(128 + (np.arange(256) - 128) * 224 / 255), 0, 255).astype(np.uint8)


def rgb_to_i420(frame: np.ndarray) -> np.ndarray:
    """RGB uint8 [H, W, 3] (even H and W) -> planar yuv420p [H * 3 / 2, W]: BT.601 limited range (what
    swscale writes and every decoder assumes for an untagged stream), chroma = the mean of each 2x2 block.

    Y is OpenCV's RGB -> I420 luma. Its chroma would be each block's top-left pixel, so U and V come from
    the block means instead (INTER_AREA at exactly 1/2: integer means) through OpenCV's full-range
    YCrCb and a table to the limited range (within 1 level of the exact value). Integer arithmetic
    throughout, so bit-exact on every CPU; ~6x cheaper than swscale's conversion inside
    ``stream.encode``, and a little closer to the input after decoding (docs/decisions.md, "Ingest:
    encoding")."""
    h, w = frame.shape[:2]
    out = cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420)
    half = cv2.resize(frame, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    ycc = cv2.LUT(cv2.cvtColor(half, cv2.COLOR_RGB2YCrCb), _CHROMA_TO_LIMITED)
    q = (h // 2) * (w // 2)
    chroma = out[h:].reshape(-1)
    chroma[:q] = ycc[..., 2].reshape(-1)  # U = Cb
    chroma[q:] = ycc[..., 1].reshape(-1)  # V = Cr
    return out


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
    fsync: bool = True,
) -> EncodeInfo:
    """Encode RGB frames to ``path`` (H.264 MP4); the file appears under its name only when complete.

    ``frames``: uint8 [T, H, W, 3] or an iterable of [H, W, 3] (streamed: one frame in memory at a time).
    ``gop``: keyframe interval (default :func:`default_gop`). Raises ValueError for empty or malformed
    input; on any error no file is left at ``path`` and the temporary file is removed. ``uploads``: for
    an object-store ``path``, upload in the background (the caller waits on it before relying on the
    file); without it the upload finishes before this returns. ``fsync=False`` (a local ``path``): the
    complete file is renamed into place without an fsync; the caller syncs it before it writes anything
    that declares the file durable (ingest: before the unit's marker, from a background thread).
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
        if fsync:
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
            if preset in _STORE_ANALYSIS_PRESETS:
                opts["x264-params"] = STORE_X264_ANALYSIS
        elif codec == "libx265":
            opts["x265-params"] = "pools=none:frame-threads=1"
        stream.options = opts
        tb = Fraction(1) / rate
        n = 0
        for i, frame in enumerate(_chain(first, rest)):
            frame = _check(frame, first.shape, i)
            if pix_fmt == "yuv420p":  # converted here, not by swscale inside stream.encode (rgb_to_i420)
                vf = av.VideoFrame.from_numpy_buffer(rgb_to_i420(frame), format="yuv420p")  # no copy
            else:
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
