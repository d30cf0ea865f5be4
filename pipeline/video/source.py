"""Where a video's bytes are: a local file as it is, or an object-store file through the bounded local cache.

    v = source.version(uri)              # stat / HEAD: BadInput missing_file | zero_byte, StorageError if unreachable
    with source.local_path(uri) as p:    # a local path for decord / PyAV (remote: one GET into the node's cache)
        ...

The line between infrastructure and data runs here: a file that cannot be *downloaded* raises
:class:`pipeline.storage.StorageError` (never a BadInput); one that downloads but cannot be decoded is
the decoder's BadInput, raised by the callers in :mod:`pipeline.video.probe` and :mod:`pipeline.video.decode`.
Messages always name ``uri``, never the cache path (:func:`local_path` rewrites the BadInput raised
inside its block).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass

import pyarrow.fs as pafs

from pipeline import storage
from pipeline.errors import BadInput


@dataclass(frozen=True)
class Version:
    """One version of a file: what per-process caches (frame times, probes) are keyed by."""

    uri: str
    size: int
    mtime_ns: int


def version(uri: str) -> Version:
    """The file's size and modification time; BadInput ``missing_file`` / ``zero_byte`` before any decoder sees it."""
    if storage.is_remote(uri):
        info = storage.info(uri)  # StorageError when the store cannot answer
        if info.type != pafs.FileType.File:
            raise BadInput("missing_file", f"{uri}: video file not found", uri)
        size, mtime = int(info.size), int(info.mtime_ns or 0)
        key = uri
    else:
        if not os.path.isfile(uri):
            raise BadInput("missing_file", f"{uri}: video file not found", uri)
        st = os.stat(uri)
        size, mtime, key = int(st.st_size), int(st.st_mtime_ns), os.path.abspath(uri)
    if size == 0:
        raise BadInput("zero_byte", f"{uri}: video file is empty (0 bytes)", uri)
    return Version(key, size, mtime)


@contextlib.contextmanager
def local_path(uri: str, v: Version | None = None) -> Iterator[str]:
    """A local file holding ``uri``'s bytes for the duration of the block (local paths as they are).

    ``v``: the version :func:`version` just returned, so the copy costs no second HEAD."""
    if not storage.is_remote(uri):
        yield uri
        return
    with contextlib.ExitStack() as stack:
        try:
            known = (v.size, v.mtime_ns) if v is not None else None
            path = stack.enter_context(storage.local_copy(uri, known))
        except FileNotFoundError:  # deleted between the HEAD and the GET
            raise BadInput("missing_file", f"{uri}: video file not found", uri) from None
        try:
            yield path
        except BadInput as exc:  # decoder messages quote the file they opened: name the URI instead
            if path not in exc.message and path not in exc.path:
                raise
            raise BadInput(
                exc.reason, exc.message.replace(path, uri), exc.path.replace(path, uri), exc.episode
            ) from None
