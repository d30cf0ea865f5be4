"""The shard-sample codec: the one definition of a mixture sample's tar members, for the writer and every reader.

One sample (key ``<dataset_index>_<episode_id>_<t0>_r<rep>``, no dots; members ``<key>.<ext>``):

    000.jpg|png ... (F-1)   F frames of the clip, RGB (F = the mixture's clip_frames)
    state.npy               float32 [(F-1)K+1, Ds]: states of steps t0 .. t0+(F-1)K   (Ds = 0: none)
    action.npy              float32 [(F-1)K, Da]:   actions of steps t0 .. t0+(F-1)K-1 (Da = 0: none)
    json                    metadata (schemas/shard_sample.json), canonical: keys sorted, no spaces

:func:`encode_members` is what ``pipeline.mixture.shards`` writes; :func:`decode_members` is what the
WebDataset reader (``pipeline.mixture.reader``), :class:`ShardIndex` (random access, used by LAM
training) and anything else that opens a shard decode. Bytes are deterministic: npy without pickle,
canonical JSON, OpenCV JPEG/PNG with fixed parameters.

Beside each shard the writer puts its member index (``<shard>.index.json``, :func:`member_index`: the
shard's size and sha256, and per sample its key and each member's byte offset and size), so random
access on an object store needs no scan of the tar: :class:`ShardIndex` reads the index and then one
byte range per sample.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import tarfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from pipeline import storage
from pipeline.layout import shard_index_of

FRAME = re.compile(r"^(\d{3})\.(jpg|jpeg|png)$")
REQUIRED_META = ("stride", "dataset_id", "dataset_index", "control_hz", "has_proprio")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class ShardDataError(ValueError):
    """A shard or one of its samples does not have the mixture layout (names the shard and key)."""


# ------------------------------------------------------------------------------------------ encoding
def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def encode_image(frame: np.ndarray, encoding: str, quality: int) -> bytes:
    bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
    if encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"cannot encode a {frame.shape} frame as {encoding}")
    return buf.tobytes()


def encode_members(
    key: str,
    frames: np.ndarray,
    state: np.ndarray,
    action: np.ndarray,
    record: dict[str, Any],
    encoding: str,
    quality: int,
) -> dict[str, bytes | str]:
    """The tar members of one sample (``__key__`` first, as ``webdataset.TarWriter`` takes them)."""
    ext = "jpg" if encoding == "jpeg" else "png"
    out: dict[str, bytes | str] = {"__key__": key}
    for j, f in enumerate(frames):
        out[f"{j:03d}.{ext}"] = encode_image(f, encoding, quality)
    out["state.npy"] = npy_bytes(state.astype(np.float32))
    out["action.npy"] = npy_bytes(action.astype(np.float32))
    out["json"] = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
    return out


class ShardTarWriter:
    """Samples into a tar stream the way ``webdataset.TarWriter`` writes them (members ``<key>.<ext>`` in
    sorted order, USTAR), with fixed headers: mtime 0, uid/gid 0, uname/gname ``user``, mode 0444. Written
    with ``tarfile`` itself, so writers do not import webdataset (and with it torch, 1.4 s here)."""

    def __init__(self, fileobj, user: str = "villax"):
        self.user = user
        self.tar = tarfile.open(fileobj=fileobj, mode="w|", format=tarfile.USTAR_FORMAT)

    def write(self, members: dict[str, bytes | str]) -> None:
        key = members["__key__"]
        for ext in sorted(members):
            if ext.startswith("_"):
                continue
            data = members[ext]
            data = data.encode("utf-8") if isinstance(data, str) else data
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size, info.mtime, info.mode, info.uname, info.gname = len(data), 0, 0o444, self.user, self.user
            self.tar.addfile(info, io.BytesIO(data))

    def close(self) -> None:
        self.tar.close()

    def abort(self) -> None:
        """Give up the tar (its file is being discarded): closed now, errors ignored, so that nothing is
        written later, when the garbage collector would otherwise close the stream into a closed file."""
        with contextlib.suppress(Exception):
            self.tar.close()


# ------------------------------------------------------------------------------------------ decoding
def decode_image(data: bytes, where: str = "shard sample") -> np.ndarray:
    """JPEG/PNG bytes -> uint8 RGB [H, W, 3].

    PNGs fall back to Pillow when OpenCV fails on valid data: in this environment OpenCV's libpng
    binds to decord's bundled zlib 1.2.3 when ``decord`` is imported before ``cv2``, and then every
    PNG decode fails with "libpng error: bad parameters to zlib"."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is not None:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if data[:8] == _PNG_MAGIC:
        # Pillow only for this fallback, imported here: it comes with matplotlib and is not a declared dependency
        try:
            from PIL import Image

            return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        except Exception as exc:  # any decoder failure is a bad sample
            raise ShardDataError(f"{where}: not a decodable image ({exc})") from exc
    raise ShardDataError(f"{where} is not a decodable image")


def decode_members(members: dict[str, bytes], where: str) -> dict[str, Any]:
    """Raw members (ext -> bytes) -> {"frames": uint8 [F, H, W, 3], "state", "action", "meta"}."""
    frames: list[tuple[int, np.ndarray]] = []
    out: dict[str, Any] = {}
    for ext, data in members.items():
        m = FRAME.match(ext)
        if m:
            frames.append((int(m.group(1)), decode_image(data, f"{where}: {ext}")))
        elif ext in ("state.npy", "action.npy"):
            try:
                out[ext[:-4]] = np.load(io.BytesIO(data), allow_pickle=False).astype(np.float32, copy=False)
            except (ValueError, EOFError) as exc:  # not an npy array (EOFError: empty or cut short)
                raise ShardDataError(f"{where}: {ext}: {exc}") from exc
        elif ext == "json":
            try:
                out["meta"] = json.loads(data)
            except json.JSONDecodeError as exc:
                raise ShardDataError(f"{where}: json: {exc}") from exc
    missing = [e for e in ("json", "state", "action") if (e if e != "json" else "meta") not in out]
    if missing or not frames:
        raise ShardDataError(f"{where}: sample lacks {missing or ['frames NNN.jpg|png']}")
    frames.sort(key=lambda t: t[0])
    if [j for j, _ in frames] != list(range(len(frames))):
        raise ShardDataError(f"{where}: frames are not numbered 000..{len(frames) - 1:03d}")
    out["frames"] = np.stack([f for _, f in frames])
    lacking = [k for k in REQUIRED_META if k not in out["meta"]]
    if lacking:
        raise ShardDataError(f"{where}: json lacks {lacking}")
    return out


# ------------------------------------------------------------------------------------------ random access
INDEX_FORMAT = 1
_INDEX_THREADS = 16  # member indices are small: reading them is latency-bound on object stores


@dataclass(frozen=True)
class _Sample:
    path: str
    key: str
    offset: int  # first byte of the sample's first member
    members: tuple[tuple[str, int, int], ...]  # (ext, offset, size) in tar order


class ShardIndex:
    """Random access to the samples of a list of shards (local paths or object-store URIs).

    Where a shard's member index lies beside it (``<shard>.index.json``, written with every mixture
    shard: :func:`member_index`), indexing a shard costs two small requests (the index, and the
    shard's size to check the index belongs to these bytes); a tar without one (written by other
    tools) is scanned once (on an object store: one download into the bounded local cache). A sample
    is then one read of its contiguous byte range (one ranged GET). Samples are numbered shard by
    shard in the given order, in tar order inside a shard. Picklable: the index travels to Ray Train
    workers, which read the bytes themselves."""

    def __init__(self, paths: list[str]):
        self.paths = list(paths)
        self.samples: list[_Sample] = []
        if not self.paths:
            return
        with ThreadPoolExecutor(min(_INDEX_THREADS, len(self.paths))) as pool:
            for samples in pool.map(_index_of, self.paths):
                self.samples.extend(samples)

    def __len__(self) -> int:
        return len(self.samples)

    def _members(self, i: int, only: str | None = None) -> dict[str, bytes]:
        s = self.samples[i]
        picked = [m for m in s.members if only is None or m[0] == only]
        start = min(m[1] for m in picked)
        end = max(m[1] + m[2] for m in picked)
        blob = storage.read_range(s.path, start, end - start)
        return {ext: blob[off - start : off - start + size] for ext, off, size in picked}

    def meta(self, i: int) -> dict[str, Any]:
        """Only the JSON metadata of sample i (no image decoding)."""
        return json.loads(self._members(i, "json")["json"])

    def read(self, i: int) -> dict[str, Any]:
        """-> {"frames": uint8 [F, H, W, 3] RGB, "state": [(F-1)K+1, Ds], "action": [(F-1)K, Da],
        "meta": dict, "key": str}."""
        s = self.samples[i]
        return dict(decode_members(self._members(i), f"{s.path}: sample {s.key!r}"), key=s.key)


def member_index(local_tar: str, where: str, nbytes: int, sha256: str) -> str:
    """The member index of a finished tar (a local file), as the JSON text written beside the shard."""
    samples = _scan_local(local_tar, where)
    doc = dict(
        format=INDEX_FORMAT,
        bytes=int(nbytes),
        sha256=sha256,
        samples=[[s.key, s.offset, [list(m) for m in s.members]] for s in samples],
    )
    return json.dumps(doc, separators=(",", ":"))


def _index_of(path: str) -> list[_Sample]:
    try:
        text = storage.read_text(shard_index_of(path))
    except FileNotFoundError:
        with storage.local_copy(path) as local:
            return _scan_local(local, path)
    try:
        doc = json.loads(text)
        if doc.get("format") != INDEX_FORMAT:
            raise ValueError(f"index format {doc.get('format')!r}, this code reads {INDEX_FORMAT}")
        size = storage.size(path)
        if size is None:
            raise FileNotFoundError(f"{path}: no such shard (its index exists)")
        if size != doc["bytes"]:
            raise ValueError(f"the index describes {doc['bytes']} bytes, the shard has {size}")
        return [
            _Sample(path, key, int(offset), tuple((str(e), int(o), int(n)) for e, o, n in members))
            for key, offset, members in doc["samples"]
        ]
    except (ValueError, KeyError, TypeError) as exc:
        raise ShardDataError(f"{shard_index_of(path)}: not a usable member index ({exc})") from exc


def _scan_local(local: str, path: str) -> list[_Sample]:
    """The samples of a local tar (``path`` names it in messages and in the index)."""
    groups: dict[str, list[tuple[str, int, int]]] = {}
    try:
        with tarfile.open(local, "r:") as tar:
            for m in tar:
                if not m.isfile():
                    continue
                name = m.name.rsplit("/", 1)[-1]
                key, dot, ext = name.partition(".")
                if not dot:
                    raise ShardDataError(f"{path}: member {m.name!r} has no extension")
                groups.setdefault(key, []).append((ext, m.offset_data, m.size))
    except (OSError, tarfile.TarError) as exc:
        if storage.is_infrastructure(exc):
            raise
        raise ShardDataError(f"{path}: not a readable tar shard ({exc})") from exc
    out = []
    for key, members in groups.items():
        exts = {e for e, _, _ in members}
        missing = [e for e in ("json", "state.npy", "action.npy") if e not in exts]
        if missing or not any(FRAME.match(e) for e in exts):
            raise ShardDataError(f"{path}: sample {key!r} lacks {missing or ['frames NNN.jpg|png']}")
        out.append(_Sample(path, key, min(o for _, o, _ in members), tuple(members)))
    return out
