"""The scale-out acceptance: the quickstart DAG with its root on S3 and its work on a 3-node Ray cluster.

Real parts only: a moto_server subprocess speaking S3 on loopback, three raylets started by
``ray.cluster_utils.Cluster`` (a head and two workers), and the real ``villax`` CLI joining the cluster
with ``--address``. Every node of such a cluster sees this machine's disk, so the tests also check
that nothing under the S3 root points at a local path (what a real cluster, whose nodes share no disk,
could not read). Compared with the local run of the same sample (tests/test_quickstart.py): the label
rows and the mixture shards' bytes.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest

from pipeline import schema, storage
from pipeline.labeling.labelset import label_files
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.store import EpisodeStore
from tests.quickstart_run import DAG, VILLAX, quickstart_env

pytestmark = pytest.mark.slow
LABEL_KEYS = ("dataset_id", "episode_id", "t", "t_next", "phase")


@pytest.fixture(scope="module")
def cluster(s3_server):
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
    workers = [c.add_node(num_cpus=2) for _ in range(2)]
    c.wait_for_nodes()
    yield c, workers
    c.shutdown()


def _run_on_cluster(address: str, workdir: Path, root: str, sample: Path, via_env: bool = False) -> subprocess.Popen:
    """``villax dag run`` joining the cluster with ``--address`` or, as inside ``ray job submit``, through
    the ``RAY_ADDRESS`` variable."""
    env = dict(quickstart_env()["env"], **({"RAY_ADDRESS": address} if via_env else {}))
    join = [] if via_env else ["--address", address]
    cmd = [
        *VILLAX,
        "dag",
        "run",
        DAG,
        "--workdir",
        str(workdir),
        *join,
        "--param",
        f"root={root}",
        "--param",
        f"sample={sample}",
        *quickstart_env()["params"],
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def label_rows(root: str) -> list[tuple]:
    rows = []
    for f in label_files(root, "quickstart"):
        t = schema.read(f, "latent_label", columns=list(LABEL_KEYS))
        rows.extend(zip(*(t[k].to_pylist() for k in LABEL_KEYS)))
    return sorted(rows)


def shard_digests(root: str) -> dict[str, str]:
    mix = MixtureLayout(StoreLayout(root).mixture_dir("quickstart"))
    manifest = json.loads(storage.read_text(mix.manifest))
    return {
        s["path"]: hashlib.sha256(storage.read_bytes(mix.resolve(s["path"]))).hexdigest() for s in manifest["shards"]
    }


def _check_no_local_references(root: str) -> None:
    store = EpisodeStore(root)
    for ds in ("demo_rlds", "demo_ego"):
        eps = store.episodes(ds)
        uris = [v["uri"] for vs in eps["videos"].to_pylist() for v in vs]
        assert uris and all(u.startswith("s3://") for u in uris), [u for u in uris if not u.startswith("s3://")][:3]
    assert storage.exists(storage.join(root, "lam", "quickstart", "final", "model.safetensors"))


def _finish(proc: subprocess.Popen, timeout: float = 900) -> tuple[int, str]:
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def test_quickstart_on_s3_and_three_nodes_equals_local(cluster, quickstart_local, tmp_path):
    c, _ = cluster
    root = f"s3://villax-test/cluster-{uuid.uuid4().hex[:8]}/store"
    rc, out = _finish(_run_on_cluster(c.address, tmp_path / "w", root, quickstart_local / "sample"))
    assert rc == 0, out[-4000:]
    local_root = str(quickstart_local / "root")
    assert label_rows(root) == label_rows(local_root) and label_rows(root)
    assert shard_digests(root) == shard_digests(local_root)
    _check_no_local_references(root)


def test_losing_a_worker_node_half_way_then_rerun_equals_local(cluster, quickstart_local, tmp_path):
    c, workers = cluster
    root = f"s3://villax-test/nodeloss-{uuid.uuid4().hex[:8]}/store"
    proc = _run_on_cluster(c.address, tmp_path / "w", root, quickstart_local / "sample", via_env=True)
    removed = threading.Event()

    def remove_when_quality_runs() -> None:  # half-way: ingest done, quality's units in flight
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if storage.list_files(StoreLayout(root).measure_units("demo_rlds")):
                c.remove_node(workers[-1])
                removed.set()
                return
            time.sleep(0.2)

    watcher = threading.Thread(target=remove_when_quality_runs, daemon=True)
    watcher.start()
    rc, out = _finish(proc)
    watcher.join()
    assert removed.is_set(), "the run ended before a node could be removed"
    print(f"run with a node removed half-way: exit {rc}" + ("" if rc == 0 else f"\n{out[-1500:]}"))
    if rc != 0:  # Ray may not retry everything a lost node held; the rerun must then finish the job
        rc, out = _finish(_run_on_cluster(c.address, tmp_path / "w", root, quickstart_local / "sample", via_env=True))
    assert rc == 0, out[-4000:]
    assert label_rows(root) == label_rows(str(quickstart_local / "root"))
    assert shard_digests(root) == shard_digests(str(quickstart_local / "root"))
    c.add_node(num_cpus=2)  # leave the module's cluster as it was
    c.wait_for_nodes()
