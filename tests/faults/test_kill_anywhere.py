"""Kill anywhere: SIGKILL the quickstart DAG's whole process group at two dozen points spread over every
stage, rerun after each kill, and the final outputs equal an uninterrupted run's (0 duplicates, 0 gaps).

The kill points come from the failpoints an uninterrupted run passes (``VILLAX_FAULT_TRACE`` of the
session's reference run): the boundaries that matter — just before the first and just after the last
marker of every kind of unit, DAG nodes included — one seeded hit of every in-unit point (between two
episodes of an ingest unit, in the quality measure pass, half-way through a shard, with label rows
buffered, half-way through the sample), and seeded storage operations anywhere (a temporary file written
but not yet renamed, a delete half done). LAM training runs in villax_models, which has no failpoints: the
test kills it from outside, part-way through its first steps and just after its first checkpoint.

Hit counters live in one state folder for the whole chain, so a plan entry fires once: run 1 dies at the
first planned point it reaches, its rerun at the next, ... until a run completes. ``VILLAX_FAULT_SEED``
picks another schedule (docs/reliability.md: the full schedule and how to run it).
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import psutil
import pytest

from pipeline.runner import node_ledger
from tests.quickstart_run import DAG, VILLAX, dag_outputs, quickstart_env

SEED = int(os.environ.get("VILLAX_FAULT_SEED", "0"))
IN_UNIT_POINTS = ("sample.rlds_written", "ingest.episode", "quality.episode", "mixture.sample", "label.batch")
STORAGE_KILLS = 3  # seeded storage operations on top of the boundaries and in-unit points
NODES = ["sample", "ingest_rlds", "ingest_ego", "quality", "mixture", "train_lam", "label"]


def schedule(trace: list[str], seed: int) -> list[tuple[str, int]]:
    """(point, hit) pairs to kill at, from an uninterrupted run's trace."""
    counts = Counter(trace)
    rng = random.Random(seed)
    plan = []
    kinds = sorted({n[len("marker.") :].rsplit(".", 1)[0] for n in counts if n.startswith("marker.")})
    for kind in kinds:
        plan += [(f"marker.{kind}.before", 1), (f"marker.{kind}.after", counts[f"marker.{kind}.after"])]
    plan += [(name, rng.randint(1, counts[name])) for name in IN_UNIT_POINTS]
    ops = [i for i, n in enumerate(trace) if n in ("storage.write", "storage.rename", "storage.delete")]
    for i in sorted(rng.sample(ops, STORAGE_KILLS)):
        plan.append((trace[i], trace[: i + 1].count(trace[i])))
    return list(dict.fromkeys(plan))


def _lam_kills(rng: random.Random) -> list[tuple[str, callable]]:
    """Kills from outside, in order: mid-way through the first steps (no checkpoint yet), then just after
    the first checkpoint (``step-000020`` of the quickstart's 24 steps)."""
    k = rng.randint(2, 15)

    def early(run: Path) -> bool:
        metrics = run / "metrics.jsonl"
        return metrics.is_file() and len(metrics.read_text().splitlines()) >= k and not (run / "step-000020").exists()

    def after_checkpoint(run: Path) -> bool:
        return (run / "step-000020").is_dir() and not (run / "final").exists()

    return [(f"lam_train after {k} steps", early), ("lam_train after its first checkpoint", after_checkpoint)]


def _group_gone(pgid: int, timeout: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def _run_until_exit(cmd: list[str], env: dict, log: Path, run_dir: Path, lam_kills: list) -> tuple[int, str | None]:
    """One attempt: returns (exit code, the LAM kill that ended it or None). Every process of the run is
    dead when this returns: Ray workers sit in process groups of their own and die with their raylet; any
    still alive a moment later is SIGKILLed too, as a lost machine would take them."""
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        seen: dict[int, psutil.Process] = {}
        killer, last_scan = None, 0.0
        while proc.poll() is None:
            if time.monotonic() - last_scan > 0.3:
                last_scan = time.monotonic()
                with contextlib.suppress(psutil.Error):
                    seen.update({c.pid: c for c in psutil.Process(proc.pid).children(recursive=True)})
            if lam_kills and lam_kills[0][1](run_dir):
                killer = lam_kills.pop(0)[0]
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.05)
        proc.wait()
    _, alive = psutil.wait_procs(list(seen.values()), timeout=5)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=10)
    return proc.returncode, killer


@pytest.mark.faults
def test_kills_anywhere_then_reruns_equal_an_uninterrupted_run(quickstart_local, tmp_path):
    trace = (Path(quickstart_local) / "faults.trace").read_text().split()
    plan = schedule(trace, SEED)
    lam_kills = _lam_kills(random.Random(SEED))
    assert len(plan) + len(lam_kills) >= 20, plan
    w, state = tmp_path / "w", tmp_path / "fault-state"
    q = quickstart_env()
    env = {k: v for k, v in q["env"].items() if not k.startswith("VILLAX_FAULT")}
    env.update(VILLAX_FAULTS=";".join(f"{name}@{hit}=kill" for name, hit in plan), VILLAX_FAULT_STATE=str(state))
    cmd = [*VILLAX, "dag", "run", DAG, "--workdir", str(w), *q["params"]]
    landed: list[tuple[str, str]] = []  # (what killed the attempt, the DAG node it was in)
    for attempt in range(len(plan) + len(lam_kills) + 3):
        before = set(_fired(plan, state))
        log = tmp_path / f"run-{attempt}.log"
        code, killer = _run_until_exit(cmd, env, log, w / "root" / "lam" / "quickstart", lam_kills)
        if code == 0:
            break
        assert code == -signal.SIGKILL, log.read_text()[-3000:]
        new = [f for f in _fired(plan, state) if f not in before]
        assert killer or new, f"attempt {attempt}: killed by nothing planned"
        # usually one kill; two when a second Ray worker got to its planned point as the run died
        landed += [(what, _node_of(w)) for what in ([killer] if killer else []) + new]
    else:
        pytest.fail(f"the DAG never completed; kills so far: {landed}")

    unreached = {f"{n}@{h}" for n, h in plan} - set(_fired(plan, state))
    assert not unreached and not lam_kills, f"kills never reached: {unreached}, {[k for k, _ in lam_kills]}"
    assert len(landed) == len(plan) + 2
    print(f"\n{len(landed)} kills survived (seed {SEED}), each followed by a rerun:")
    for what, node in landed:
        print(f"  {node:12s} {what}")
    assert set(NODES) <= {node for _, node in landed}, "every stage took at least one kill"
    assert dag_outputs(w) == dag_outputs(quickstart_local)


def _node_of(workdir: Path) -> str:
    """The DAG node a killed attempt was in: the first without a marker (a killed run leaves no run record)."""
    done = {m["key"] for m in node_ledger(str(workdir), "quickstart").markers().values()}
    return next((n for n in NODES if n not in done), "(all nodes done)")


def _fired(plan: list[tuple[str, int]], state: Path) -> list[str]:
    """Plan entries whose hit was reached."""
    out = []
    for name, hit in plan:
        f = state / f"{name}.count"
        if f.exists() and f.stat().st_size >= hit:
            out.append(f"{name}@{hit}")
    return out


def test_schedule_spreads_over_every_kind_of_unit():
    trace = (
        ["sample.rlds_written", "storage.write", "marker.runs.before", "marker.runs.after"]
        + ["ingest.episode", "storage.write", "storage.rename", "marker.episodes.before", "marker.episodes.after"] * 3
        + ["quality.episode", "marker.quality.before", "marker.quality.after", "storage.delete"]
        + ["mixture.sample", "marker.mixtures.before", "marker.mixtures.after", "label.batch", "storage.write"]
    )
    plan = schedule(trace, seed=1)
    assert ("marker.episodes.before", 1) in plan and ("marker.episodes.after", 3) in plan
    assert {n for n, _ in plan} >= set(IN_UNIT_POINTS) | {"marker.runs.after", "marker.mixtures.before"}
    assert sum(n.startswith("storage.") for n, _ in plan) == STORAGE_KILLS
    assert all(1 <= h <= trace.count(n) for n, h in plan)
    assert schedule(trace, seed=1) == plan and schedule(trace, seed=2) != plan
