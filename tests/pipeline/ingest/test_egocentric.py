"""Egocentric readers: each format round-trips (clips, captions, exact time ranges) and bad input is named."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from pipeline import video
from pipeline.errors import BadInput, ConfigError
from pipeline.fixtures.video import damage_file, write_egocentric_dataset
from pipeline.ingest import reader_class, reader_for
from pipeline.ingest.egocentric import split_unit
from pipeline.registry import DatasetSpec

FORMATS = ["ego4d", "epic_kitchens", "ssv2", "video_manifest"]


def _spec(fmt: str, **reader) -> DatasetSpec:
    return DatasetSpec(
        dataset_id=f"t_{fmt}",
        index=990,
        kind="human",
        source_format=fmt,
        control_hz=30,
        embodiment="human",
        cameras=["ego"],
        reader=reader,
    )


def _read(fmt: str, root: str, **opts):
    r = reader_for(_spec(fmt, **opts))
    units = r.list_units(root)
    return units, [e for u in units for e in r.read_unit(u)]


def _bad(items) -> list[BadInput]:
    return [e for e in items if isinstance(e, BadInput)]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    base = tmp_path_factory.mktemp("ego")
    out = {
        fmt: write_egocentric_dataset(str(base / fmt), fmt, num_videos=2, clips_per_video=3, seed=7) for fmt in FORMATS
    }
    out["jsonl"] = write_egocentric_dataset(
        str(base / "jsonl"), "video_manifest", 1, 2, seed=8, manifest_format="jsonl"
    )
    return out


@pytest.fixture()
def manifest_ds(datasets, tmp_path):
    """A private copy of the generic-manifest dataset, free to break."""
    root = tmp_path / "ds"
    shutil.copytree(datasets["video_manifest"].root, root)
    return root


@pytest.mark.parametrize("fmt", FORMATS + ["jsonl"])
def test_format_round_trip(datasets, fmt):
    ds = datasets[fmt]
    reader_fmt = "video_manifest" if fmt == "jsonl" else fmt
    assert reader_class(reader_fmt).format == reader_fmt
    units, eps = _read(reader_fmt, ds.root)
    assert len(units) == len(ds.videos) and units == sorted(units)
    assert sorted(split_unit(u)[1] for u in units) == ds.videos
    assert not _bad(eps)
    assert len(eps) == len(ds.clips)
    got = {e.source_key: e for e in eps}
    grid = np.arange(ds.num_frames) / ds.fps
    for c in ds.clips:
        e = got[f"{c.video}#{c.clip_id}"]
        ref = e.videos["ego"]
        assert (ref.start_s, ref.end_s) == (c.start_s, c.end_s)  # exact, as annotated
        assert ref.uri == os.path.join(os.path.realpath(ds.root), c.video)
        assert e.language == c.caption and e.states is None and e.actions is None
        assert e.fps == ds.fps and e.fps != 30  # probed, not the registry's
        a, b = video.clip_range(grid, c.start_s, c.end_s)
        assert len(e.timestamps) == b - a == e.extra["num_frames"] > 0
        np.testing.assert_allclose(e.timestamps, grid[a:b] - grid[a], atol=1e-3)  # WebM: 1 ms time base
        assert e.source_uri == f"{ref.uri}#{c.clip_id}" and e.extra["video"] == c.video
        json.dumps(e.extra)
        for k, v in c.extra.items():
            assert e.extra[k] == v
    e = eps[0]  # frame i of the episode = clip frame i
    out = video.read_frames(e.videos["ego"].uri, start_s=e.videos["ego"].start_s, end_s=e.videos["ego"].end_s)
    assert len(out.frames) == len(e.timestamps)


def test_ego4d_options(datasets, tmp_path):
    ds = datasets["ego4d"]
    _, both = _read("ego4d", ds.root, passes=["narration_pass_1", "narration_pass_2"])
    assert len(both) == len(ds.clips) + 2 and any(e.language == "C looks around" for e in both)
    _, wide = _read("ego4d", ds.root, half_window_s=0.25, min_words=5)
    assert all(len(e.language.split()) >= 5 for e in wide) and len(wide) < len(ds.clips)
    for e in wide:
        t = e.extra["timestamp_sec"]
        assert (e.videos["ego"].start_s, e.videos["ego"].end_s) == (max(0.0, t - 0.25), t + 0.25)
    root = tmp_path / "e4d"
    shutil.copytree(ds.root, root)
    doc = json.loads((root / "annotations" / "narration.json").read_text())
    uid = sorted(doc)[0]
    narr = doc[uid]["narration_pass_1"]["narrations"]
    narr[0].update(clip_start=0.3, clip_end=1.7)  # EgoClip style
    narr[1].update(timestamp_sec=2.9)  # window clamps to the video end
    narr[2].update(timestamp_sec=7.5)  # after the end
    (root / "annotations" / "narration.json").write_text(json.dumps(doc))
    _, eps = _read("ego4d", str(root))
    by = {e.source_key: e for e in eps if not isinstance(e, BadInput)}
    key = f"full_scale/{uid}.mp4#narration_pass_1/"
    assert (
        by[key + narr[0]["annotation_uid"]].videos["ego"].start_s,
        by[key + narr[0]["annotation_uid"]].videos["ego"].end_s,
    ) == (0.3, 1.7)
    assert by[key + narr[1]["annotation_uid"]].videos["ego"].end_s == pytest.approx(3.0)
    [bad] = _bad(eps)
    assert bad.reason == "bad_range" and bad.episode == key + narr[2]["annotation_uid"] and uid in bad.message


def test_reader_options_are_validated():
    with pytest.raises(ConfigError, match="t_ego4d.reader.half_windw"):
        reader_for(_spec("ego4d", half_windw=2))
    with pytest.raises(ConfigError, match="half_window_s"):
        reader_for(_spec("ego4d", half_window_s=-1))


def _rows(root) -> list[str]:
    return (root / "manifest.csv").read_text().splitlines()


def _write_rows(root, lines: list[str]) -> None:
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "kind,reason",
    [
        ("missing", "missing_file"),
        ("zero", "zero_byte"),
        ("truncate", "undecodable_video"),
        ("garbage", "undecodable_video"),
    ],
)
def test_bad_video_fails_each_of_its_clips(manifest_ds, kind, reason):
    target = manifest_ds / "videos" / "vid_000.mp4"
    if kind == "missing":
        target.unlink()
    else:
        damage_file(str(target), kind)
    _, items = _read("video_manifest", str(manifest_ds))
    bad = _bad(items)
    assert len(bad) == 3 and len(items) == 6
    assert {b.reason for b in bad} == {reason}
    assert all("vid_000.mp4" in b.message and b.episode.startswith("videos/vid_000.mp4#") for b in bad)


def test_bad_rows_fail_only_themselves(manifest_ds):
    lines = _rows(manifest_ds)
    lines[1] = "videos/vid_000.mp4,1.0,9.5,runs past the end"  # bad_range
    lines[2] = "videos/vid_000.mp4,3.5,,starts after the end"  # bad_range
    lines[3] = "videos/vid_000.mp4,2.0,1.0,inverted"  # non_monotonic_time
    lines[4] = "videos/vid_001.mp4,1.01,1.05,between two frames"  # bad_range: no frame
    lines[5] = "videos/vid_001.mp4,abc,1.0,not a number"  # bad_value
    _write_rows(manifest_ds, lines)
    _, items = _read("video_manifest", str(manifest_ds))
    reasons = {b.episode: b.reason for b in _bad(items)}
    assert reasons == {
        "videos/vid_000.mp4#0": "bad_range",
        "videos/vid_000.mp4#1": "bad_range",
        "videos/vid_000.mp4#2": "non_monotonic_time",
        "videos/vid_001.mp4#0": "bad_range",
        "videos/vid_001.mp4#1": "bad_value",
    }
    assert len(items) - len(reasons) == 1
    assert all("vid_00" in b.message or "manifest.csv" in b.message for b in _bad(items))


def test_invalid_utf8_fails_the_row_and_names_the_byte_offset(manifest_ds, datasets, tmp_path):
    path = manifest_ds / "manifest.csv"
    data = path.read_bytes()
    cut = data.index(b"the person", data.index(b"\n") + 1)  # first data row's caption
    path.write_bytes(data[:cut] + b"caf\xe9 " + data[cut:])
    _, items = _read("video_manifest", str(manifest_ds))
    [bad] = _bad(items)
    assert bad.reason == "bad_encoding" and str(path) in bad.message
    assert f"byte offset {cut + 3}" in bad.message and bad.episode == "videos/vid_000.mp4#0"
    assert len(items) == 6
    # Ego4D JSON: the same policy, one narration
    root = tmp_path / "e4d"
    shutil.copytree(datasets["ego4d"].root, root)
    nj = root / "annotations" / "narration.json"
    raw = nj.read_bytes()
    at = raw.index(b"#C C") + 2
    nj.write_bytes(raw[:at] + b"\xff\xfe" + raw[at:])
    _, items = _read("ego4d", str(root))
    [bad] = _bad(items)
    assert bad.reason == "bad_encoding" and f"byte offset {at}" in bad.message and "narration.json" in bad.message
    # a UTF-16 manifest fails as a whole
    path.write_bytes("path,start\n".encode("utf-16"))
    with pytest.raises(BadInput) as ei:
        reader_for(_spec("video_manifest")).list_units(str(manifest_ds))
    assert ei.value.reason == "bad_encoding" and str(path) in ei.value.message


def test_path_escapes(manifest_ds, tmp_path):
    outside = tmp_path / "outside.mp4"
    shutil.copy(manifest_ds / "videos" / "vid_000.mp4", outside)
    os.symlink(outside, manifest_ds / "videos" / "link.mp4")
    lines = _rows(manifest_ds)
    lines[1] = "../outside.mp4,0.0,1.0,dotdot"
    lines[2] = "videos/link.mp4,0.0,1.0,symlink out"
    lines[3] = f"{outside},0.0,1.0,absolute outside"
    lines[4] = f"{manifest_ds / 'videos' / 'vid_001.mp4'},0.0,1.0,absolute inside is fine"
    _write_rows(manifest_ds, lines)
    _, items = _read("video_manifest", str(manifest_ds))
    bad = _bad(items)
    assert [b.reason for b in bad] == ["path_escape"] * 3
    assert any("symlink" in b.message and "link.mp4" in b.message for b in bad)
    ok = [e for e in items if not isinstance(e, BadInput) and e.language == "absolute inside is fine"]
    assert ok and ok[0].source_key == "videos/vid_001.mp4#0"
    with pytest.raises(BadInput) as ei:
        reader_for(_spec("video_manifest", manifest="../../etc/passwd")).list_units(str(manifest_ds))
    assert ei.value.reason == "path_escape"


def test_manifest_level_problems_raise_from_list_units(manifest_ds, datasets, tmp_path):
    _write_rows(manifest_ds, ["file,start", "a.mp4,0"])
    with pytest.raises(BadInput) as ei:
        reader_for(_spec("video_manifest")).list_units(str(manifest_ds))
    assert ei.value.reason == "missing_key" and "path" in ei.value.message
    (manifest_ds / "manifest.csv").unlink()
    with pytest.raises(BadInput, match="no manifest.csv"):
        reader_for(_spec("video_manifest")).list_units(str(manifest_ds))
    root = tmp_path / "epic"
    shutil.copytree(datasets["epic_kitchens"].root, root)
    csv_path = root / "EPIC_100_train.csv"
    lines = csv_path.read_text().splitlines()
    cells = lines[1].split(",")
    cells[4], cells[5] = cells[5], cells[4]  # stop before start
    lines[1] = ",".join(cells)
    csv_path.write_text("\n".join(lines) + "\n")
    _, items = _read("epic_kitchens", str(root))
    [bad] = _bad(items)
    assert bad.reason == "non_monotonic_time" and "EPIC_100_train.csv" in bad.message


def test_layout_variants_and_jsonl_rows(datasets, tmp_path):
    root = tmp_path / "epic"
    shutil.copytree(datasets["epic_kitchens"].root, root)
    first = root / datasets["epic_kitchens"].videos[0]
    first.rename(first.with_suffix(".mp4"))  # lower-case extension is found
    _, items = _read("epic_kitchens", str(root))
    assert not _bad(items) and any(e.videos["ego"].uri.endswith("P01_01.mp4") for e in items)
    _, items = _read("ssv2", datasets["ssv2"].root, labels="something-something-v2-labels.json")
    assert all(isinstance(e.extra["label_index"], int) for e in items)
    jl = tmp_path / "jl"
    shutil.copytree(datasets["jsonl"].root, jl)
    path = jl / "manifest.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[0] = lines[0].replace(b"the person", b"the p\xe9rson")
    lines[1] = b'{"path": "videos/vid_000.mp4", "start": 0.1,'
    path.write_bytes(b"\n".join(lines))
    _, items = _read("video_manifest", str(jl))
    bad = sorted(_bad(items), key=lambda b: b.reason)
    assert [b.reason for b in bad] == ["bad_encoding", "bad_value"]
    assert f"byte offset {lines[0].index(bytes([0xE9]))}" in bad[0].message and "line 2" in bad[1].message
