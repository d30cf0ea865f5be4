"""AgiBot World raw reader: round trips against the fixture's truth, and one test per bad input."""

from __future__ import annotations

import json
import os
import pickle

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import video
from pipeline.errors import BadInput, ConfigError
from pipeline.fixtures import agibot as fx
from pipeline.ingest.agibot import AgibotReader, quat_xyzw_to_euler, timestamps_to_seconds
from pipeline.ingest.writer import check_episode
from pipeline.registry import load_registry


def _spec(reader=None, cameras=None):
    spec = load_registry().get("agibot_world_beta")
    update = {"reader": {**spec.reader, **(reader or {})}}
    if cameras is not None:
        update["cameras"] = list(cameras)
    return spec.model_copy(update=update)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("agibot")
    return root, fx.write_agibot(root, seed=3)


def _read_one(reader, unit):
    out = list(reader.read_unit(unit))
    assert len(out) == 1
    return out[0]


def test_round_trip(dataset):
    root, truth = dataset
    reader = AgibotReader(_spec())
    assert reader.format == "agibot"
    units = reader.list_units(str(root))
    assert [u.split("#")[1] for u in units] == ["327/648642", "327/648643", "352/700001"]
    for unit in units:
        ep = _read_one(reader, unit)
        t = truth[ep.source_key]
        assert ep.dataset_id == "agibot_world_beta" and ep.num_steps == t.num_steps
        np.testing.assert_array_equal(ep.states, t.state)
        np.testing.assert_array_equal(ep.actions, t.action)
        assert ep.states.shape == (t.num_steps, 20) and ep.actions.shape == (t.num_steps, 22)
        assert ep.states.dtype == np.float32
        np.testing.assert_allclose(ep.timestamps, t.timestamps_s, atol=1e-9)
        assert ep.language == t.language
        assert ep.extra["init_scene_text"] == t.init_scene_text
        assert ep.extra["segments"] == t.segments
        assert ep.extra["action_filled"] == {"action/effector/position": t.num_steps - len(range(0, t.num_steps, 3))}
        assert set(ep.videos) == set(fx.CAMERAS) and not ep.frames
        for cam, ref in ep.videos.items():
            assert ref.uri == os.path.realpath(fx.video_path(root, ep.source_key, cam))
            assert ref.start_s == 0.0 and ref.end_s is None
        check_episode(ep)  # what the store writer enforces
        json.loads(json.dumps(ep.extra))  # extra is plain JSON


def test_reader_pickles(dataset):
    root, truth = dataset
    reader = AgibotReader(_spec())
    units = reader.list_units(str(root))  # fills the task_info cache
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(_read_one(clone, units[0]).states, truth["327/648642"].state)


def test_fill_from_state_at_non_indexed_frames(dataset):
    root, truth = dataset
    ep = _read_one(AgibotReader(_spec()), f"{root}#327/648642")
    raw = truth["327/648642"].raw
    commanded = set(raw["action/effector/index"].tolist())
    for i in range(ep.num_steps):  # action column 9 = left gripper (canonical 1 = open)
        if i in commanded:
            src = raw["action/effector/position"][sorted(commanded).index(i), 0]
        else:
            src = raw["state/effector/position"][i, 0]
        assert ep.actions[i, 9] == np.float32(1.0 - src)


def test_empty_end_index_falls_back_to_joint_index(tmp_path):
    truth = fx.write_agibot(tmp_path, episodes={327: [9]}, cameras=("head_color",), num_steps=10)
    raw = truth["327/9"].raw
    idx = np.arange(0, 10, 2)
    with h5py.File(fx.h5_path(tmp_path, "327/9"), "a") as f:  # end commands only at even frames, its index lost
        del f["action/end/position"], f["action/joint/index"]
        f["action/end/position"] = raw["action/end/position"][idx]
        f["action/joint/index"] = idx
    reader = AgibotReader(_spec({"action": ["action/end/position"]}, cameras=["head_color"]))
    ep = _read_one(reader, f"{tmp_path}#327/9")
    want = raw["state/end/position"].copy()
    want[idx] = raw["action/end/position"][idx]
    np.testing.assert_array_equal(ep.actions, want.reshape(10, 6))
    assert ep.extra["action_filled"] == {"action/end/position": 5}


def test_video_frames_decode_to_fixture(dataset):
    root, truth = dataset
    ep = _read_one(AgibotReader(_spec()), f"{root}#352/700001")
    dec = video.read_frames(ep.videos["head_color"].uri)
    want = truth["352/700001"].frames["head_color"]
    assert dec.frames.shape == want.shape
    assert np.abs(dec.frames.astype(int) - want).mean() < 3.0


def test_misspelled_label_info_and_quaternion_layout(tmp_path):
    truth = fx.write_agibot(tmp_path, episodes={410: [1]}, cameras=("head_color",), misspell_label=True)
    t = truth["410/1"]
    reader = AgibotReader(
        _spec(
            {
                "state": [
                    "state/end/position",
                    {"key": "state/end/orientation", "kind": "quat_xyzw"},
                    "state/joint/position[7:14]",
                ],
                "action": ["action/joint/position"],
            },
            cameras=["head_color"],
        )
    )
    ep = _read_one(reader, reader.list_units(str(tmp_path))[0])
    assert ep.extra["segments"] == t.segments and ep.language == t.language
    q = t.raw["state/end/orientation"].astype(np.float64)
    euler = Rotation.from_quat(q.reshape(-1, 4)).as_euler("xyz").reshape(len(q), 6)
    want = np.concatenate(
        [t.raw["state/end/position"].reshape(len(q), 6), euler, t.raw["state/joint/position"][:, 7:]], 1
    )
    np.testing.assert_allclose(ep.states, want, atol=1e-5)
    np.testing.assert_array_equal(ep.actions, t.raw["action/joint/position"])
    yaw_06 = np.array([0.0, 0.0, np.sin(0.3), np.cos(0.3)])  # 0.6 rad about z
    np.testing.assert_allclose(quat_xyzw_to_euler(yaw_06), [0, 0, 0.6], atol=1e-12)


def test_timestamp_units():
    ns = np.array([0, 33_333_333, 66_666_667], np.int64) + 1_700_000_000_000_000_000
    np.testing.assert_allclose(timestamps_to_seconds(ns), [0, 1 / 30, 2 / 30], atol=1e-9)
    np.testing.assert_allclose(timestamps_to_seconds(np.array([10.0, 43.3, 76.7])), [0, 0.0333, 0.0667], atol=1e-9)
    np.testing.assert_allclose(timestamps_to_seconds(np.array([5.0, 5.2, 5.4])), [0, 0.2, 0.4], atol=1e-9)
    np.testing.assert_allclose(timestamps_to_seconds(np.array([0, 33_333, 66_667])), [0, 0.033333, 0.066667], atol=1e-9)
    np.testing.assert_allclose(timestamps_to_seconds(np.array([7, 8, 9]), "s"), [0, 1, 2])


def test_options_are_validated():
    with pytest.raises(ConfigError) as exc:
        AgibotReader(_spec({"state_keys": ["x"]}))
    assert "agibot_world_beta" in str(exc.value) and "reader.state_keys" in str(exc.value)
    with pytest.raises(ConfigError, match=r"reader\.state.*path\[start:stop\]"):
        AgibotReader(_spec({"state": ["state/joint/position[0:x]"]}))


# --- bad inputs ---------------------------------------------------------------------------------------

KEY = "327/5"


def _bad(tmp_path, edit, reader_opts=None):
    fx.write_agibot(tmp_path, episodes={327: [5]}, cameras=("head_color",), num_steps=12)
    edit(tmp_path)
    reader = AgibotReader(_spec(reader_opts, cameras=["head_color"]))
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(f"{tmp_path}#{KEY}"))
    assert exc.value.episode == KEY
    return exc.value


def test_missing_h5(tmp_path):
    err = _bad(tmp_path, lambda r: os.remove(fx.h5_path(r, KEY)))
    assert err.reason == "missing_file" and "proprio_stats.h5" in err.message


def test_missing_video(tmp_path):
    err = _bad(tmp_path, lambda r: os.remove(fx.video_path(r, KEY, "head_color")))
    assert err.reason == "missing_file" and "head_color" in err.message


def test_missing_hdf5_key(tmp_path):
    err = _bad(tmp_path, lambda r: fx.drop_h5_key(r, KEY, "state/waist/position"))
    assert err.reason == "missing_key" and "state/waist/position" in err.message


def test_video_length_mismatch(tmp_path):
    err = _bad(tmp_path, lambda r: fx.shorten_video(r, KEY, "head_color", drop=2))
    assert err.reason == "length_mismatch" and "10 frames" in err.message


def test_state_length_mismatch(tmp_path):
    err = _bad(tmp_path, lambda r: fx.shorten_h5_key(r, KEY, "state/head/position"))
    assert err.reason == "length_mismatch" and "state/head/position" in err.message


def test_short_action_rejected_when_fill_is_off(tmp_path):
    err = _bad(tmp_path, lambda r: None, {"action_fill": "error"})
    assert err.reason == "length_mismatch" and "action/effector/position" in err.message


def test_non_finite(tmp_path):
    err = _bad(tmp_path, lambda r: fx.set_h5_value(r, KEY, "state/joint/position", (4, 3), np.inf))
    assert err.reason == "non_finite" and "state/joint/position" in err.message and "frame 4" in err.message


def test_non_monotonic_timestamps(tmp_path):
    err = _bad(tmp_path, lambda r: fx.make_timestamps_non_monotonic(r, KEY, at=5))
    assert err.reason == "non_monotonic_time" and "frame 6" in err.message
