"""LAM training with Ray Train workers on different nodes of a cluster, shards and checkpoints on S3, and a
node lost in the middle: the run finishes from its latest checkpoint with the weights of an uninterrupted
run (which here even ran on another cluster, from local disk).

The cluster (``ray.cluster_utils.Cluster``: a head and two one-CPU worker nodes, plus the node that
replaces the lost one) runs in a subprocess, tests/pipeline/lam/node_loss_run.py: this test process
already holds its own Ray.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from pipeline import storage
from tests.villax_models.lam.training_checks import same_weights, strip_timing
from villax_models.lam.train import fit, read_metrics

from .factory import world_config, world_data
from .node_loss_run import SETTINGS

pytestmark = pytest.mark.slow
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))


def test_training_on_a_cluster_survives_losing_a_node(tmp_path, s3_root, ray_cluster):
    shards, out = f"{s3_root}/world", f"{s3_root}/lam/run"
    world_data(shards)
    stdout, stderr = tmp_path / "run.out", tmp_path / "run.err"  # files: a full pipe would block the run
    with open(stdout, "w") as o, open(stderr, "w") as e:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tests.pipeline.lam.node_loss_run", shards, out],
            cwd=REPO,
            env=dict(os.environ),
            stdout=o,
            stderr=e,
            start_new_session=True,
        )
    try:  # the uninterrupted run meanwhile, in this process's Ray from local disk (same world size)
        ref = fit(world_config(**SETTINGS), world_data(str(tmp_path / "world")), str(tmp_path / "ref"))
        proc.wait(timeout=400)
    finally:
        if proc.poll() is None:  # failed or timed out: take the cluster's processes down with it
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, stdout.read_text()[-3000:] + stderr.read_text()[-5000:]
    log = json.loads(stdout.read_text().strip().splitlines()[-1])
    assert "error" not in log, log
    # a node that ran a training worker was removed before the run had finished, and a new one joined
    assert log["removed_node"] in log["worker_nodes"] and not log["final_existed_at_removal"]
    assert log["checkpoint_at_removal"] < SETTINGS["steps"]
    assert len(log["nodes_used"]) == 3 and log["removed_node"] in log["nodes_used"]
    assert log["final"] == f"{out}/final"
    with storage.local_tree(log["final"]) as got:
        same_weights(ref, got)
    assert strip_timing(read_metrics(out)) == strip_timing(read_metrics(str(tmp_path / "ref")))
