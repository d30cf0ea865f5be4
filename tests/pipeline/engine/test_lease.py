"""Leases (pipeline/engine/lease.py) on a local folder and on the loopback S3 server: a holder in a real
process, a second one refused naming it, renewal, expiry and takeover, and a lost lease detected and
stopping the engine before it commits more. The kill and CLI cases: tests/faults/test_concurrent_runs.py."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import storage
from pipeline.engine import InProcess, UnitLedger, UnitOutcome, WorkUnit, lease, run_units
from pipeline.errors import LeaseHeld, LeaseLost
from pipeline.layout import StoreLayout, lease_at

TTL = 4.0  # seconds: short, so that expiry is quick to wait for
# renewed every 0.5 s: a holder on a loaded 2-core machine keeps its lease (it counts itself lost when it has
# not renewed for TTL minus a margin)
SHORT = {"VILLAX_LEASE_TTL_S": str(TTL), "VILLAX_LEASE_RENEW_S": "0.5"}


class Holder:
    """``tests/pipeline/engine/lease_holder.py`` in its own process, holding ``uri``."""

    def __init__(self, uri: str, what: str = "lease holder test", env: dict | None = None):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "tests.pipeline.engine.lease_holder", uri, what],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=Path(__file__).parents[3],
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        line = self.proc.stdout.readline()  # blocks until it holds the lease (or exits)
        if not line:
            raise AssertionError(f"the holder did not take the lease: {self.proc.stderr.read()}")
        self.token = json.loads(line)["token"]

    def release(self) -> int:
        self.proc.stdin.write("release\n")
        self.proc.stdin.flush()
        return self.proc.wait(30)

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(30)

    def finish(self) -> tuple[int, str]:
        rc = self.proc.wait(30)
        return rc, self.proc.stderr.read()


@pytest.fixture(params=["local", "s3"])
def scope(request, tmp_path):
    """A label set's lease, under a local root or a fresh root in the loopback bucket."""
    if request.param == "local":
        return StoreLayout(str(tmp_path / "root")).label_lease("v1")
    return StoreLayout(request.getfixturevalue("s3_root")).label_lease("v1")


@pytest.fixture()
def short_ttl(monkeypatch):
    for k, v in SHORT.items():
        monkeypatch.setenv(k, v)
    return SHORT


def test_a_second_run_is_refused_naming_the_holder_then_gets_it_once_released(scope):
    holder = Holder(scope)
    try:
        record = lease.Lease(scope, "probe").holder()
        assert record["token"] == holder.token and record["pid"] == holder.proc.pid
        with pytest.raises(LeaseHeld) as refused:
            lease.Lease(scope, "second run").acquire()
        msg = str(refused.value)
        assert msg.startswith(storage.parent(scope) + ": in use by lease holder test")
        assert f"pid {holder.proc.pid}" in msg and f"host {record['host']}" in msg and "since 20" in msg
        assert "lease_holder" in msg and "\n" not in msg  # its command; one line for the CLI
        assert refused.value.holder["token"] == holder.token
    finally:
        assert holder.release() == 0
    assert not storage.exists(scope)  # a release deletes the lease object
    with lease.Lease(scope, "second run") as mine:
        assert mine.holder()["token"] == mine.token


def test_holding_again_in_one_process_is_reentrant_and_covers_the_scope_below(tmp_path):
    root = str(tmp_path / "root")
    label_lease = StoreLayout(root).label_lease("v1")
    with lease.hold(StoreLayout(root).lease(), "DAG d", covers=False) as dag:
        with lease.hold(label_lease, "label stage") as outer, lease.hold(label_lease, "again") as inner:
            assert inner is outer and outer is not dag
            below = storage.join(storage.parent(label_lease), "_units")
            with lease.ensure(below, "run_units") as covering:
                assert covering is outer  # no second lease object under the label set
            assert not os.path.exists(lease_at(below))
        # A DAG run's lease on the root does not stand in for a scope's own: that is what a concurrent
        # single-stage run checks.
        with lease.ensure(storage.parent(label_lease), "run_units") as own:
            assert own is not dag and os.path.exists(label_lease)
    assert not os.path.exists(label_lease) and not os.path.exists(StoreLayout(root).lease())


def test_an_s3_lease_is_renewed_while_held_and_taken_over_once_it_lapses(s3_root, short_ttl):
    uri = StoreLayout(s3_root).label_lease("v1")
    holder = Holder(uri, env=short_ttl)
    probe = lease._S3Object(uri, TTL)
    _, etag0, _ = probe.current()
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < TTL + 1:  # longer than a TTL: only renewals keep it
            with pytest.raises(LeaseHeld, match=f"pid {holder.proc.pid}"):
                lease.Lease(uri, "contender").acquire()
            time.sleep(0.5)
        doc, etag1, age = probe.current()
        assert etag1 != etag0 and doc["token"] == holder.token and age < TTL  # renewed, still its own
        holder.proc.send_signal(signal.SIGSTOP)  # alive but silent: no renewal from here on
        stopped = time.monotonic()
        taken = None
        while taken is None and time.monotonic() - stopped < 3 * TTL:
            try:
                taken = lease.Lease(uri, "contender").acquire()
            except LeaseHeld:
                time.sleep(0.2)
        waited = time.monotonic() - stopped
        assert taken is not None, "the lapsed lease was never taken over"
        assert TTL - 1.5 <= waited <= TTL + 3, waited  # not before its TTL, not much after
        assert taken.holder()["token"] == taken.token
        holder.proc.send_signal(signal.SIGCONT)
        rc, err = holder.finish()
        # the holder finds out (its renewal is refused, or it is past its own deadline) and stops
        assert rc == 3 and "this run lost its lease" in err, (rc, err)
        taken.release()
    finally:
        if holder.proc.poll() is None:
            holder.proc.send_signal(signal.SIGCONT)
            holder.kill()
    assert not storage.exists(uri)


def test_an_s3_lease_replaced_under_its_holder_is_detected_by_the_heartbeat(s3_root, s3_server, short_ttl):
    uri = StoreLayout(s3_root).label_lease("v1")
    mine = lease.Lease(uri, "this run").acquire()
    try:
        bucket, key = uri.split("://", 1)[1].split("/", 1)
        intruder = dict(mine.record, token="intruder", pid=1, what="an intruder")
        s3_server.client().put_object(Bucket=bucket, Key=key, Body=json.dumps(intruder).encode())
        deadline = time.monotonic() + TTL
        lost = None
        while lost is None and time.monotonic() < deadline:  # the next heartbeat (every TTL/4) finds it
            try:
                mine.check()
                time.sleep(0.05)
            except LeaseLost as exc:
                lost = exc
        assert lost is not None and "taken over by an intruder" in str(lost) and "pid 1," in str(lost)
    finally:
        mine.release()
    assert json.loads(storage.read_text(uri))["token"] == "intruder"  # a lost lease's release deletes nothing


class _Work:
    """Unit work writing one file per unit; on ``replace_at`` it also replaces the scope's lease file (what
    a takeover looks like from the holder's side)."""

    def __init__(self, base: str, replace_at: str | None = None):
        self.base, self.replace_at = base, replace_at

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        from pipeline.engine import Counts

        path = storage.join(self.base, f"{unit.key}.txt")
        storage.write_text(path, unit.key)
        if unit.key == self.replace_at:
            lease_file = lease_at(self.base)
            os.unlink(lease_file)
            Path(lease_file).write_text(json.dumps({"token": "other", "what": "another run", "pid": 42}))
        return UnitOutcome(files={"t": [path]}, counts=Counts(read=1, written=1))


def test_a_run_that_lost_its_lease_commits_nothing_more(tmp_path):
    base = str(tmp_path / "scope")
    ledger = UnitLedger(storage.join(base, "_units"), base=base)
    units = [WorkUnit(k, k, "fp") for k in ("a", "b", "c")]
    with pytest.raises(LeaseLost) as lost:
        run_units(units, _Work(base, replace_at="b"), ledger, InProcess(), description="t", quiet=True)
    assert "replaced by another run" in str(lost.value) and "pid 42" in str(lost.value)
    assert set(ledger.markers()) == {"a"}  # b's marker was not published, c never ran
    assert json.loads(Path(lease_at(base)).read_text())["token"] == "other"  # the new holder's file stays
    # A worker in another process checks the lease object itself (LeaseGuard), not this process's memory:
    # the holder's token passes, any other is refused naming the holder.
    guards = [lease.LeaseGuard(lease_at(base), "other"), lease.LeaseGuard(lease_at(base), "not-the-holder")]
    code = """import pickle, sys
from pipeline.errors import LeaseLost
for guard in pickle.loads(sys.stdin.buffer.read()):
    try:
        guard()
        print("ok")
    except LeaseLost as e:
        print("lost", e)
"""
    r = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(guards), capture_output=True, check=True)
    ok, refused = r.stdout.decode().splitlines()
    assert ok == "ok" and refused.startswith("lost ") and "another run" in refused and "pid 42" in refused
