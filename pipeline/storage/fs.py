"""Local paths and object-store URIs (``s3://``, ``gs://``) through pyarrow file systems, with retries.

Object-store settings come from the standard variables: ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION`` (or ``AWS_REGION``). ``VILLAX_STORAGE_RETRIES``
(default 5 attempts) and ``VILLAX_STORAGE_BACKOFF_S`` (first wait, default 0.5 s, doubling up to 8 s)
tune the retries of :func:`call`, which every operation here goes through.

Writes: nothing half-written is visible under its final name. Locally a file is written to a
temporary name beside the target and renamed into place. Object stores have no rename, but an object
only appears when its upload completes, so there the final key is written directly (a kill leaves at
most an invisible, unfinished multipart upload). Several files become visible together only through
a marker written last (:mod:`pipeline.engine.commit`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.fs as pafs

from pipeline import faults
from pipeline.storage.errors import StorageError, is_infrastructure

log = logging.getLogger(__name__)
T = TypeVar("T")


def _retry_settings() -> tuple[int, float]:
    return (
        max(1, int(os.environ.get("VILLAX_STORAGE_RETRIES", "5"))),
        float(os.environ.get("VILLAX_STORAGE_BACKOFF_S", "0.5")),
    )


def call(op: str, uri: str, fn: Callable[[], T]) -> T:
    """Run one storage operation, retrying infrastructure errors; StorageError when they persist.

    ``FileNotFoundError`` is raised at once (an answer, not a failure), except that a missing bucket
    is a StorageError: pyarrow reports both the same way."""
    attempts, wait = _retry_settings()
    for attempt in range(1, attempts + 1):
        try:
            faults.point(f"storage.{op}")  # a fault plan's ENOSPC / EIO arrives here, as the OS's would
            return fn()
        except StorageError:
            raise
        except FileNotFoundError:
            if is_remote(uri) and not _bucket_exists(uri):
                raise StorageError(uri, op, f"bucket '{_bucket(uri)}' does not exist") from None
            raise
        except Exception as exc:
            if not is_infrastructure(exc):
                raise
            if attempt == attempts:
                raise StorageError(uri, op, exc, attempts) from exc
            log.warning("%s: %s failed (%s); retry %d of %d in %.1f s", uri, op, exc, attempt, attempts - 1, wait)
            time.sleep(wait)
            wait = min(wait * 2, 8.0)
    raise AssertionError("unreachable")


# ------------------------------------------------------------------------------------------ file systems
_FS_CACHE: dict[tuple, pafs.FileSystem] = {}
_FS_LOCK = threading.Lock()


def is_remote(uri: str) -> bool:
    """True for a URI with a scheme (``s3://``, ``gs://``, ...); ``file://`` counts as local."""
    return "://" in uri and not uri.startswith("file://")


def _bucket(uri: str) -> str:
    return uri.split("://", 1)[1].split("/", 1)[0]


_BUCKETS_SEEN: set[tuple[str, str]] = set()


def _bucket_exists(uri: str) -> bool:
    """Whether ``uri``'s bucket exists; a positive answer is kept for the process (one request per bucket)."""
    key = (uri.split("://", 1)[0], _bucket(uri))
    if key in _BUCKETS_SEEN:
        return True
    fs, _ = filesystem(uri)
    try:
        found = fs.get_file_info(_bucket(uri)).type != pafs.FileType.NotFound
    except OSError:
        return True  # cannot tell: let the original error stand
    if found:
        _BUCKETS_SEEN.add(key)
    return found


def _s3() -> pafs.FileSystem:
    """An S3 file system from the standard AWS variables (pyarrow's own retries kept short: ours wrap them)."""
    # allow_delayed_open: a small object is then one PUT instead of a 3-request multipart upload (a
    # missing bucket is reported at close instead of at open, still as a StorageError after retries).
    kwargs: dict[str, Any] = dict(
        retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=2),
        allow_delayed_open=True,
        connect_timeout=float(os.environ.get("VILLAX_S3_CONNECT_TIMEOUT_S", "5")),
        request_timeout=float(os.environ.get("VILLAX_S3_REQUEST_TIMEOUT_S", "60")),
    )
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if endpoint:
        kwargs["endpoint_override"] = endpoint
        if endpoint.startswith("http://"):
            kwargs["scheme"] = "http"
    region = os.environ.get("AWS_DEFAULT_REGION") or os.environ.get("AWS_REGION")
    if region:
        kwargs["region"] = region
    return pafs.S3FileSystem(**kwargs)


def filesystem(uri: str) -> tuple[pafs.FileSystem, str]:
    """(file system, path inside it) for a local path or a URI such as ``s3://bucket/key``.

    File systems are cached per scheme, bucket and environment (making an S3 client costs a few ms and
    a connection pool)."""
    if not is_remote(uri):
        path = uri[len("file://") :] if uri.startswith("file://") else uri
        return pafs.LocalFileSystem(), os.path.abspath(path)
    scheme, rest = uri.split("://", 1)
    env = tuple(
        os.environ.get(k)
        for k in (
            "AWS_ENDPOINT_URL",
            "AWS_ENDPOINT_URL_S3",
            "AWS_DEFAULT_REGION",
            "AWS_REGION",
            "AWS_ACCESS_KEY_ID",
            "VILLAX_S3_CONNECT_TIMEOUT_S",
            "VILLAX_S3_REQUEST_TIMEOUT_S",
        )
    )
    key = (scheme, env) if scheme == "s3" else (scheme, rest.split("/", 1)[0], env)
    with _FS_LOCK:
        fs = _FS_CACHE.get(key)
        if fs is None:
            if scheme == "s3":
                fs = _s3()
            else:
                try:
                    fs = pafs.FileSystem.from_uri(uri)[0]
                except (pa.ArrowInvalid, pa.ArrowNotImplementedError, ValueError):
                    # Imported here: fsspec costs 0.085 s to import (measured) in every process that touches
                    # storage (every Ray worker), and serves only schemes pyarrow has no file system for.
                    import fsspec

                    fs = pafs.PyFileSystem(pafs.FSSpecHandler(fsspec.filesystem(scheme)))
            _FS_CACHE[key] = fs
    return fs, rest.rstrip("/")


def join(base: str, *parts: str) -> str:
    return "/".join([base.rstrip("/"), *[p.strip("/") for p in parts if p]])


def parent(uri: str) -> str:
    return uri.rstrip("/").rsplit("/", 1)[0]


def basename(uri: str) -> str:
    return uri.rstrip("/").rsplit("/", 1)[-1]


def _uri_of(uri: str, path: str) -> str:
    """The URI of ``path`` (a path inside ``uri``'s file system)."""
    if not is_remote(uri):
        return path
    return uri.split("://", 1)[0] + "://" + path


def is_temporary(name: str) -> bool:
    return ".tmp-" in basename(name)


# ------------------------------------------------------------------------------------------ queries
def info(uri: str) -> pafs.FileInfo:
    """The file's info (type NotFound when absent). A missing bucket is a StorageError, not an absent file."""
    fs, path = filesystem(uri)
    i = call("stat", uri, lambda: fs.get_file_info(path))
    if i.type == pafs.FileType.NotFound and is_remote(uri) and not _bucket_exists(uri):
        raise StorageError(uri, "stat", f"bucket '{_bucket(uri)}' does not exist")
    return i


def exists(uri: str) -> bool:
    return info(uri).type != pafs.FileType.NotFound


def size(uri: str) -> int | None:
    """Size in bytes of a file, None when there is none."""
    i = info(uri)
    return int(i.size) if i.type == pafs.FileType.File else None


def list_files(uri: str, suffix: str = "", recursive: bool = False) -> list[str]:
    """Sorted URIs of the files under ``uri`` ending in ``suffix`` (no temporary files); [] if absent."""
    return [u for u, _ in list_sizes(uri, suffix, recursive)]


def list_sizes(uri: str, suffix: str = "", recursive: bool = False) -> list[tuple[str, int]]:
    """(URI, size) of the files under ``uri`` (one LIST request per 1000 keys on object stores)."""
    fs, path = filesystem(uri)
    sel = pafs.FileSelector(path, recursive=recursive, allow_not_found=True)
    infos = call("list", uri, lambda: fs.get_file_info(sel))
    return sorted(
        (_uri_of(uri, i.path), int(i.size))
        for i in infos
        if i.type == pafs.FileType.File and i.path.endswith(suffix) and not is_temporary(i.path)
    )


def list_dirs(uri: str) -> list[str]:
    """Sorted names of the folders directly under ``uri`` (on object stores: common key prefixes)."""
    fs, path = filesystem(uri)
    sel = pafs.FileSelector(path, recursive=False, allow_not_found=True)
    infos = call("list", uri, lambda: fs.get_file_info(sel))
    return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory)


# ------------------------------------------------------------------------------------------ reading
def read_bytes(uri: str) -> bytes:
    fs, path = filesystem(uri)

    def read() -> bytes:
        with fs.open_input_stream(path) as f:
            return f.read()

    return call("read", uri, read)


def read_text(uri: str) -> str:
    return read_bytes(uri).decode("utf-8")


def read_range(uri: str, offset: int, length: int) -> bytes:
    """``length`` bytes at ``offset`` (one ranged GET on object stores)."""
    fs, path = filesystem(uri)

    def read() -> bytes:
        with fs.open_input_file(path) as f:
            return f.read_at(length, offset)

    return call("read", uri, read)


def open_input_file(uri: str):
    """A random-access file (seek/read_at; ranged GETs on object stores) for Parquet, tar or h5py."""
    fs, path = filesystem(uri)
    return call("open", uri, lambda: fs.open_input_file(path))


# ------------------------------------------------------------------------------------------ writing
def tmp_name(path: str) -> str:
    head, tail = os.path.split(path)
    return os.path.join(head, f".{tail}.tmp-{uuid.uuid4().hex[:8]}")


@contextlib.contextmanager
def atomic_output(uri: str) -> Iterator[tuple[pafs.FileSystem, str]]:
    """Yield (fs, path to write); the file appears under ``uri`` only if the block completes.

    Local: a temporary name beside the target, renamed into place. Object store: a local temporary
    file, uploaded when the block completes. (Writing the object directly is not safe: pyarrow's S3
    stream completes the upload when it is closed, also by an exception, which would publish a
    truncated object.) The upload is retried; the block itself is not."""
    if is_remote(uri):
        with tempfile.TemporaryDirectory(prefix="villax-up-") as d:
            local = os.path.join(d, basename(uri))
            yield pafs.LocalFileSystem(), local
            upload(local, uri)
        return
    fs, path = filesystem(uri)
    call("mkdir", uri, lambda: fs.create_dir(os.path.dirname(path), recursive=True))
    tmp = tmp_name(path)
    try:
        yield fs, tmp
        call("rename", uri, lambda: fs.move(tmp, path))
    except BaseException:
        with contextlib.suppress(Exception):
            fs.delete_file(tmp)
        raise


@contextlib.contextmanager
def atomic_local_path(uri: str) -> Iterator[str]:
    """For writers that need a real local file (MP4 encoders, tar writers): a local path to write,
    published to ``uri`` when the block completes (see :func:`atomic_output`). A full or read-only disk
    under the writer (an OSError :func:`is_infrastructure` accepts) is a StorageError naming ``uri``: a
    plain write error names no file."""
    with atomic_output(uri) as (_, path):
        try:
            yield path
        except OSError as exc:
            if not is_infrastructure(exc):
                raise
            raise StorageError(uri, "write", exc) from exc


def write_with(uri: str, writer: Callable[[pafs.FileSystem, str], None]) -> None:
    """``writer(fs, path)`` under :func:`atomic_output`; locally retried as a whole on infrastructure errors
    (a full disk freed in the meantime), remotely the upload is."""
    if is_remote(uri):
        with atomic_output(uri) as (fs, path):
            writer(fs, path)
        return

    def attempt() -> None:
        with atomic_output(uri) as (fs, path):
            writer(fs, path)

    call("write", uri, attempt)


def write_bytes(uri: str, data: bytes) -> None:
    """Write ``data`` (already complete in memory) atomically: on object stores one retried PUT."""
    if not is_remote(uri):
        write_with(uri, lambda fs, path: _put(fs, path, data))
        return
    fs, path = filesystem(uri)
    call("write", uri, lambda: _put(fs, path, data))


def _put(fs: pafs.FileSystem, path: str, data: bytes) -> None:
    with fs.open_output_stream(path) as f:
        f.write(data)


def write_text(uri: str, text: str) -> None:
    write_bytes(uri, text.encode("utf-8"))


def upload(local_path: str, uri: str) -> None:
    """Copy a finished local file to ``uri`` (retried; locally a copy under a temporary name, renamed)."""
    if not is_remote(uri):
        write_with(uri, lambda fs, path: shutil.copyfile(local_path, path))
        return
    fs, path = filesystem(uri)

    def put() -> None:
        with open(local_path, "rb") as src, fs.open_output_stream(path) as dst:
            shutil.copyfileobj(src, dst, 8 << 20)

    call("upload", uri, put)


def makedirs(uri: str) -> None:
    if is_remote(uri):
        return  # object stores have no folders: a key's prefix exists when the key does
    os.makedirs(filesystem(uri)[1], exist_ok=True)


def delete(uri: str) -> None:
    """Delete a file; nothing if absent."""
    fs, path = filesystem(uri)

    def rm() -> None:
        with contextlib.suppress(FileNotFoundError):
            fs.delete_file(path)

    call("delete", uri, rm)


def delete_tree(uri: str) -> None:
    """Delete a folder (a key prefix) and everything under it; nothing if absent."""
    fs, path = filesystem(uri)

    def rm() -> None:
        if fs.get_file_info(path).type != pafs.FileType.NotFound:
            fs.delete_dir(path)

    call("delete", uri, rm)


def copy_tree(src: str, dst: str) -> None:
    """Copy a folder to another place, possibly on another file system (checkpoints, logs)."""
    sfs, spath = filesystem(src)
    dfs, dpath = filesystem(dst)
    call("copy", dst, lambda: pafs.copy_files(spath, dpath, source_filesystem=sfs, destination_filesystem=dfs))
