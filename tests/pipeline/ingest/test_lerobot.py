"""LeRobot v3.0 / v2.1 reader: round trips (incl. clips inside concatenated v3 mp4s) and bad inputs."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from pipeline import video
from pipeline.errors import BadInput, ConfigError
from pipeline.fixtures import lerobot as fx
from pipeline.ingest.lerobot import LerobotReader
from pipeline.ingest.writer import check_episode
from pipeline.registry import load_registry


def _spec(reader=None, cameras=None):
    spec = load_registry().get("lerobot_dataset")
    update = {"reader": {**spec.reader, **(reader or {})}}
    if cameras is not None:
        update["cameras"] = list(cameras)
    return spec.model_copy(update=update)


@pytest.fixture(scope="module", params=["v3.0", "v2.1"])
def dataset(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param.replace(".", ""))
    write = fx.write_lerobot_v3 if request.param == "v3.0" else fx.write_lerobot_v21
    return root, write(root, seed=4), request.param


def test_round_trip(dataset):
    root, truth, version = dataset
    reader = LerobotReader(_spec())
    assert reader.format == "lerobot"
    units = reader.list_units(str(root))
    assert len(units) == len(truth) == 3
    for unit, t in zip(units, truth):
        (ep,) = list(reader.read_unit(unit))
        assert ep.source_key == f"episode_{t.episode_index:06d}" and ep.num_steps == t.length
        np.testing.assert_array_equal(ep.states, t.state)
        np.testing.assert_array_equal(ep.actions, t.action)
        np.testing.assert_allclose(ep.timestamps, t.timestamps, atol=1e-9)
        assert ep.language == t.language and ep.control_hz == 10.0 and ep.split == "train"
        assert ep.extra["codebase_version"] == version and ep.extra["state_names"][0] == "m0"
        assert set(ep.videos) == {"top", "wrist"} and not ep.frames
        for cam, (rel, start, end) in t.video_span.items():
            ref = ep.videos[cam]
            assert ref.uri == os.path.realpath(root / rel)
            assert ref.start_s == pytest.approx(start)
            assert (ref.end_s is None) if version == "v2.1" else ref.end_s == pytest.approx(end)
        check_episode(ep)
        json.loads(json.dumps(ep.extra))


@pytest.mark.parametrize("dataset", ["v3.0"], indirect=True)
def test_v3_clips_decode_to_their_episode(dataset):
    root, truth, version = dataset
    reader = LerobotReader(_spec())
    t = truth[1]  # second episode of file-000: from_timestamp > 0
    (ep,) = list(reader.read_unit(f"{root}#1"))
    ref = ep.videos["wrist"]
    assert ref.start_s > 0
    dec = video.read_frames(ref.uri, start_s=ref.start_s, end_s=ref.end_s)
    assert dec.frames.shape == t.frames["wrist"].shape
    assert np.abs(dec.frames.astype(int) - t.frames["wrist"]).mean() < 3.0


def test_registry_cameras_select_and_must_exist(dataset):
    root, _, _ = dataset
    (ep,) = list(LerobotReader(_spec(cameras=["wrist"])).read_unit(f"{root}#0"))
    assert list(ep.videos) == ["wrist"]
    with pytest.raises(BadInput) as exc:
        list(LerobotReader(_spec(cameras=["front"])).read_unit(f"{root}#0"))
    assert exc.value.reason == "missing_key" and "front" in exc.value.message and exc.value.episode == "episode_000000"


def test_image_features_become_frames(tmp_path):
    truth = fx.write_lerobot_v21(tmp_path, lengths=(5,), cameras=("top",), image_cameras=("wrist",))
    (ep,) = list(LerobotReader(_spec()).read_unit(f"{tmp_path}#0"))
    assert list(ep.videos) == ["top"] and list(ep.frames) == ["wrist"]
    np.testing.assert_array_equal(ep.frames["wrist"], truth[0].frames["wrist"])  # PNG is lossless


def test_reader_pickles(dataset):
    root, truth, _ = dataset
    reader = LerobotReader(_spec())
    reader.list_units(str(root))  # fills the metadata cache
    clone = pickle.loads(pickle.dumps(reader))
    (ep,) = list(clone.read_unit(f"{root}#2"))
    np.testing.assert_array_equal(ep.actions, truth[2].action)


def test_options_are_validated():
    with pytest.raises(ConfigError) as exc:
        LerobotReader(_spec({"state": "observation.state"}))
    assert "lerobot_dataset" in str(exc.value) and "reader.state" in str(exc.value)


# --- bad inputs ---------------------------------------------------------------------------------------


def _bad(root, episode: int) -> BadInput:
    with pytest.raises(BadInput) as exc:
        list(LerobotReader(_spec()).read_unit(f"{root}#{episode}"))
    assert exc.value.episode == f"episode_{episode:06d}"
    return exc.value


SMALL = dict(lengths=(6, 7), cameras=("top",))


def test_v21_video_shorter_than_data(tmp_path):
    fx.write_lerobot_v21(tmp_path, **SMALL)
    fx.shorten_video_v21(tmp_path, 1, "top", drop=2)
    err = _bad(tmp_path, 1)
    assert err.reason == "length_mismatch" and "5 frames" in err.message


def test_v3_clip_length_mismatch(tmp_path):
    fx.write_lerobot_v3(tmp_path, lengths=(6, 7, 5), cameras=("top",))
    fx.stretch_episode_v3(tmp_path, 0, "top", extra_s=0.3)  # 9 frames of clip for 6 rows
    err = _bad(tmp_path, 0)
    assert err.reason == "length_mismatch" and "clip has 9 frames" in err.message


def test_v3_clip_outside_file(tmp_path):
    fx.write_lerobot_v3(tmp_path, lengths=(6, 7, 5), cameras=("top",))
    fx.stretch_episode_v3(tmp_path, 1, "top", extra_s=1.0)
    assert _bad(tmp_path, 1).reason == "length_mismatch"


def test_missing_state_column(tmp_path):
    fx.write_lerobot_v3(tmp_path, **SMALL)
    fx.edit_data(tmp_path, 0, "observation.state", drop=True)
    err = _bad(tmp_path, 0)
    assert err.reason == "missing_key" and "observation.state" in err.message


def test_nan_in_action(tmp_path):
    fx.write_lerobot_v21(tmp_path, **SMALL)
    fx.edit_data(tmp_path, 1, "action", frame=3, value=np.nan)
    err = _bad(tmp_path, 1)
    assert err.reason == "non_finite" and "'action'" in err.message and "frame 3" in err.message


def test_non_monotonic_timestamp(tmp_path):
    fx.write_lerobot_v3(tmp_path, **SMALL)
    fx.edit_data(tmp_path, 1, "timestamp", frame=4, value=0.05)
    err = _bad(tmp_path, 1)
    assert err.reason == "non_monotonic_time" and "frame 4" in err.message


def test_missing_video(tmp_path):
    fx.write_lerobot_v21(tmp_path, **SMALL)
    os.remove(tmp_path / fx.VIDEO_PATH_V2.format(episode_chunk=0, video_key="observation.images.top", episode_index=0))
    assert _bad(tmp_path, 0).reason == "missing_file"


def test_data_path_escape_and_unknown_version(tmp_path):
    fx.write_lerobot_v21(tmp_path, **SMALL)
    info_path = tmp_path / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "data_path": "../../{episode_index}.parquet"}))
    assert _bad(tmp_path, 0).reason == "path_escape"
    info_path.write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(BadInput) as exc:
        LerobotReader(_spec()).list_units(str(tmp_path))
    assert exc.value.reason == "unsupported_version"
