"""LAM training on a multi-node Ray cluster that loses a node: run by test_node_loss.py in a subprocess.

    python -m tests.pipeline.lam.node_loss_run SHARDS_URI OUT_URI      (AWS_* variables: the S3 server)

Starts ``ray.cluster_utils.Cluster``: a head without CPUs (the driver) and two worker nodes of one CPU,
so the two Ray Train workers land on different nodes. The clips are the synthetic world's shards on
S3 (``SHARDS_URI``, written by the test), read through a source that also records each worker's node
on S3 and slows every read a little, so the run lasts long enough to lose a node in the middle. Once
the step-3 checkpoint is complete on S3, the node of one worker is removed (its raylet and worker
processes killed) and a new empty node joins, as an autoscaler would replace it; Ray Train's
FailureConfig then restarts the worker group from the latest checkpoint on S3. Prints one JSON line:
what happened (for the test to check) and the final checkpoint's URI.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import ray
from ray.cluster_utils import Cluster

from experiments.lam.synthetic import dataset_stats
from pipeline import storage
from pipeline.mixture.codec import ShardIndex
from pipeline.ray_env import job_env
from tests.pipeline.lam.factory import world_config, world_samples
from villax_models.lam.train import TrainData, checkpoint_complete, checkpoint_step, fit, latest_checkpoint

READ_DELAY_S = 0.05
SETTINGS = dict(steps=9, batch_size=2, num_workers=2)  # checkpoints at steps 3, 6, 9


class TracedClips:
    """A ClipSource around another: records the node it is read on (one marker per node and pid)."""

    def __init__(self, inner, marks: str):
        self.inner, self.marks, self._marked = inner, marks, False

    def __len__(self) -> int:
        return len(self.inner)

    def read(self, i: int) -> dict:
        if not self._marked:
            ctx = ray.get_runtime_context()
            storage.write_text(storage.join(self.marks, f"{ctx.get_node_id()}-{ctx.get_worker_id()[:8]}"), "")
            self._marked = True
        time.sleep(READ_DELAY_S)
        return self.inner.read(i)


def _lose_a_node(cluster: Cluster, nodes: dict[str, object], out: str, marks: str, log: dict) -> None:
    """When step-3 is complete on S3: remove a node that runs a training worker, add a fresh one."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not checkpoint_complete(f"{out}/step-000003"):
        time.sleep(0.1)
    busy = {storage.basename(u).split("-")[0] for u in storage.list_files(marks)}
    victim = next(n for n in sorted(busy) if n in nodes)
    log["removed_node"], log["checkpoint_at_removal"] = victim, checkpoint_step(latest_checkpoint(out))
    log["removed_at_s"] = round(time.monotonic() - log["t0"], 1)
    log["final_existed_at_removal"] = storage.exists(f"{out}/final/model.safetensors")
    cluster.remove_node(nodes[victim], allow_graceful=False)
    cluster.add_node(num_cpus=1)


def main(shards: str, out: str) -> None:
    # Node health checks every 0.5 s, dead after 3 misses (Ray's defaults take ~15 s to declare a node dead).
    health = {"health_check_initial_delay_ms": 0, "health_check_period_ms": 500, "health_check_failure_threshold": 3}
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "_system_config": health})
    workers = [cluster.add_node(num_cpus=1) for _ in range(2)]
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": job_env()})
    index = ShardIndex(storage.list_files(shards, ".tar"))
    marks = f"{out}-nodes"
    data = TrainData(
        TracedClips(index, marks), dataset_stats(world_samples()), tuple(storage.basename(p) for p in index.paths)
    )
    log: dict = {"worker_nodes": [n.node_id for n in workers]}
    result: dict = {}

    def train() -> None:  # on a thread: nodes are added on the main thread (Ray installs signal handlers)
        try:
            result["final"] = fit(world_config(**SETTINGS, max_failures=2), data, out)
        except BaseException as exc:  # noqa: BLE001 - reported below
            result["error"] = repr(exc)

    t0 = log["t0"] = time.monotonic()
    trainer = threading.Thread(target=train)
    trainer.start()
    _lose_a_node(cluster, {n.node_id: n for n in workers}, out, marks, log)
    trainer.join()
    log.update(
        result,
        wall_s=round(time.monotonic() - t0, 1),
        nodes_used=sorted({storage.basename(u).split("-")[0] for u in storage.list_files(marks)}),
    )
    ray.shutdown()
    cluster.shutdown()
    print(json.dumps(log))


if __name__ == "__main__":
    main(*sys.argv[1:3])
