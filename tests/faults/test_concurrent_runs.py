"""Concurrent runs on one store, through the real CLI in real processes (each with its own Ray):

- two ``villax dag run`` on one workdir and root: the second is refused at once, naming the first, and
  the first's outputs equal an uninterrupted run's;
- two ``villax label`` into one label set: the second is refused; the first SIGKILLed mid-run leaves its
  lease file behind, and the next run is not blocked by it (a local lease is an flock the kernel drops);
- on S3 a killed holder's lease blocks the next run only until its TTL has passed.

The leases: pipeline/engine/lease.py; their unit tests: tests/pipeline/engine/test_lease.py.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from pipeline import schema
from pipeline.engine import lease
from pipeline.engine.lease import _S3Object
from pipeline.errors import LeaseHeld
from pipeline.labeling.labelset import label_files
from pipeline.layout import RunLayout, StoreLayout
from tests.pipeline.engine.test_lease import Holder
from tests.quickstart_run import DAG, VILLAX, dag_outputs, quickstart_env

pytestmark = pytest.mark.faults

REPO = Path(__file__).parents[2]
# The S3 case's lease: short to wait out, renewed every 0.5 s so that a holder on a loaded machine keeps it.
TTL = 6.0
SHORT = {"VILLAX_LEASE_TTL_S": str(TTL), "VILLAX_LEASE_RENEW_S": "0.5"}


def _spawn(args, out: Path) -> subprocess.Popen:
    """A ``villax`` command in its own process group (so a SIGKILL takes its Ray with it), output to files."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(f"{out}.out", "w") as stdout, open(f"{out}.err", "w") as stderr:  # the child keeps its own copies
        return subprocess.Popen(
            [*VILLAX, *args],
            stdout=stdout,
            stderr=stderr,
            cwd=REPO,
            env=quickstart_env()["env"],
            start_new_session=True,
        )


def _villax(args, env=None, timeout=120) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    r = subprocess.run(
        [*VILLAX, *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**quickstart_env()["env"], **(env or {})},
        timeout=timeout,
    )
    return r, time.monotonic() - t0


def _wait_for_holder(lease_file: Path, proc: subprocess.Popen, timeout: float = 120) -> dict:
    """The lease record once ``proc`` holds ``lease_file`` (it writes the record right after locking)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"exited ({proc.returncode}) before it held {lease_file}"
        try:
            doc = json.loads(lease_file.read_text())
        except (FileNotFoundError, ValueError):
            doc = None
        if doc and doc.get("pid") == proc.pid:
            return doc
        time.sleep(0.05)
    raise AssertionError(f"{lease_file}: not held by pid {proc.pid} within {timeout} s")


def _error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, stderr[-3000:]
    return lines[0]


@pytest.fixture(scope="module")
def contended_dag(quickstart_local, tmp_path_factory):
    """Run A of the quickstart; while A holds the workdir, run B on the same workdir. A's workdir, A, B."""
    w = tmp_path_factory.mktemp("contended")
    # Same inputs as the uninterrupted run (x264 output is not byte-reproducible across processes).
    shutil.copytree(Path(quickstart_local) / "sample", w / "sample")
    args = ["dag", "run", DAG, "--workdir", str(w), *quickstart_env()["params"]]
    a = _spawn(args, w / "logs" / "a")
    try:
        record = _wait_for_holder(Path(RunLayout(str(w)).lease()), a)
        b, b_wall = _villax(args)
        a_running_after_b = a.poll() is None
        a.wait(900)
    finally:
        if a.poll() is None:
            os.killpg(a.pid, signal.SIGKILL)
            a.wait()
    return dict(w=w, a=a, record=record, b=b, b_wall=b_wall, a_running_after_b=a_running_after_b)


@pytest.mark.slow
def test_a_second_dag_run_is_refused_at_once_and_the_first_completes_unchanged(contended_dag, quickstart_local):
    c = contended_dag
    w, a, b = c["w"], c["a"], c["b"]
    assert b.returncode == 1, b.stderr[-3000:]
    line = _error_line(b.stderr)
    assert f"{w}/.villax: in use by DAG quickstart: `villax dag run" in line, line
    assert f"pid {a.pid}," in line and f"host {c['record']['host']}" in line, line
    assert c["b_wall"] < 60, f"the refusal took {c['b_wall']:.0f} s"
    assert c["a_running_after_b"], "A finished before B was refused: they did not overlap"
    assert "[run ]" not in b.stderr  # B ran no node
    assert a.returncode == 0, Path(f"{w}/logs/a.err").read_text()[-3000:]
    assert dag_outputs(w) == dag_outputs(quickstart_local)
    # every lease was released: none left in the workdir or the root
    assert sorted(p.relative_to(w) for p in w.rglob("_lease.json")) == []


def _label_rows(root: str, label_set: str) -> list[str]:
    rows = [r for p in label_files(root, label_set) for r in schema.read(p, "latent_label").to_pylist()]
    return sorted(json.dumps({k: v for k, v in r.items() if k not in ("unit", "label_set")}) for r in rows)


@pytest.mark.slow
def test_two_label_runs_into_one_set_and_a_killed_one_does_not_block_the_next(contended_dag):
    w = contended_dag["w"]
    root = str(w / "root")
    args = ["label", "--root", root, "--checkpoint", f"{root}/lam/quickstart/final", "--label-set", "twice"]
    lease_file = Path(StoreLayout(root).label_lease("twice"))
    first = _spawn(args, w / "logs" / "label1")
    try:
        record = _wait_for_holder(lease_file, first)
        second, wall = _villax(args)
        assert first.poll() is None, "the first label run finished before the second was refused"
    finally:
        os.killpg(first.pid, signal.SIGKILL)  # mid-run: no cleanup, its lease file stays
        first.wait()
    assert second.returncode == 1 and wall < 60, (wall, second.stderr[-3000:])
    line = _error_line(second.stderr)
    assert f"{root}/labels/twice: in use by label stage: `villax label --root {root}" in line, line
    assert f"pid {first.pid}," in line and f"host {record['host']}" in line, line
    assert json.loads(lease_file.read_text())["pid"] == first.pid  # the killed holder's record is still there

    third, _ = _villax(args, timeout=300)  # at once: the kernel dropped the killed holder's flock
    assert third.returncode == 0, third.stderr[-3000:]
    assert "in use by" not in third.stderr
    assert not lease_file.exists()
    assert _label_rows(root, "twice") == _label_rows(root, "quickstart") != []


def test_on_s3_a_killed_holders_lease_blocks_the_next_run_only_until_its_ttl(s3_root, tmp_path):
    """``villax label`` into an S3 label set whose lease another process holds is refused naming it; that
    holder SIGKILLed, its lease still blocks, until it has gone unrenewed for its TTL by the store's clock;
    then the next ``villax label`` takes it over (and fails for another reason: there is no checkpoint)."""
    ckpt = str(tmp_path / "no-checkpoint")
    uri = StoreLayout(s3_root).label_lease("v1")
    args = ["label", "--root", s3_root, "--checkpoint", ckpt, "--label-set", "v1"]
    holder = Holder(uri, what="a killed run", env=SHORT)
    try:
        refused, _ = _villax(args, env=SHORT)
    finally:
        holder.kill()  # no release: the lease object stays, last renewed at most 0.5 s ago
    line = _error_line(refused.stderr)
    assert refused.returncode == 1 and "in use by a killed run" in line and f"pid {holder.proc.pid}," in line
    assert f"lapses {TTL:.0f} s after its last renewal" in line, line
    with pytest.raises(LeaseHeld, match=f"pid {holder.proc.pid},"):  # killed, but its lease has not lapsed
        lease.Lease(uri, "probe").acquire()
    probe, killed = _S3Object(uri, TTL), time.monotonic()
    while (cur := probe.current()) is not None and cur[2] <= TTL:  # wait for the store's clock to pass the TTL
        assert time.monotonic() - killed < 3 * TTL, "the lease never lapsed"
        time.sleep(0.2)
    after, _ = _villax(args, env=SHORT)
    assert after.returncode == 1
    line = _error_line(after.stderr)
    assert "in use by" not in line and "no-checkpoint" in line, line
    assert probe.current() is None  # it took the lease over and released it on its way out
