"""Labelling with the store root and the checkpoint on an object store (the loopback S3 server), and outages.

The same tiny store is written twice, to a local folder and to ``s3://`` (factory.build_store with a root
URI: videos encoded and uploaded as ingest does), and labelled by the same checkpoint, once from its local
folder and once from its copy in the bucket. The rows must be equal. An outage (the S3 server stopped with
SIGSTOP while the job runs) must fail the stage loudly, quarantine nothing, and leave a set that a rerun
completes to exactly the uninterrupted rows.
"""

from __future__ import annotations

import threading
import time
import uuid

import pyarrow as pa
import pytest

from pipeline import schema, storage
from pipeline.engine import RunContext, UnitFailed
from pipeline.errors import VillaxError
from pipeline.labeling import checkpoint, job, label_files, manifest, quarantine_files
from pipeline.labeling.checkpoint import checkpoint_hash
from pipeline.labeling.labelset import ledger
from pipeline.labeling.writer import COMMIT_DELAY_ENV
from pipeline.stages.label import LabelConfig, LabelStage
from tests.pipeline.labeling.factory import build_store, tiny_checkpoint

COLS = ("dataset_id", "episode_id", "segment_index", "phase", "t", "t_next", "codes")
OUTAGE_ENV = dict(
    VILLAX_STORAGE_RETRIES="2",
    VILLAX_STORAGE_BACKOFF_S="0.05",
    VILLAX_S3_REQUEST_TIMEOUT_S="1",
    VILLAX_S3_CONNECT_TIMEOUT_S="1",
)


def rows(root: str, label_set: str) -> list[tuple]:
    t = pa.concat_tables([schema.read(f, "latent_label") for f in label_files(root, label_set)])
    return sorted(zip(*(t[c].to_pylist() for c in COLS)))


def quarantined(root: str, label_set: str) -> list[tuple]:
    qs = [schema.read(f, "quarantine") for f in quarantine_files(root, label_set)]
    return sorted((r["episode"], r["reason"]) for q in qs for r in q.to_pylist())


@pytest.fixture(scope="module")
def stores(tmp_path_factory, ray_cluster, s3_server):
    tmp = tmp_path_factory.mktemp("label-s3")
    remote = f"s3://villax-test/{uuid.uuid4().hex[:12]}"
    local = build_store(tmp / "local", n_robot=3, human_clips=1, split=False, short=False)
    s3 = build_store(tmp / "s3", n_robot=3, human_clips=1, split=False, short=False, root=storage.join(remote, "store"))
    ckpt = tiny_checkpoint(tmp / "ckpt", seed=4)
    s3_ckpt = storage.join(remote, "lam", "tiny", "final")
    storage.copy_tree(ckpt, s3_ckpt)
    ctx = RunContext(workdir=str(tmp), registry_files=(local["registry"],), quiet=True)
    return dict(local=local, s3=s3, ckpt=ckpt, s3_ckpt=s3_ckpt, ctx=ctx, tmp=tmp)


def label(w: dict, root: str, ckpt: str, label_set: str, **kw):
    return LabelStage().run(
        LabelConfig(root=root, checkpoint=ckpt, label_set=label_set, episodes_per_unit=1, **kw), w["ctx"]
    )


def test_s3_root_and_s3_checkpoint_give_the_local_rows(stores, s3_server):
    w = stores
    assert checkpoint_hash(w["s3_ckpt"]) == checkpoint_hash(w["ckpt"])  # same files, same hash, wherever they are
    here = label(w, w["local"]["root"], w["ckpt"], "v1")
    n0 = len(s3_server.requests())
    there = label(w, w["s3"]["root"], w["s3_ckpt"], "v1")
    n_requests = len(s3_server.requests()) - n0
    assert rows(w["s3"]["root"], "v1") == rows(w["local"]["root"], "v1")
    assert there.count_out == here.count_out == 37 and there.count_in == here.count_in
    # a video that downloads but does not decode is bad data, on s3 as locally
    assert (
        quarantined(w["s3"]["root"], "v1")
        == quarantined(w["local"]["root"], "v1")
        == [(w["s3"]["ids"]["broken"], "undecodable_video")]
    )
    man = manifest.read(w["s3"]["root"], "v1")
    assert man["checkpoint"]["hash"] == manifest.read(w["local"]["root"], "v1")["checkpoint"]["hash"]
    assert man["checkpoint"]["path"] == w["s3_ckpt"]
    # object-store requests grow with units and episodes, not with frames (no per-frame GET or PUT)
    assert n_requests < 40 * there.details["units"], (n_requests, there.details["units"])
    again = label(w, w["s3"]["root"], w["s3_ckpt"], "v1")
    assert again.details["units_run"] == 0 and again.count_out == there.count_out


def test_a_video_that_cannot_be_fetched_fails_the_job_not_the_episode(stores, s3_server, monkeypatch):
    """The decode tasks of the real Ray Data pipeline meet the outage (planned before it, checkpoint local):
    the job fails with the unit and the video named, no episode is quarantined, nothing is committed."""
    for k, v in OUTAGE_ENV.items():
        monkeypatch.setenv(k, v)
    w = stores
    cfg = LabelConfig(root=w["s3"]["root"], checkpoint=w["ckpt"], label_set="dark", datasets=["lab_robot"])
    ckpt = checkpoint.load(cfg.checkpoint)
    lam = ckpt.model.config
    job.open_label_set(cfg, ckpt)
    work = job.plan_work(cfg, w["ctx"], ckpt.hash, lam)
    s3_server.pause()
    try:
        t0 = time.monotonic()
        with pytest.raises(UnitFailed) as ei:
            job.execute(cfg, w["ctx"], lam, ckpt, work)
        elapsed = time.monotonic() - t0
    finally:
        s3_server.resume()
    msg = str(ei.value)
    assert msg.startswith("label dark: unit lab_robot/") and ".mp4: storage error" in msg and "\n" not in msg, msg
    assert ei.value.unit_key in {u.key for u in work.pending}
    assert ledger(w["s3"]["root"], "dark").markers() == {} and quarantined_or_none(w["s3"]["root"], "dark") == []
    assert elapsed < 60, elapsed


def quarantined_or_none(root: str, label_set: str) -> list[tuple]:
    return quarantined(root, label_set) if quarantine_files(root, label_set) else []


def test_outage_mid_run_fails_loudly_quarantines_nothing_and_a_rerun_completes(stores, s3_server, monkeypatch):
    w = stores
    root = w["s3"]["root"]
    if not label_files(root, "v1"):  # the uninterrupted run (made by the first test when it ran)
        label(w, root, w["s3_ckpt"], "v1")
    for k, v in OUTAGE_ENV.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv(COMMIT_DELAY_ENV, "0.3")
    led = ledger(root, "cut")
    paused = threading.Event()
    stop = threading.Event()

    def cut_after_first_commit() -> None:
        while not stop.is_set():
            if led.markers():
                s3_server.pause()
                paused.set()
                return
            time.sleep(0.05)

    watcher = threading.Thread(target=cut_after_first_commit, daemon=True)
    watcher.start()
    try:
        with pytest.raises(VillaxError) as ei:
            label(w, root, w["s3_ckpt"], "cut")
    finally:
        stop.set()
        watcher.join(10)
        s3_server.resume()
    assert paused.is_set(), "the outage did not start during the run"
    assert isinstance(ei.value, (UnitFailed, storage.StorageError)) or "storage error" in str(ei.value)
    assert "storage error" in str(ei.value) and "\n" not in str(ei.value), str(ei.value)
    committed = led.markers()
    assert 0 < len(committed) < len(ledger(root, "v1").markers())
    assert all(
        m["counts"]["quarantined"] == 0 or m["details"]["reasons"] == {"undecodable_video": 1}
        for m in committed.values()
    )  # nothing quarantined for the outage
    assert set(quarantined(root, "cut")) <= {(w["s3"]["ids"]["broken"], "undecodable_video")}
    monkeypatch.setenv(COMMIT_DELAY_ENV, "0")
    res = label(w, root, w["s3_ckpt"], "cut")
    assert 0 < res.details["units_run"] < res.details["units"]
    assert rows(root, "cut") == rows(root, "v1") and quarantined(root, "cut") == quarantined(root, "v1")
