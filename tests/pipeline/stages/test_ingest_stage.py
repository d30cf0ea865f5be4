"""The ingest stage end to end on Ray: real TFRecords through tfds, real MP4 encoding, the store."""

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline import storage
from pipeline.engine import RunContext, UnitFailed
from pipeline.errors import ConfigError
from pipeline.fixtures.rlds import corrupt_tfrecord, record_offsets, write_rlds
from pipeline.frames import read_episode_frames
from pipeline.ingest import job as ingest_job
from pipeline.ingest.rlds import RldsReader
from pipeline.registry import load_registry
from pipeline.stages.ingest import IngestConfig, IngestStage
from pipeline.stages.sample import SampleConfig, SampleStage
from pipeline.store import EpisodeStore
from tests.pipeline.ingest.s3util import episode_rows, step_rows, upload_tree

BRIDGE = Path(__file__).parents[3].parent / "shared" / "data" / "rlds" / "bridge_dataset" / "1.0.0"
if not BRIDGE.is_dir():  # a clone elsewhere (CI): the shared data where the workplace keeps it
    BRIDGE = Path("/work/shared/data/rlds/bridge_dataset/1.0.0")


@pytest.fixture(scope="module")
def demo_source(tmp_path_factory):
    out = tmp_path_factory.mktemp("src")
    return write_rlds("demo_rlds", out, num_episodes=4, steps_per_episode=6, seed=3, episodes_per_shard=2)


def _ingest(source, root, dataset="demo_rlds"):
    return IngestStage().run(
        IngestConfig(dataset=dataset, source=str(source), root=str(root)), RunContext(workdir=str(root), quiet=True)
    )


def test_ingest_writes_store_and_rerun_is_idempotent(ray_cluster, demo_source, tmp_path):
    r1 = _ingest(demo_source, tmp_path)
    assert (r1.count_in, r1.count_out, r1.count_quarantined) == (4, 4, 0)
    store = EpisodeStore(str(tmp_path))
    eps = store.episodes("demo_rlds")
    assert len(eps) == 4 and set(eps["num_steps"].to_pylist()) == {5}  # bridge layout drops the first step
    ep = eps.to_pylist()[0]
    steps = store.episode_steps("demo_rlds", ep["episode_id"])
    assert steps["step_index"].to_pylist() == list(range(ep["num_steps"]))
    assert Path(ep["videos"][0]["uri"]).is_file() and ep["videos"][0]["num_frames"] == ep["num_steps"]
    r2 = _ingest(demo_source, tmp_path)  # markers match: nothing redone, same counts
    assert r2.details["units_run"] == 0 and r2.count_out == 4
    assert store.episodes("demo_rlds")["episode_id"].to_pylist() == eps["episode_id"].to_pylist()
    parts = list((tmp_path / "episodes" / "demo_rlds" / "episodes").iterdir())
    assert len(parts) == 2 and not any(".tmp-" in p.name for p in parts)


def test_corrupt_record_is_quarantined_and_counts_reconcile(ray_cluster, tmp_path):
    src = write_rlds("demo_rlds", tmp_path / "src", num_episodes=4, steps_per_episode=6, seed=4, episodes_per_shard=4)
    shard = sorted(src.glob("*.tfrecord*"))[0]
    off, _ = record_offsets(shard)[2]
    corrupt_tfrecord(shard, off + 20)
    r = _ingest(src, tmp_path / "root")
    assert r.count_in == r.count_out + r.count_quarantined
    assert r.count_out == 2 and r.details["quarantine_reasons"] == {"corrupt_tfrecord": 2}
    q = EpisodeStore(str(tmp_path / "root")).quarantine("demo_rlds").to_pylist()
    assert all(str(shard) in row["message"] for row in q)


@pytest.mark.skipif(not BRIDGE.is_dir(), reason=f"real Bridge sample not found at {BRIDGE} (shared/ data absent)")
def test_real_bridge_sample_ingests_completely(ray_cluster, tmp_path):
    r = _ingest(BRIDGE, tmp_path, dataset="bridge_dataset")
    assert (r.count_in, r.count_out, r.count_quarantined) == (50, 50, 0)
    eps = EpisodeStore(str(tmp_path)).episodes("bridge_dataset").to_pylist()
    dropped = sum(json.loads(e["extra_json"])["rlds"]["dropped_steps"] for e in eps)
    assert sum(e["num_steps"] for e in eps) + dropped == 500  # 50 episodes x 10 raw steps
    assert {e["split"] for e in eps} == {"train", "val"} and all(e["language"] for e in eps)
    reader = RldsReader(load_registry().get("bridge_dataset"))
    by_key = {e["source_key"]: e for e in eps}
    raw = next(ep for unit in reader.list_units(str(BRIDGE)) for ep in reader.read_unit(unit))
    stored = read_episode_frames(by_key[raw.source_key], camera="image_0")
    assert stored.shape == raw.frames["image_0"].shape
    # H.264 at CRF 18 on 64x64 real frames: a few grey levels on average.
    assert np.abs(stored.astype(int) - raw.frames["image_0"].astype(int)).mean() < 4.0


class _InProcess(RunContext):
    """Units run in this process: an outage test needs its short storage timeouts where the reads happen,
    and Ray's workers keep the settings the session started them with (pipeline.ray_env.job_env)."""

    def tasks(self, num_cpus=1.0, *, local_source=None, max_in_flight=None, in_process=False):
        return super().tasks(num_cpus, local_source=local_source, max_in_flight=max_in_flight, in_process=True)


def test_an_outage_fails_the_unit_loudly_and_a_rerun_completes(demo_source, s3_server, s3_root, monkeypatch):
    src = upload_tree(demo_source, f"{s3_root}/src")
    ref, root = f"{s3_root}/ref", f"{s3_root}/store"

    def run(r):
        return IngestStage().run(
            IngestConfig(dataset="demo_rlds", source=src, root=r), _InProcess(workdir=str(r), quiet=True)
        )

    run(ref)  # the uninterrupted run, for comparison
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "2")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.05")
    monkeypatch.setenv("VILLAX_S3_REQUEST_TIMEOUT_S", "1")  # curl's low-speed limit is 1 s: no gain below
    monkeypatch.setenv("VILLAX_S3_CONNECT_TIMEOUT_S", "1")  # (also a new S3 client: timeouts are per client)
    paused = []

    def outage_after_first_unit(unit, marker):  # the engine's on_commit hook, in the driver
        if not paused:
            paused.append(unit.key)
            s3_server.pause()

    monkeypatch.setattr(ingest_job, "warn_unexpected", outage_after_first_unit)
    try:
        with pytest.raises(UnitFailed) as ei:
            run(root)
    finally:
        s3_server.resume()
    err = str(ei.value)
    assert paused and ei.value.unit_key != paused[0] and ei.value.unit_key in err
    assert "storage error" in err and (f"{root}/" in err or f"{src}/" in err), err  # names the unreachable object
    store = EpisodeStore(root)
    assert len(store.quarantine("demo_rlds")) == 0  # an outage is not bad data
    qdir = storage.join(store.dataset_dir("demo_rlds"), "quarantine")
    assert storage.list_files(qdir, ".parquet") == store.files("demo_rlds", "quarantine")  # none from the failed unit
    again = run(root)  # after the outage: only the failed unit is redone
    assert again.details["units_run"] == 1 and again.count_quarantined == 0 and again.count_out == 4
    prefixes = {ref: "<ROOT>", root: "<ROOT>"}
    assert episode_rows(root, "demo_rlds", prefixes) == episode_rows(ref, "demo_rlds", prefixes)
    assert step_rows(root, "demo_rlds") == step_rows(ref, "demo_rlds")


def test_sample_is_local_and_idempotent(tmp_path, s3_root):
    with pytest.raises(ConfigError, match="local folder"):
        SampleStage().run(SampleConfig(out=f"{s3_root}/sample"), RunContext(workdir=str(tmp_path), quiet=True))
    cfg = SampleConfig(out=str(tmp_path / "sample"), rlds_episodes=1, rlds_steps=2, ego_videos=1, ego_clips_per_video=1)
    (tmp_path / "sample" / "ego").mkdir(parents=True)
    (tmp_path / "sample" / "ego" / "half-written.mp4").write_bytes(b"x")  # a killed attempt, no marker
    r = SampleStage().run(cfg, RunContext(workdir=str(tmp_path), quiet=True))
    assert not (tmp_path / "sample" / "ego" / "half-written.mp4").exists()
    files = {p: p.stat().st_mtime_ns for p in (tmp_path / "sample").rglob("*") if p.is_file()}
    assert (tmp_path / "sample" / "_SAMPLE_COMPLETE").is_file() and Path(r.details["rlds"]).is_dir()
    again = SampleStage().run(cfg, RunContext(workdir=str(tmp_path), quiet=True))
    assert again.details == r.details
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "sample").rglob("*") if p.is_file()} == files
