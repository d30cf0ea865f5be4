"""Ingest with sources and roots on a real S3 server (moto_server on loopback), every source format.

Each fixture source is ingested three ways and compared: local source -> local root (the reference),
the same files uploaded to S3 -> an S3 root, and (for formats whose videos are referenced in place)
local source -> S3 root, where the videos must be copied into the store. Episode and step rows must be
equal up to where source and store live, and the frames must decode the same.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pipeline import storage
from pipeline.engine import RunContext
from pipeline.errors import BadInput
from pipeline.fixtures.agibot import write_agibot
from pipeline.fixtures.lerobot import write_lerobot_v3, write_lerobot_v21
from pipeline.fixtures.mcap_logs import write_mcap
from pipeline.fixtures.rlds import corrupt_tfrecord, record_offsets, write_rlds
from pipeline.fixtures.video import damage_file, write_egocentric_dataset
from pipeline.frames import read_episode_frames
from pipeline.ingest import reader_for
from pipeline.registry import load_registry
from pipeline.stages.ingest import IngestConfig, IngestStage
from pipeline.store import EpisodeStore
from tests.pipeline.ingest.s3util import episode_rows, step_rows, upload_tree

DATASET = {
    "rlds": "demo_rlds",
    "mcap": "mcap_robot",
    "agibot": "agibot_world_beta",
    "lerobot_v21": "lerobot_dataset",
    "lerobot_v30": "lerobot_dataset",
    "ego4d": "ego4d",
    "epic_kitchens": "epic_kitchens_100",
    "ssv2": "something_something_v2",
    "video_manifest": "demo_ego",
}
ENCODED = ("rlds", "mcap")  # image streams: encoded to MP4 under the root
REFERENCED = tuple(f for f in DATASET if f not in ENCODED)  # existing videos: referenced in place
_SOURCES: dict[str, str] = {}


def _write(fmt: str, base: Path) -> str:
    """A tiny source of ``fmt`` under ``base`` (a second or less to write); returns the path to ingest."""
    if fmt == "rlds":
        return str(write_rlds("demo_rlds", base, num_episodes=2, steps_per_episode=4, seed=5, episodes_per_shard=1))
    if fmt == "mcap":
        for i in range(2):
            write_mcap(base / f"run{i}.mcap", seed=i, duration_s=0.6, wrist_hz=None, size=32)
    elif fmt == "agibot":
        write_agibot(base, seed=2, episodes={327: [648642, 648643]}, num_steps=6, size=32)
    elif fmt == "lerobot_v21":
        write_lerobot_v21(base, seed=1, lengths=(5, 6), cameras=("top",), size=32)
    elif fmt == "lerobot_v30":
        write_lerobot_v3(base, seed=1, lengths=(5, 6, 4), cameras=("top",), size=32)  # 2 of 3 share a file
    else:
        write_egocentric_dataset(str(base), fmt, num_videos=1, clips_per_video=2, seed=3, size=(32, 48), seconds=2.5)
    return str(base)


def _source(fmt: str, tmp_path_factory) -> str:
    if fmt not in _SOURCES:
        _SOURCES[fmt] = _write(fmt, tmp_path_factory.mktemp(f"src_{fmt}"))
    return _SOURCES[fmt]


def _ingest(fmt: str, source: str, root: str):
    config = IngestConfig(
        dataset=DATASET[fmt], source=source, root=root, format=fmt.split("_v")[0] if fmt.startswith("lerobot") else fmt
    )
    return IngestStage().run(config, RunContext(workdir=str(root), quiet=True))


def _rows(root: str, fmt: str, prefixes: dict[str, str]) -> tuple[list, list]:
    ds = DATASET[fmt]
    return episode_rows(root, ds, prefixes), step_rows(root, ds)


def _assert_frames_equal(local_root: str, other_root: str, fmt: str) -> None:
    ds = DATASET[fmt]
    local = {r["episode_id"]: r for r in EpisodeStore(local_root).episodes(ds).to_pylist()}
    for row in EpisodeStore(other_root).episodes(ds).to_pylist()[:2]:
        a = read_episode_frames(local[row["episode_id"]])
        b = read_episode_frames(row)
        assert a.shape == b.shape and len(a) == row["num_steps"]
        # Referenced videos are the same bytes; encoded ones are the same frames through x264, which under
        # load may differ by a grey level between processes (docs/decisions.md, "not byte-reproducible").
        tol = 1 if fmt in ENCODED else 0
        assert int(np.abs(a.astype(int) - b.astype(int)).max()) <= tol


@pytest.fixture()
def local_reference(tmp_path):
    def run(fmt: str, tmp_path_factory) -> tuple[str, str]:
        src = _source(fmt, tmp_path_factory)
        root = str(tmp_path / "local_root")
        r = _ingest(fmt, src, root)
        assert r.count_out > 0 and r.count_quarantined == 0, r.details
        return src, root

    return run


@pytest.mark.parametrize("fmt", list(DATASET))
def test_s3_source_and_s3_root_equal_a_local_ingest(
    fmt, local_reference, tmp_path_factory, s3_root, s3_server, ray_cluster
):
    src, local_root = local_reference(fmt, tmp_path_factory)
    src_uri = upload_tree(src, f"{s3_root}/src")
    store = f"{s3_root}/store"
    before = len(s3_server.requests())
    r = _ingest(fmt, src_uri, store)
    per_unit = (len(s3_server.requests()) - before) / r.details["units"]
    assert r.count_quarantined == 0 and r.details["units_run"] == r.details["units"]
    ds = DATASET[fmt]
    want = _rows(local_root, fmt, {os.path.realpath(src): "<SRC>", local_root: "<ROOT>"})
    got = _rows(store, fmt, {src_uri: "<SRC>", store: "<ROOT>"})
    assert got == want and want[0]
    uris = [v["uri"] for row in EpisodeStore(store).episodes(ds).to_pylist() for v in row["videos"]]
    assert uris and all(u.startswith(src_uri if fmt in REFERENCED else store) for u in uris)
    assert not EpisodeStore(store).ledger(ds).files("media")  # a remote source is referenced in place
    _assert_frames_equal(local_root, store, fmt)
    # A sanity bound (markers, parts, a HEAD or two and one GET per source file); that the count does not
    # grow with steps or frames is test_requests_per_unit_do_not_grow_with_steps.
    assert per_unit < 60, per_unit


@pytest.mark.parametrize("fmt", ["agibot", "lerobot_v30", "ego4d", "rlds"])
def test_local_source_into_s3_root_copies_referenced_videos(
    fmt, local_reference, tmp_path_factory, s3_root, ray_cluster
):
    src, local_root = local_reference(fmt, tmp_path_factory)
    store = f"{s3_root}/store"
    r = _ingest(fmt, src, store)
    assert r.count_quarantined == 0
    ds = DATASET[fmt]
    media = f"{store}/episodes/{ds}/media"
    want = _rows(local_root, fmt, {os.path.realpath(src): "<SRC>", local_root: "<ROOT>"})
    got = _rows(store, fmt, {media: "<SRC>", store: "<ROOT>", os.path.realpath(src): "<SRC>"})
    assert got == want
    uris = [v["uri"] for row in EpisodeStore(store).episodes(ds).to_pylist() for v in row["videos"]]
    assert uris and all(u.startswith("s3://") for u in uris)  # nothing under an S3 root points at this disk
    copies = EpisodeStore(store).ledger(ds).files("media")
    if fmt in REFERENCED:
        assert sorted(set(uris)) == sorted(set(copies)) and all(u.startswith(media + "/") for u in uris)
        for uri in copies:  # byte copies of the source files
            rel = uri[len(media) + 1 :]
            assert Path(src, rel).stat().st_size == storage.size(uri)
    else:
        assert not copies  # encoded streams are written to the store
    _assert_frames_equal(local_root, store, fmt)
    again = _ingest(fmt, src, store)  # idempotent: every unit's marker matches
    assert again.details["units_run"] == 0 and again.count_out == r.count_out


@pytest.mark.parametrize("fmt", ["rlds", "agibot"])
def test_requests_per_unit_do_not_grow_with_steps(fmt, tmp_path, s3_root, s3_server, ray_cluster):
    counts = []
    for steps in (4, 24):
        base = tmp_path / f"s{steps}"
        if fmt == "rlds":  # one episode per shard: a unit's steps (and frames) grow, nothing else
            src = str(
                write_rlds("demo_rlds", base, num_episodes=2, steps_per_episode=steps, seed=5, episodes_per_shard=1)
            )
        else:
            write_agibot(base, seed=2, episodes={327: [648642, 648643]}, num_steps=steps, size=32)
            src = str(base)
        src_uri = upload_tree(src, f"{s3_root}/src{steps}")
        before = len(s3_server.requests())
        r = _ingest(fmt, src_uri, f"{s3_root}/store{steps}")
        assert r.count_quarantined == 0 and r.count_out == 2
        counts.append(len(s3_server.requests()) - before)
    assert counts[0] == counts[1], counts


def test_content_faults_on_s3_stay_bad_input(tmp_path, s3_root):
    """Over S3 as on a local disk, a bad file is BadInput naming its URI (quarantined), never a StorageError."""
    ego = tmp_path / "ego"
    write_egocentric_dataset(
        str(ego), "video_manifest", num_videos=2, clips_per_video=1, seed=4, size=(32, 48), seconds=2.5
    )
    damage_file(str(ego / "videos" / "vid_001.mp4"), "zero")
    with open(ego / "manifest.csv", "a") as f:
        f.write("../outside.mp4,0.0,1.0,escapes the root\n")
    src = upload_tree(ego, f"{s3_root}/ego")
    reader = reader_for(load_registry().get("demo_ego"))
    items = [e for u in reader.list_units(src) for e in reader.read_unit(u)]
    bad = {e.episode: e for e in items if isinstance(e, BadInput)}
    assert {k: b.reason for k, b in bad.items()} == {
        "videos/vid_001.mp4#0": "zero_byte",
        "../outside.mp4#0": "path_escape",
    }
    assert f"{src}/videos/vid_001.mp4" in bad["videos/vid_001.mp4#0"].message
    assert [e.videos["ego"].uri for e in items if not isinstance(e, BadInput)] == [f"{src}/videos/vid_000.mp4"]

    rlds = write_rlds("demo_rlds", tmp_path / "rlds", num_episodes=2, steps_per_episode=4, seed=5, episodes_per_shard=1)
    shards = sorted(rlds.glob("*.tfrecord*"))
    shards[0].write_bytes(b"")
    corrupt_tfrecord(shards[1], record_offsets(shards[1])[0][0] + 20)
    src = upload_tree(rlds, f"{s3_root}/rlds")
    reader = reader_for(load_registry().get("demo_rlds"))
    units = reader.list_units(src)
    with pytest.raises(BadInput) as ei:
        list(reader.read_unit(units[0]))
    assert ei.value.reason == "zero_byte" and units[0] in ei.value.message
    [item] = list(reader.read_unit(units[1]))
    assert isinstance(item, BadInput) and item.reason == "corrupt_tfrecord" and units[1] in item.message
