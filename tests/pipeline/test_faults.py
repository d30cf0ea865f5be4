"""Failpoints: off by default, counted across processes, and their faults are the real ones."""

from __future__ import annotations

import errno
import signal
import subprocess
import sys

import pytest

from pipeline import faults, storage


def test_no_plan_is_a_no_op(monkeypatch):
    monkeypatch.delenv("VILLAX_FAULTS", raising=False)
    for _ in range(3):
        faults.point("anything")


def test_nth_hit_and_onwards(monkeypatch, tmp_path):
    monkeypatch.setenv("VILLAX_FAULT_STATE", str(tmp_path / "state"))
    monkeypatch.setenv("VILLAX_FAULTS", "a@2=enospc;b@2+=eio")
    faults.point("a")
    with pytest.raises(OSError) as e:
        faults.point("a")
    assert e.value.errno == errno.ENOSPC and "failpoint 'a', hit 2" in str(e.value)
    faults.point("a")  # only the 2nd
    faults.point("b")
    for _ in range(3):
        with pytest.raises(OSError) as e:
            faults.point("b")
        assert e.value.errno == errno.EIO


@pytest.mark.parametrize("spec", ["a=explode", "a@x=kill", "@2=kill", "a@2"])
def test_malformed_plan_is_refused(monkeypatch, tmp_path, spec):
    monkeypatch.setenv("VILLAX_FAULT_STATE", str(tmp_path))
    monkeypatch.setenv("VILLAX_FAULTS", spec)
    with pytest.raises(ValueError, match="VILLAX_FAULTS"):
        faults.point("a")


def test_kill_counts_across_processes_and_ends_the_process_group(tmp_path):
    env = {"VILLAX_FAULT_STATE": str(tmp_path / "s"), "VILLAX_FAULTS": "p@3=kill", "PATH": "/usr/bin:/bin"}
    code = "from pipeline import faults; faults.point('p'); print('survived', flush=True)"
    outs = [
        subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, start_new_session=True)
        for _ in range(4)
    ]
    assert [o.returncode for o in outs] == [0, 0, -signal.SIGKILL, 0]
    assert outs[2].stdout == "" and outs[3].stdout == "survived\n"


def test_a_straggler_of_a_killed_run_dies_at_its_next_planned_point(tmp_path):
    env = {"VILLAX_FAULT_STATE": str(tmp_path / "s"), "VILLAX_FAULTS": "p@1=kill;q@1=kill", "PATH": "/usr/bin:/bin"}
    code = "import sys; from pipeline import faults; faults.point(sys.argv[1]); print('survived', flush=True)"
    first = subprocess.Popen([sys.executable, "-c", code, "p"], env=env, start_new_session=True)
    assert first.wait() == -signal.SIGKILL
    # a worker of that run (its own process group, the run's in VILLAX_FAULT_PGID) gets to another planned point
    straggler = dict(env, VILLAX_FAULT_PGID=str(first.pid))
    late = subprocess.run([sys.executable, "-c", code, "q"], env=straggler, capture_output=True, text=True)
    assert late.returncode == -signal.SIGKILL and late.stdout == ""
    assert (tmp_path / "s" / "q.count").stat().st_size == 1  # q@1 was reached, in the killed run
    again = subprocess.run([sys.executable, "-c", code, "p"], env=straggler, capture_output=True, text=True)
    assert again.returncode == -signal.SIGKILL  # p@2 is not planned, but that run is over
    rerun = subprocess.run([sys.executable, "-c", code, "q"], env=env, capture_output=True, text=True)
    assert rerun.returncode == 0 and rerun.stdout == "survived\n"  # q@2 is not planned


def test_injected_disk_full_is_a_storage_error_after_retries(monkeypatch, tmp_path):
    monkeypatch.setenv("VILLAX_FAULT_STATE", str(tmp_path / "state"))
    monkeypatch.setenv("VILLAX_FAULTS", "storage.write@1+=enospc")
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "2")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.01")
    target = tmp_path / "root" / "x.json"
    with pytest.raises(storage.StorageError, match="after 2 attempts.*No space left"):
        storage.write_text(str(target), "{}")
    assert not target.exists() and not list((tmp_path / "root").glob(".*tmp*"))


def test_trace_lists_every_point_reached(monkeypatch, tmp_path):
    monkeypatch.delenv("VILLAX_FAULTS", raising=False)
    monkeypatch.setenv("VILLAX_FAULT_TRACE", str(tmp_path / "trace"))
    storage.write_text(str(tmp_path / "a.json"), "{}")
    assert "storage.write" in (tmp_path / "trace").read_text().split()
