"""Leases: one writer at a time per output scope, on a local disk and on an object store.

    with lease.hold(StoreLayout(root).label_lease("v1"), "label stage"):   # LeaseHeld if another run has it
        ...                                                                 # LeaseLost if it was lost meanwhile

A lease is one small object in the folder it guards (``<scope>/_lease.json``: the ``*.lease`` templates of
:mod:`pipeline.layout`), holding its holder's record: host, pid, start, what runs and its command line, so
a refused run can say who holds the scope.

- **Local folder**: ``flock`` on that file. The kernel releases the lock when the holder exits, however
  it exits (SIGKILL included): a killed run never blocks the next one. Each holder rewrites the record;
  a normal release deletes the file.
- **S3** (``s3://``): no lock and no atomic rename, so an *expiring* lease. It is created with a
  conditional PUT (``If-None-Match: *``: of two creators exactly one wins), renewed by a heartbeat thread
  every ``VILLAX_LEASE_RENEW_S`` (default TTL / 4) with ``If-Match: <etag>``, and deleted on release with
  ``If-Match``. A lease not renewed for its TTL (``VILLAX_LEASE_TTL_S``, default 60 s, recorded in the
  lease) may be taken over, again with ``If-Match``, so two takers cannot both win. Its age is judged by
  the store's clock alone (the response's ``Date`` minus the object's ``Last-Modified``), never by
  comparing two machines' clocks. The holder counts itself lost once it has not renewed for the TTL
  minus a margin (before anyone may take over), and as soon as a renewal finds the lease replaced.
- **Other object stores** (``gs://``, ...): the same expiring lease through :mod:`pipeline.storage`,
  without conditional writes: best effort (a warning says so).

Holding a lease the process already holds is re-entrant (counted). A run that lost its lease stops,
loudly: the heartbeat prints the loss at once, :meth:`Lease.check` raises :class:`LeaseLost`, and the
engine checks the lease covering a scope before every marker it publishes (the driver from memory, a Ray
worker by reading the lease object: :class:`LeaseGuard`), so nothing more is committed.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import os
import shlex
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime
from typing import Any

from pipeline import storage
from pipeline.errors import LeaseHeld, LeaseLost
from pipeline.layout import lease_at

log = logging.getLogger(__name__)

LEASE_VERSION = 1
DEFAULT_TTL_S = 60.0


def ttl_s() -> float:
    """The TTL new S3 leases get (``VILLAX_LEASE_TTL_S``); the store's clock has 1-second resolution."""
    v = float(os.environ.get("VILLAX_LEASE_TTL_S", DEFAULT_TTL_S))
    if v < 2:
        raise ValueError(f"VILLAX_LEASE_TTL_S={v}: a lease's TTL is at least 2 s")
    return v


def renew_every_s(ttl: float) -> float:
    v = os.environ.get("VILLAX_LEASE_RENEW_S")
    return float(v) if v else ttl / 4


def _margin(ttl: float) -> float:
    """How long before a taker could take over the holder stops: 1 s for ``Last-Modified``'s whole seconds,
    plus headroom."""
    return 1.0 + min(5.0, ttl / 10)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def command_line() -> str:
    """This process's command line as people typed it (``villax ...`` for ``python -m pipeline.cli ...``)."""
    argv = list(sys.argv) or ["python"]
    head = argv[0].replace(os.sep, "/")
    name = "villax" if head.endswith(("/villax", "pipeline/cli/__main__.py")) else os.path.basename(head)
    text = shlex.join([name or "python", *argv[1:]])
    return text if len(text) <= 400 else text[:397] + "..."


def describe(holder: dict[str, Any] | None) -> str:
    """Who holds a lease, in words."""
    if not holder:
        return "another run (its holder record is not written yet)"
    return (
        f"{holder.get('what') or 'a run'}: `{holder.get('command', '?')}` (host {holder.get('host', '?')}, "
        f"pid {holder.get('pid', '?')}, since {holder.get('started_at', '?')})"
    )


def _parse(data: bytes | str | None) -> dict[str, Any] | None:
    if not data:
        return None
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


class _Busy(Exception):
    """Another holder has it (``age``/``ttl``: for an expiring lease)."""

    def __init__(self, holder: dict[str, Any] | None, age: float | None = None, ttl: float | None = None):
        self.holder, self.age, self.ttl = holder, age, ttl


class _Taken(Exception):
    """The lease is no longer ours (replaced, deleted)."""

    def __init__(self, holder: dict[str, Any] | None):
        self.holder = holder


# ------------------------------------------------------------------------------------------------ local
class _LocalLock:
    """``flock`` on the lease file; the record inside names the holder."""

    expires = False

    def __init__(self, uri: str):
        self.path = storage.filesystem(uri)[1]
        self.fd: int | None = None
        self.made: list[str] = []  # folders this lease created (removed again on release when empty)

    def _makedirs(self) -> None:
        d, missing = os.path.dirname(self.path), []
        while d and not os.path.isdir(d):
            missing.append(d)
            d = os.path.dirname(d)
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        self.made = missing

    def _holder_of(self, fd: int) -> dict[str, Any] | None:
        # The holder writes its record right after locking: give it a moment before saying "not written yet".
        for _ in range(25):
            doc = _parse(os.pread(fd, 1 << 16, 0))
            if doc is not None:
                return doc
            time.sleep(0.02)
        return None

    def _same(self, fd: int) -> bool:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return False
        mine = os.fstat(fd)
        return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)

    def acquire(self, body: bytes) -> None:
        try:
            self._acquire(body)
        except OSError as exc:  # a read-only or full disk, permissions: the storage failed, not the lease
            raise storage.StorageError(self.path, "lease", exc) from exc

    def _acquire(self, body: bytes) -> None:
        for _ in range(50):
            self._makedirs()
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except FileNotFoundError:  # its folder was removed by a holder releasing meanwhile
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder_of(fd)
                os.close(fd)
                raise _Busy(holder) from None
            if not self._same(fd):  # released (unlinked) by its holder between our open and our lock
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.pwrite(fd, body, 0)
            self.fd = fd
            return
        raise _Busy(None)

    def verify(self) -> None:
        """Still ours? (Nobody can take a flock away; the file can be deleted or replaced by hand.)"""
        if self.fd is not None and not self._same(self.fd):
            raise _Taken(self.read())

    def renew(self, body: bytes) -> None:  # pragma: no cover - local leases do not expire
        self.verify()

    def read(self) -> dict[str, Any] | None:
        try:
            with open(self.path, "rb") as f:
                return _parse(f.read())
        except FileNotFoundError:
            return None

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            if self._same(self.fd):
                os.unlink(self.path)  # while still locked: a waiter that opened it sees it replaced, retries
        finally:
            os.close(self.fd)
            self.fd = None
        for d in self.made:  # deepest first; a folder the run has written into stays
            with contextlib.suppress(OSError):
                os.rmdir(d)


# ------------------------------------------------------------------------------------------------ S3
_CLIENTS: dict[tuple, Any] = {}
_CLIENTS_LOCK = threading.Lock()


def _s3_client(timeout_s: float):
    """A botocore S3 client from the standard AWS variables (as pipeline.storage's pyarrow client)."""
    env = tuple(
        os.environ.get(k)
        for k in ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_DEFAULT_REGION", "AWS_REGION", "AWS_ACCESS_KEY_ID")
    )
    key = (env, timeout_s)
    with _CLIENTS_LOCK:
        client = _CLIENTS.get(key)
        if client is None:
            # Imported here: boto3 costs ~0.25 s to import, and only a process that takes an S3 lease needs it.
            import boto3
            from botocore.config import Config

            endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
            region = os.environ.get("AWS_DEFAULT_REGION") or os.environ.get("AWS_REGION")
            client = boto3.session.Session().client(
                "s3",
                endpoint_url=endpoint or None,
                region_name=region or None,
                config=Config(
                    connect_timeout=min(timeout_s, float(os.environ.get("VILLAX_S3_CONNECT_TIMEOUT_S", "5"))),
                    read_timeout=timeout_s,
                    retries={"max_attempts": 3, "mode": "standard"},
                ),
            )
            _CLIENTS[key] = client
    return client


def _code(exc: BaseException) -> str:
    response = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code", ""))


_PRECONDITION = {"PreconditionFailed", "412"}
_CONFLICT = {"ConditionalRequestConflict", "409"}  # AWS: a concurrent conditional write; retry
_MISSING = {"NoSuchKey", "404"}


class _S3Object:
    """The lease as an S3 object written with conditional PUTs (``If-None-Match`` / ``If-Match``)."""

    expires = True

    def __init__(self, uri: str, ttl: float):
        self.uri = uri
        self.bucket, self.key = uri.split("://", 1)[1].split("/", 1)
        self.ttl = ttl
        self.etag: str | None = None

    def _client(self):
        return _s3_client(max(1.0, min(self.ttl / 4, float(os.environ.get("VILLAX_S3_REQUEST_TIMEOUT_S", "60")))))

    def _call(self, op: str, **kwargs: Any) -> dict[str, Any]:
        from botocore.exceptions import BotoCoreError, ClientError

        try:
            return getattr(self._client(), op)(Bucket=self.bucket, Key=self.key, **kwargs)
        except ClientError as exc:
            if _code(exc) in _PRECONDITION | _CONFLICT | _MISSING:
                raise
            raise storage.StorageError(self.uri, f"lease {op}", exc) from exc
        except BotoCoreError as exc:  # connection failures after botocore's retries
            raise storage.StorageError(self.uri, f"lease {op}", exc) from exc

    def _put(self, body: bytes, **cond: str) -> str:
        return self._call("put_object", Body=body, ContentType="application/json", **cond)["ETag"]

    def current(self) -> tuple[dict[str, Any] | None, str, float | None] | None:
        """(record, etag, age in s by the store's clock) of the lease object, None when there is none."""
        from botocore.exceptions import ClientError

        try:
            r = self._call("get_object")
        except ClientError as exc:
            if _code(exc) in _MISSING:
                return None
            raise
        doc = _parse(r["Body"].read())
        age = None
        date = (r.get("ResponseMetadata", {}).get("HTTPHeaders") or {}).get("date")
        if date and r.get("LastModified") is not None:
            age = (parsedate_to_datetime(date) - r["LastModified"]).total_seconds()
        return doc, r["ETag"], age

    def acquire(self, body: bytes) -> None:
        from botocore.exceptions import ClientError

        for _ in range(10):
            try:
                self.etag = self._put(body, IfNoneMatch="*")
                return
            except ClientError as exc:
                if _code(exc) in _MISSING:
                    raise storage.StorageError(self.uri, "lease create", exc) from exc
            cur = self.current()
            if cur is None:  # released meanwhile: try again
                continue
            doc, etag, age = cur
            ttl = float((doc or {}).get("ttl_s") or self.ttl)
            if age is None or age <= ttl:
                raise _Busy(doc, age, ttl)
            try:  # expired: its holder stopped renewing (killed, machine lost); take it over, once
                self.etag = self._put(body, IfMatch=etag)
            except ClientError:
                continue  # someone else took it over or released it first: look again
            log.warning("%s: took over a lease not renewed for %.0f s: %s", self.uri, age, describe(doc))
            return
        raise _Busy(None)

    def renew(self, body: bytes) -> None:
        from botocore.exceptions import ClientError

        try:
            self.etag = self._put(body, IfMatch=self.etag or "")
        except ClientError as exc:
            if _code(exc) in _CONFLICT:
                raise storage.StorageError(self.uri, "lease renew", exc) from exc  # retried at the next beat
            cur = self.current()
            raise _Taken(cur[0] if cur else None) from None

    def verify(self) -> None:
        pass  # the heartbeat renews; a renewal finds out

    def read(self) -> dict[str, Any] | None:
        cur = self.current()
        return cur[0] if cur else None

    def release(self) -> None:
        from botocore.exceptions import ClientError

        try:
            self._call("delete_object", IfMatch=self.etag or "")
        except ClientError as exc:
            if _code(exc) not in _PRECONDITION | _MISSING:
                raise
        except storage.StorageError:
            # A store without conditional deletes: delete it if the record is still ours.
            cur = self.current()
            if cur is not None and cur[1] == self.etag:
                self._call("delete_object")


# ------------------------------------------------------------------------------------------------ others
_WARNED: set[str] = set()


class _PlainObject:
    """An object store reached only through pipeline.storage (no conditional writes): read, compare, write.
    Expiry by the record's ``renewed_at`` against this machine's clock."""

    expires = True

    def __init__(self, uri: str, ttl: float):
        self.uri, self.ttl = uri, ttl
        self.token: str | None = None
        scheme = uri.split("://", 1)[0]
        if scheme not in _WARNED:
            _WARNED.add(scheme)
            log.warning(
                "%s:// has no conditional writes here: leases on it are best effort (two runs starting in the "
                "same second may both get one)",
                scheme,
            )

    def read(self) -> dict[str, Any] | None:
        try:
            return _parse(storage.read_text(self.uri))
        except FileNotFoundError:
            return None

    def _age(self, doc: dict[str, Any]) -> float | None:
        try:
            return time.time() - datetime.fromisoformat(doc["renewed_at"]).timestamp()
        except (KeyError, TypeError, ValueError):
            return None

    def acquire(self, body: bytes) -> None:
        doc = self.read()
        if doc is not None:
            age, ttl = self._age(doc), float(doc.get("ttl_s") or self.ttl)
            if age is None or age <= ttl:
                raise _Busy(doc, age, ttl)
        mine = json.loads(body)["token"]
        storage.write_bytes(self.uri, body)
        back = self.read()
        if not back or back.get("token") != mine:
            raise _Busy(back)
        self.token = mine

    def renew(self, body: bytes) -> None:
        doc = self.read()
        if not doc or doc.get("token") != self.token:
            raise _Taken(doc)
        storage.write_bytes(self.uri, body)

    def verify(self) -> None:
        pass

    def release(self) -> None:
        doc = self.read()
        if doc and doc.get("token") == self.token:
            storage.delete(self.uri)


def _store_for(uri: str, ttl: float):
    if not storage.is_remote(uri):
        return _LocalLock(uri)
    if uri.startswith("s3://"):
        return _S3Object(uri, ttl)
    return _PlainObject(uri, ttl)


# ------------------------------------------------------------------------------------------------ lease
_LOCK = threading.Lock()
_HELD: dict[str, list] = {}  # lease uri -> [Lease, times held] (this process)
_BY_TOKEN: dict[str, Lease] = {}


class Lease:
    """One lease object; ``with Lease(uri, what):`` acquires (or raises LeaseHeld) and releases.

    Use :func:`hold` rather than this class directly: it makes holding re-entrant within a process."""

    def __init__(self, uri: str, what: str, *, ttl: float | None = None, covers: bool = True):
        self.uri, self.what, self.covers = uri, what, covers
        self.scope = storage.parent(uri)
        self.ttl = ttl if ttl is not None else ttl_s()
        self.token = uuid.uuid4().hex
        self.record: dict[str, Any] = dict(
            lease_version=LEASE_VERSION,
            scope=self.scope,
            token=self.token,
            host=socket.gethostname(),
            pid=os.getpid(),
            started_at=_now(),
            what=what,
            command=command_line(),
        )
        self._store = _store_for(uri, self.ttl)
        self._lost: tuple[str, dict[str, Any] | None] | None = None
        self._valid_until = math.inf
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.held = False

    # ---- the record written to the store
    def _body(self) -> bytes:
        doc = dict(self.record)
        if self._store.expires:
            doc.update(ttl_s=self.ttl, renewed_at=_now())
        return json.dumps(doc, sort_keys=True).encode()

    def _fresh_until(self, t0: float) -> float:
        return t0 + self.ttl - _margin(self.ttl)

    # ---- acquire / release
    def acquire(self) -> Lease:
        t0 = time.monotonic()
        try:
            self._store.acquire(self._body())
        except _Busy as busy:
            raise LeaseHeld(self.scope, busy.holder, self._busy_message(busy)) from None
        self.held = True
        _BY_TOKEN[self.token] = self
        if self._store.expires:
            self._valid_until = self._fresh_until(t0)
            self._thread = threading.Thread(target=self._heartbeat, name=f"lease {self.uri}", daemon=True)
            self._thread.start()
        return self

    def _busy_message(self, busy: _Busy) -> str:
        if busy.age is not None and busy.ttl is not None:
            tail = (
                f"its lease was renewed {max(busy.age, 0):.0f} s ago and lapses {busy.ttl:.0f} s after its last "
                "renewal (a killed holder's lease can then be taken over)"
            )
        elif self._store.expires:
            tail = "its lease lapses when its holder stops renewing it"
        else:
            tail = "the lease is released when that process exits"
        return f"{self.scope}: in use by {describe(busy.holder)}; {tail}"

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(5.0, self.ttl / 2))
            self._thread = None
        _BY_TOKEN.pop(self.token, None)
        if self.held and self._lost is None:
            try:
                self._store.release()
            except Exception as exc:  # the lease lapses after its TTL anyway
                log.warning("%s: could not release the lease (%s); it lapses after %.0f s", self.uri, exc, self.ttl)
        self.held = False

    def __enter__(self) -> Lease:
        return self.acquire()

    def __exit__(self, exc_type, exc, tb) -> None:
        lost = self._lost_now()
        self.release()
        if lost is not None and not isinstance(exc, LeaseLost):
            raise self._lost_error() from exc

    # ---- renewal and loss
    def _heartbeat(self) -> None:
        every = renew_every_s(self.ttl)
        while not self._stop.wait(every):
            t0 = time.monotonic()
            try:
                self._store.renew(self._body())
            except _Taken as taken:
                self._lose(f"taken over by {describe(taken.holder)}", taken.holder, loud=True)
                return
            except Exception as exc:  # the store is unreachable: retried at the next beat while it is still ours
                if time.monotonic() >= self._valid_until:
                    self._lose(f"not renewed for {self.ttl:.0f} s (last error: {exc})", None, loud=True)
                    return
                log.warning("%s: lease renewal failed (%s); retrying in %.1f s", self.uri, exc, every)
                continue
            if not self._stop.is_set():
                self._valid_until = self._fresh_until(t0)

    def _lose(self, why: str, holder: dict[str, Any] | None, *, loud: bool = False) -> None:
        """Mark the lease lost; ``loud`` (the heartbeat found out, not a caller's check): say so at once."""
        with _LOCK:
            if self._lost is not None:
                return
            self._lost = (why, holder)
        if loud:
            print(f"error: {self._lost_error()}", file=sys.stderr, flush=True)

    def _lost_now(self) -> tuple[str, dict[str, Any] | None] | None:
        if self._lost is None and self.held:
            if time.monotonic() > self._valid_until:
                self._lose(f"not renewed within its TTL of {self.ttl:.0f} s", None)
            else:
                try:
                    self._store.verify()
                except _Taken as taken:
                    self._lose(f"replaced by {describe(taken.holder)}", taken.holder)
        return self._lost

    def _lost_error(self) -> LeaseLost:
        why, holder = self._lost or ("lost", None)
        return LeaseLost(
            self.scope,
            holder,
            f"{self.scope}: this run lost its lease ({why}); it stops here rather than write beside another run",
        )

    def check(self) -> None:
        """Raise :class:`LeaseLost` if this lease is lost (expired unrenewed, taken over, replaced)."""
        if self._lost_now() is not None:
            raise self._lost_error()

    def guard(self) -> LeaseGuard:
        return LeaseGuard(self.uri, self.token)

    def holder(self) -> dict[str, Any] | None:
        """The record in the store now (whoever holds it)."""
        return self._store.read()


@dataclass(frozen=True)
class LeaseGuard:
    """A picklable check that a lease is still held: in the holder's process from memory, elsewhere (a Ray
    worker about to publish a marker, a training worker about to persist a checkpoint) by reading the lease
    object and comparing its token. Raises :class:`LeaseLost`."""

    uri: str
    token: str

    def __call__(self) -> None:
        lease = _BY_TOKEN.get(self.token)
        if lease is not None:
            lease.check()
            return
        try:
            doc = _parse(storage.read_bytes(self.uri))
        except FileNotFoundError:
            doc = None
        if doc is None or doc.get("token") != self.token:
            scope = storage.parent(self.uri)
            raise LeaseLost(
                scope,
                doc,
                f"{scope}: the run this work belongs to lost its lease (now: {describe(doc) if doc else 'none'}); "
                "not committing",
            )


# ------------------------------------------------------------------------------------------------ API
@contextlib.contextmanager
def hold(uri: str, what: str, *, covers: bool = True) -> Iterator[Lease]:
    """Hold the lease object ``uri`` for the block; re-entrant within this process.

    ``covers``: whether holding it also covers the folders below for :func:`ensure` (a stage's output
    scope does; a DAG run's lease on a whole root does not, so a stage inside a DAG run still takes its own
    scope's lease, which a concurrent single-stage run on the same scope sees)."""
    with _LOCK:
        entry = _HELD.get(uri)
        if entry is not None:
            entry[1] += 1
    if entry is not None:
        try:
            entry[0].check()
            yield entry[0]
        finally:
            with _LOCK:
                entry[1] -= 1
        return
    lease = Lease(uri, what, covers=covers)
    with lease:
        with _LOCK:
            _HELD[uri] = [lease, 1]
        try:
            yield lease
        finally:
            with _LOCK:
                _HELD.pop(uri, None)


@contextlib.contextmanager
def hold_all(uris: Sequence[str], what: str, *, covers: bool = True) -> Iterator[list[Lease]]:
    """:func:`hold` each of ``uris`` (in a fixed order; all or none)."""
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(hold(u, what, covers=covers)) for u in sorted(set(uris))]


def covering(scope: str, *, covers_only: bool = False) -> Lease | None:
    """The lease this process holds on ``scope`` or the nearest folder above it, if any."""
    scope = scope.rstrip("/")
    best: Lease | None = None
    with _LOCK:
        for lease, _ in _HELD.values():
            if covers_only and not lease.covers:
                continue
            s = lease.scope.rstrip("/")
            if (scope == s or scope.startswith(s + "/")) and (best is None or len(s) > len(best.scope)):
                best = lease
    return best


@contextlib.contextmanager
def ensure(scope: str, what: str) -> Iterator[Lease]:
    """The lease covering ``scope`` for the block: the one this process holds on it or a folder above (a
    stage's), else ``scope``'s own, taken now (code that writes a scope without a stage around it)."""
    held = covering(scope, covers_only=True)
    if held is not None:
        held.check()
        yield held
        return
    with hold(lease_at(scope), what) as lease:
        yield lease


def check(scope: str) -> None:
    """Raise LeaseLost if the lease this process holds over ``scope`` is lost (nothing if it holds none)."""
    lease = covering(scope)
    if lease is not None:
        lease.check()
