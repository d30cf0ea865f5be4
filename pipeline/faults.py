"""Failpoints: named places where a test makes the run fail the way a real fault would.

A failpoint is one call, ``faults.point("ledger.after_marker")``, at a place where a fault matters (just
before and just after a marker is written, between two episodes of a unit, between training steps).
It costs one dictionary lookup unless ``VILLAX_FAULTS`` is set, so the points stay in production code and
the fault suite (tests/faults/) exercises the very code a real run executes, in real subprocesses.

    VILLAX_FAULTS="ledger.after_marker@3=kill"     # the 3rd time any process of the run gets there: SIGKILL
    VILLAX_FAULTS="storage.write@2=enospc"         # the 2nd storage write fails with a real ENOSPC OSError
    VILLAX_FAULTS="storage.upload@1+=eio"          # ``@N+``: every hit from the Nth on (a disk that stays full)
    VILLAX_FAULTS="a@1=kill;b@4=enospc"            # several, separated by ';' (``@N`` defaults to @1)
    VILLAX_FAULT_STATE=DIR                         # hit counters shared by every process of the run
    VILLAX_FAULT_PGID=PGID                         # the process group ``kill`` ends (default: the caller's)
    VILLAX_FAULT_TRACE=FILE                        # append every point reached, one name per line

``kill`` sends SIGKILL to the whole process group of the run (the driver, its Ray and every worker):
nothing gets to clean up, which is what a kill -9, an OOM kill or a lost machine leaves. Counting is
across processes (a counter file per point under ``VILLAX_FAULT_STATE``, under a file lock), so "the 3rd
marker" means the 3rd of the run, whichever Ray worker writes it. ``VILLAX_FAULT_TRACE`` of an
uninterrupted run lists every (point, hit) a schedule can choose from.

The variables reach Ray workers through :data:`pipeline.ray_env.FORWARDED_ENV`.
"""

from __future__ import annotations

import errno
import fcntl
import os
import signal
import time

ACTIONS = ("kill", "enospc", "eio")
STRAGGLER_S = 120.0  # how long after a kill a process of the killed run may still reach a failpoint


Plan = dict[str, list[tuple[int, bool, str]]]


def _plan(spec: str) -> Plan:
    """``"a@3=kill;a@9=kill;b@2+=enospc"`` -> {"a": [(3, False, "kill"), (9, False, "kill")], "b": [(2, True,
    "enospc")]}; a malformed entry is an error."""
    plan: Plan = {}
    for entry in filter(None, (e.strip() for e in spec.split(";"))):
        where, sep, action = entry.partition("=")
        name, _, hit = where.partition("@")
        onwards = hit.endswith("+")
        hit = hit.removesuffix("+")
        if not sep or action not in ACTIONS or not name or (hit and not hit.isdigit()):
            raise ValueError(f"VILLAX_FAULTS: {entry!r} is not 'point[@hit[+]]=action' with action in {ACTIONS}")
        plan.setdefault(name, []).append((int(hit or 1), onwards, action))
    return plan


def _state_dir() -> str:
    state = os.environ.get("VILLAX_FAULT_STATE")
    if not state:
        raise ValueError("VILLAX_FAULTS is set but VILLAX_FAULT_STATE (a directory for hit counters) is not")
    os.makedirs(state, exist_ok=True)
    return state


def _recent(flag: str) -> bool:
    """A kill flag of the last two minutes: its run's stragglers are gone long before, and a process group id
    that comes round again (pids wrap at ``pid_max``) does not inherit an old run's death."""
    try:
        return time.time() - os.path.getmtime(flag) < STRAGGLER_S
    except FileNotFoundError:
        return False


def _hit(name: str, plan: Plan, pgid: int) -> tuple[int, str | None]:
    """This hit's number (1-based) across every process of the run, and the action it sets off. One byte is
    appended per hit, so a kill at any instant leaves a count that is right or one short, never reset.

    A killed run stays dead: the first process to fire a kill leaves a flag for its process group, under the
    same lock as the counting, and a process of that run that gets to a planned point after it (a Ray worker
    sits in a process group of its own and outlives the killed group by a moment) counts its hit and dies
    there, whatever the plan says of that hit: the run is being killed, and nothing of it goes on."""
    state = _state_dir()
    lock = os.open(os.path.join(state, ".lock"), os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX)
        killed = os.path.join(state, f"killed-{pgid}")
        fd = os.open(os.path.join(state, name + ".count"), os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, b".")
            n = os.fstat(fd).st_size
        finally:
            os.close(fd)
        if _recent(killed):
            return n, "die"
        action = next((a for hit, onwards, a in plan[name] if n == hit or (onwards and n > hit)), None)
        if action == "kill":
            open(killed, "w").close()
        return n, action
    finally:
        os.close(lock)


def adopt_run() -> None:
    """Called by the driver before it starts Ray: under a fault plan, ``kill`` from any Ray worker (each is in
    its own process group) ends the driver's group - the driver, the raylet and with it every worker."""
    if os.environ.get("VILLAX_FAULTS"):
        os.environ.setdefault("VILLAX_FAULT_PGID", str(os.getpgrp()))


def point(name: str) -> None:
    """A place where the fault plan may kill the run or fail the caller (a no-op when no plan is set)."""
    trace = os.environ.get("VILLAX_FAULT_TRACE")
    if trace:
        with open(trace, "a") as f:
            f.write(name + "\n")
    spec = os.environ.get("VILLAX_FAULTS")
    if not spec:
        return
    plan = _plan(spec)
    if name not in plan:
        return
    pgid = int(os.environ.get("VILLAX_FAULT_PGID") or os.getpgrp())
    n, action = _hit(name, plan, pgid)
    if action is None:
        return
    if action in ("kill", "die"):
        if action == "kill":
            os.killpg(pgid, signal.SIGKILL)
        os.kill(os.getpid(), signal.SIGKILL)  # not in that group (or too late for it): still never return
    code = errno.ENOSPC if action == "enospc" else errno.EIO
    raise OSError(code, f"{os.strerror(code)} (injected at failpoint {name!r}, hit {n})")
