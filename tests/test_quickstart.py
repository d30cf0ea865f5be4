"""The issue-2 acceptance: the quickstart DAG end to end, its rerun, and a SIGKILL half-way.

Runs the real CLI in subprocesses (its own Ray each), so this is the slowest test of the suite.
"""

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pyarrow.compute as pc
import pytest

from pipeline import schema
from pipeline.store import EpisodeStore
from tests.quickstart_run import DAG, LAM_STEPS, VILLAX, dag_outputs, dag_status, run_quickstart

_run = run_quickstart


_status, _outputs = dag_status, dag_outputs


@pytest.fixture()
def finished(quickstart_local):
    return quickstart_local


def test_quickstart_runs_every_stage(finished):
    st = _status(finished)
    nodes = ["sample", "ingest_rlds", "ingest_ego", "quality", "mixture", "train_lam", "label"]
    assert [n["node"] for n in st["nodes"]] == nodes
    assert all(n["status"] == "completed" for n in st["nodes"])
    label = st["nodes"][-1]
    assert label["count_out"] > 0 and label["count_in"] == label["count_out"] + label["count_quarantined"]


def test_every_label_row_validates_and_points_at_an_episode_and_frame(finished):
    root = Path(finished) / "root"
    store = EpisodeStore(str(root))
    parts = sorted((root / "labels" / "quickstart").rglob("part-*.parquet"))
    assert parts
    n = 0
    for p in parts:
        t = schema.read(str(p), "latent_label")  # validates against schemas/latent_label.json
        for ds in set(t["dataset_id"].to_pylist()):
            eps = {e["episode_id"]: e for e in store.episodes(ds).to_pylist()}
            rows = t.filter(pc.equal(t["dataset_id"], ds)).to_pylist()
            for r in rows:
                ep = eps[r["episode_id"]]
                assert 0 <= r["t"] < r["t_next"] < ep["num_steps"]
                assert r["t_next"] - r["t"] == r["stride"]
            n += len(rows)
    assert n > 0


def test_second_run_skips_everything_in_seconds(finished):
    t0 = time.monotonic()
    r = _run(finished)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    assert {n["status"] for n in _status(finished)["nodes"]} == {"skipped"}
    assert wall < 60, f"a fully skipped rerun took {wall:.0f}s"


def test_sigkill_half_way_then_rerun_equals_uninterrupted(finished, tmp_path):
    w = tmp_path / "killed"
    # The sample is copied rather than regenerated only to save time (tests/faults/ regenerates it).
    shutil.copytree(Path(finished) / "sample", w / "sample")
    cmd = [*VILLAX, "dag", "run", DAG, "--workdir", str(w), "--param", f"lam_steps={LAM_STEPS}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    ckpt = w / "root" / "lam" / "quickstart"
    deadline = time.monotonic() + 600
    try:  # kill the whole process group (driver + Ray) once training has written a checkpoint
        while time.monotonic() < deadline and proc.poll() is None:
            written = ckpt.is_dir() and any(
                d.name.startswith("step-") and not d.name.endswith(".tmp") for d in ckpt.iterdir()
            )
            if written:
                break
            time.sleep(0.2)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert not (ckpt / "final").exists()
    r = _run(w)
    assert r.returncode == 0, r.stderr[-3000:]
    statuses = {n["node"]: n["status"] for n in _status(w)["nodes"]}
    assert statuses["mixture"] == "skipped" and statuses["train_lam"] == "completed"
    assert _outputs(w) == _outputs(finished)
