"""Mixtures with the store on an object store (a real S3 server on loopback): the same shard bytes as a
local build, readers that go through pipeline.storage, an outage that fails loudly and resumes, and
requests per shard that do not grow with its samples."""

import hashlib
import json
import threading
import uuid

import numpy as np
import pytest

from pipeline import storage
from pipeline.engine import RunContext
from pipeline.errors import ConfigError, VillaxError
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.mixture.build import build_mixture, shard_ledger
from pipeline.mixture.codec import ShardIndex
from pipeline.mixture.manifest import read_manifest, train_inputs
from pipeline.mixture.reader import mixture_dataset
from pipeline.mixture.spec import load_spec
from pipeline.registry import load_registry
from pipeline.stages.mixture import MixtureConfig, MixtureStage
from pipeline.store import EpisodeStore
from tests.pipeline.mixture.factory import Ds, make_store, whole_segments, write_spec

REG = load_registry()
QUIET = dict(log=lambda m: None)
DATASETS = [Ds("demo_rlds", [60, 60, 42]), Ds("demo_ego", [60, 48], proprio=False)]


def quickstart_like(path, name: str, shard_samples: int = 6) -> str:
    """The quickstart mixture's shape (robot + human, 70/30, 4-frame clips, val split), on the tiny store."""
    return write_spec(
        path / f"{name}.yaml",
        name,
        [dict(dataset_id="demo_rlds", weight=70), dict(dataset_id="demo_ego", weight=30)],
        seed=0,
        shard_samples=shard_samples,
        split=dict(train=0.8, val=0.2),
    )


@pytest.fixture(scope="module")
def stores(tmp_path_factory, s3_server):
    """The same tiny store on a local disk and on the S3 server; the local build of the mixture."""
    base = tmp_path_factory.mktemp("objstore")
    local, remote = str(base / "root"), f"s3://villax-test/{uuid.uuid4().hex[:12]}"
    for root in (local, remote):
        make_store(root, DATASETS)
        for ds in DATASETS:
            whole_segments(root, ds.dataset_id)
    spec = quickstart_like(base, "objmix")
    ref = build_mixture(load_spec(spec, REG), REG, local, **QUIET)
    return local, remote, spec, ref.manifest


def shard_facts(manifest):
    return [(s["split"], s["path"], s["num_samples"], s["bytes"], s["sha256"]) for s in manifest["shards"]]


def test_a_build_on_s3_on_ray_equals_the_local_build_and_reads_back(stores, ray_cluster, s3_server, tmp_path):
    local, remote, spec, ref = stores
    MixtureStage().run(MixtureConfig(spec=spec, root=remote), RunContext(workdir=str(tmp_path), quiet=True))
    mdir = StoreLayout(remote).mixture_dir("objmix")
    layout = MixtureLayout(mdir)
    m = read_manifest(mdir)
    assert shard_facts(m) == shard_facts(ref) and len(m["shards"]) >= 4
    for s in m["shards"]:  # the bytes on the store are what the manifest says
        assert hashlib.sha256(storage.read_bytes(layout.resolve(s["path"]))).hexdigest() == s["sha256"]

    # what LAM training reads: the train shards checked against the manifest, and the statistics
    shards, stats, manifest = train_inputs(mdir)
    assert shards == [layout.resolve(s["path"]) for s in m["shards"] if s["split"] == "train"]
    local_dir = StoreLayout(local).mixture_dir("objmix")
    assert stats == json.loads(storage.read_text(MixtureLayout(local_dir).stats))["datasets"] and manifest == m

    # random access through the member index beside each shard: no scan, three small requests per shard
    # (the index: HEAD + GET; the shard's size: HEAD), then one byte range per sample
    n0 = len(s3_server.requests())
    index = ShardIndex(shards)
    assert len(s3_server.requests()) - n0 <= 3 * len(shards)
    theirs = ShardIndex(train_inputs(local_dir)[0])
    assert len(index) == len(theirs) == sum(s["num_samples"] for s in m["shards"] if s["split"] == "train")
    for i in (0, len(index) - 1):
        a, b = index.read(i), theirs.read(i)
        assert a["key"] == b["key"] and np.array_equal(a["frames"], b["frames"]) and a["meta"] == b["meta"]

    # the WebDataset reader streams the s3 shards through pipeline.storage: the local build's samples
    got = {s["key"]: s for s in mixture_dataset(mdir, "val", normalise=True)}
    want = {s["key"]: s for s in mixture_dataset(local_dir, "val", normalise=True)}
    assert sorted(got) == sorted(want) and got
    for k in want:
        assert all(np.array_equal(got[k][f].numpy(), want[k][f].numpy()) for f in ("video", "states", "future_mask"))

    # a shard gone from the bucket: training inputs name the manifest's field, not a stack trace
    storage.delete(shards[-1])
    with pytest.raises(ConfigError, match=r"manifest.json: field 'shards': 1 train shard\(s\) missing or changed"):
        train_inputs(mdir)


def _marker_done(method: str, path: str, status: int, path_part: str) -> bool:
    """A request that completed a marker's upload under ``path_part`` (a single PUT or a multipart's last POST)."""
    key, _, query = path.partition("?")
    return (
        path_part in key
        and key.endswith(".json")
        and status == 200
        and (method == "PUT" and "partNumber" not in query or method == "POST" and "uploadId" in query)
    )


def _pause_after(s3_server, n0: int, path_part: str, done: threading.Event, paused: threading.Event) -> None:
    """Pause the server as soon as a marker upload under ``path_part`` has completed (a shard committed)."""
    while not done.wait(0.01):
        if any(_marker_done(*r, path_part) for r in s3_server.requests()[n0:]):
            s3_server.pause()
            paused.set()
            return


def test_an_outage_fails_the_build_loudly_and_a_rerun_resumes_it(stores, s3_server, monkeypatch):
    local, remote, spec, ref = stores
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "2")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.05")
    monkeypatch.setenv("VILLAX_S3_REQUEST_TIMEOUT_S", "1")
    out = StoreLayout(remote).mixture_dir("outage")
    layout = MixtureLayout(out)
    marker_path = layout.units.split("://", 1)[1] + "/"
    done, paused = threading.Event(), threading.Event()
    watcher = threading.Thread(
        target=_pause_after, args=(s3_server, len(s3_server.requests()), marker_path, done, paused), daemon=True
    )
    watcher.start()
    try:
        with pytest.raises(VillaxError) as failed:
            build_mixture(load_spec(spec, REG), REG, remote, out, **QUIET)
    finally:
        done.set()
        watcher.join()
        s3_server.resume()
    assert paused.is_set()
    assert "mixture objmix: shards: unit" in str(failed.value) and "storage error during" in str(failed.value)
    assert not storage.exists(layout.manifest)  # no manifest claims the shards
    committed = shard_ledger(layout).markers()
    assert 1 <= len(committed) < len(ref["shards"])
    for m in committed.values():  # what a marker lists is there, whole
        assert all(storage.size(layout.resolve(f["path"])) == f["size"] for fs in m["files"].values() for f in fs)

    rep = build_mixture(load_spec(spec, REG), REG, remote, out, **QUIET)
    assert shard_facts(rep.manifest) == shard_facts(ref)
    assert set(committed) <= set(rep.details["shards"]["reused"])  # resumed shard by shard


def test_requests_per_shard_do_not_grow_with_its_samples(stores, s3_server, tmp_path):
    """Requests of each shard's unit (those between two shard markers of a build run in process), for
    shards of ~3 and ~11 samples: the same bound (steps parts, videos, the shard's own files)."""
    _, remote, _, _ = stores
    store = EpisodeStore(remote)
    for ds in DATASETS:  # videos in this node's cache first, as after any earlier build on this node
        for ep in store.episodes(ds.dataset_id).to_pylist():
            with storage.local_copy(ep["videos"][0]["uri"]):
                pass
    per_shard = {}
    for n in (4, 16):
        spec = load_spec(quickstart_like(tmp_path, f"req{n}", shard_samples=n), REG)
        n0 = len(s3_server.requests())
        rep = build_mixture(spec, REG, remote, **QUIET)
        log = s3_server.requests()[n0:]
        units = MixtureLayout(StoreLayout(remote).mixture_dir(spec.name)).units.split("://", 1)[1] + "/"
        ends = [i for i, r in enumerate(log) if _marker_done(*r, units)]
        assert len(ends) == len(rep.manifest["shards"]) >= 3
        windows = np.diff(ends)  # one shard's unit each (the first shard's window also
        samples = [s["num_samples"] for s in rep.manifest["shards"]][1:]  # holds the preparation: left out)
        per_shard[n] = (float(windows.mean()), int(windows.max()), float(np.mean(samples)))
    (small, _, s_small), (big, big_max, s_big) = per_shard[4], per_shard[16]
    assert s_big >= 2.5 * s_small, per_shard
    assert big <= 1.25 * small + 2 and big_max <= 1.5 * small + 4, per_shard  # ~3x the samples, not ~3x the requests
    print(f"requests per shard (mean, max, samples per shard): {per_shard}")


def test_shards_are_exact_when_their_videos_do_not_fit_the_local_cache(stores, tmp_path, monkeypatch):
    """A node cache too small for one shard's videos: each is let go for the next (and fetched again when
    needed), the bytes do not change."""
    local, remote, _, _ = stores
    spec = load_spec(quickstart_like(tmp_path, "tinycache", shard_samples=16), REG)
    want = build_mixture(spec, REG, local, **QUIET)
    monkeypatch.setenv("VILLAX_CACHE_BYTES", "6000")  # videos here are 3-4 kB: one fits, two do not
    monkeypatch.setenv("VILLAX_CACHE_DIR", str(tmp_path / "cache"))
    got = build_mixture(spec, REG, remote, **QUIET)
    assert shard_facts(got.manifest) == shard_facts(want.manifest) and got.details["sample_errors"] == 0
