"""Local copies of remote files for programs that can only open a path (decord, PyAV seeking, h5py, torch).

    with storage.local_copy("s3://bucket/ep.mp4") as path:    # a local path as is; a remote file cached
        frames = decord.VideoReader(path)[...]

The cache is a folder per machine (``VILLAX_CACHE_DIR``, default ``<tmp>/villax-cache-<uid>``) shared by
every process on it, bounded by ``VILLAX_CACHE_BYTES`` (default 2 GiB): after each download the least
recently used entries not in use are deleted until the folder fits. A file in use is held with a shared
``flock``, so another process never evicts it under a reader; a file larger than the whole budget is
downloaded to a private temporary file and deleted after use. Entries are keyed by URI, size and
modification time, so a rewritten object is fetched again. One GET per file (not per frame).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from collections.abc import Iterator

import pyarrow.fs as pafs

from pipeline.fingerprint import stable_id
from pipeline.storage import fs as _fs


def cache_dir() -> str:
    d = os.environ.get("VILLAX_CACHE_DIR") or os.path.join(tempfile.gettempdir(), f"villax-cache-{os.getuid()}")
    os.makedirs(d, exist_ok=True)
    return d


def cache_budget() -> int:
    return int(float(os.environ.get("VILLAX_CACHE_BYTES", str(2 << 30))))


def _download(uri: str, target: str) -> None:
    fs, path = _fs.filesystem(uri)

    def get() -> None:
        tmp = _fs.tmp_name(target)
        try:
            with fs.open_input_stream(path) as src, open(tmp, "wb") as dst:
                while chunk := src.read(8 << 20):
                    dst.write(chunk)
            os.replace(tmp, target)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)

    _fs.call("download", uri, get)


def _evict(directory: str, budget: int, keep: str) -> None:
    entries = []
    for name in os.listdir(directory):
        p = os.path.join(directory, name)
        if p == keep or _fs.is_temporary(name) or name.endswith(".lock"):
            continue
        with contextlib.suppress(FileNotFoundError):
            st = os.stat(p)
            entries.append((st.st_mtime, st.st_size, p))
    total = sum(e[1] for e in entries) + (os.path.getsize(keep) if os.path.exists(keep) else 0)
    for _, nbytes, p in sorted(entries):
        if total <= budget:
            break
        try:
            with open(p, "rb") as f:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # in use by a reader: skip it
                os.unlink(p)
                total -= nbytes
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.splitext(p)[0] + ".lock")
        except (BlockingIOError, FileNotFoundError):
            continue


@contextlib.contextmanager
def local_copy(uri: str, known: tuple[int, int] | None = None) -> Iterator[str]:
    """A local path holding ``uri``'s bytes for the duration of the block (see the module docstring).

    ``known``: the file's (size, mtime_ns) when the caller has just stat'ed it, which saves the HEAD."""
    if not _fs.is_remote(uri):
        yield _fs.filesystem(uri)[1]
        return
    if known is None:
        info = _fs.info(uri)
        if info.type != pafs.FileType.File:
            raise FileNotFoundError(f"{uri}: no such file")
        known = (int(info.size), int(info.mtime_ns or 0))
    size, mtime_ns = known
    budget = cache_budget()
    if size > budget:
        with tempfile.TemporaryDirectory(prefix="villax-get-") as d:
            target = os.path.join(d, _fs.basename(uri))
            _download(uri, target)
            yield target
        return
    key = stable_id(f"{uri}|{size}|{mtime_ns}", length=24)
    directory = cache_dir()
    ext = os.path.splitext(_fs.basename(uri))[1]
    target = os.path.join(directory, key + ext)
    with open(os.path.join(directory, key + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one download per entry, whichever process asks first
        if not os.path.exists(target) or os.path.getsize(target) != size:
            _download(uri, target)
        held = open(target, "rb")
        fcntl.flock(held, fcntl.LOCK_SH)
        os.utime(target)  # recency for the LRU
        fcntl.flock(lock, fcntl.LOCK_UN)
    try:
        _evict(directory, budget, target)
        yield target
    finally:
        held.close()


@contextlib.contextmanager
def local_tree(uri: str) -> Iterator[str]:
    """A local folder holding a copy of folder ``uri`` (small trees: model checkpoints, configs)."""
    if not _fs.is_remote(uri):
        yield _fs.filesystem(uri)[1]
        return
    files = _fs.list_sizes(uri, recursive=True)
    if not files:
        raise FileNotFoundError(f"{uri}: no such folder (or it is empty)")
    with tempfile.TemporaryDirectory(prefix="villax-tree-") as d:
        base = uri.rstrip("/") + "/"
        for f, _ in files:
            rel = f[len(base) :]
            local = os.path.join(d, *rel.split("/"))
            os.makedirs(os.path.dirname(local), exist_ok=True)
            _download(f, local)
        yield d
