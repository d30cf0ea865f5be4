"""ROS 2 MCAP reader: alignment onto the control grid checked against an independent computation."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pipeline.errors import BadInput, ConfigError
from pipeline.fixtures import mcap_logs as fx
from pipeline.ingest.mcap_logs import McapReader
from pipeline.ingest.writer import check_episode
from pipeline.registry import load_registry


def _spec(reader=None, cameras=None, hz=None):
    spec = load_registry().get("mcap_robot")
    update = {"reader": dict(reader or {})}
    if cameras is not None:
        update["cameras"] = list(cameras)
    if hz is not None:
        update["control_hz"] = hz
    return spec.model_copy(update=update)


def _grid(stream_times: list[np.ndarray], hz: float) -> list[int]:
    start = max(int(t[0]) for t in stream_times)
    end = min(int(t[-1]) for t in stream_times)
    out, k = [], 0
    while start + round(k * 1e9 / hz) <= end:
        out.append(start + round(k * 1e9 / hz))
        k += 1
    return out


def _previous(times: np.ndarray, t: int) -> int:
    best = 0
    for i, s in enumerate(times.tolist()):
        if s <= t:
            best = i
    return best


def _one(reader, path):
    units = reader.list_units(str(path))
    assert len(units) == 1
    eps = list(reader.read_unit(units[0]))
    assert len(eps) == 1
    return eps[0]


def test_round_trip_header_stamps_two_cameras_and_command(tmp_path):
    truth = fx.write_mcap(tmp_path / "run" / "ep0.mcap", seed=1, command_hz=25.0, wrist_encoding="rgb8")
    cams = {"camera": fx.CAMERA_TOPIC, "wrist": fx.WRIST_TOPIC}
    reader = McapReader(
        _spec(
            {"cameras": cams, "joint_state_topic": fx.JOINT_TOPIC, "action_topic": fx.COMMAND_TOPIC},
            cameras=["camera", "wrist"],
        )
    )
    assert reader.format == "mcap"
    ep = _one(reader, tmp_path)
    assert ep.source_key == "run/ep0.mcap" and ep.language == truth.language and ep.control_hz is None
    s = truth.streams
    used = [s[fx.JOINT_TOPIC], s[fx.COMMAND_TOPIC], s[fx.CAMERA_TOPIC], s[fx.WRIST_TOPIC]]
    grid = _grid([u.stamps_ns for u in used], 10.0)
    assert ep.num_steps == len(grid) > 10
    np.testing.assert_allclose(ep.timestamps, [(g - grid[0]) / 1e9 for g in grid], atol=1e-9)
    j = [_previous(s[fx.JOINT_TOPIC].stamps_ns, g) for g in grid]
    c = [_previous(s[fx.COMMAND_TOPIC].stamps_ns, g) for g in grid]
    np.testing.assert_array_equal(ep.states, s[fx.JOINT_TOPIC].values[j].astype(np.float32))
    np.testing.assert_array_equal(ep.actions, s[fx.COMMAND_TOPIC].values[c].astype(np.float32))  # names were reversed
    cam = [_previous(s[fx.CAMERA_TOPIC].stamps_ns, g) for g in grid]
    wr = [_previous(s[fx.WRIST_TOPIC].stamps_ns, g) for g in grid]
    assert ep.frames["camera"].shape == (len(grid), 64, 64, 3) and ep.frames["camera"].dtype == np.uint8
    assert np.abs(ep.frames["camera"].astype(int) - s[fx.CAMERA_TOPIC].frames[cam]).mean() < 2.0  # JPEG
    np.testing.assert_array_equal(ep.frames["wrist"], s[fx.WRIST_TOPIC].frames[wr])  # raw rgb8
    assert ep.extra["action"] == "command" and ep.extra["joint_names"] == list(fx.JOINTS)
    check_episode(ep)
    json.loads(json.dumps(ep.extra))


def test_log_time_inferred_rate_and_delta_action(tmp_path):
    truth = fx.write_mcap(tmp_path / "a.mcap", seed=2, wrist_hz=None, jitter_ms=3.0)
    reader = McapReader(_spec({"time_source": "log_time", "control_hz": "infer"}))  # auto camera + joint topics
    ep = _one(reader, tmp_path / "a.mcap")
    assert ep.control_hz == 10.0
    s = truth.streams
    grid = _grid([s[fx.JOINT_TOPIC].log_ns, s[fx.CAMERA_TOPIC].log_ns], 10.0)
    j = [_previous(s[fx.JOINT_TOPIC].log_ns, g) for g in grid]
    want = s[fx.JOINT_TOPIC].values[j]
    np.testing.assert_array_equal(ep.states, want.astype(np.float32))
    np.testing.assert_allclose(ep.actions[:-1], np.diff(want, axis=0), atol=1e-6)
    assert (ep.actions[-1] == 0).all() and ep.extra["action"] == "next_state_delta"
    cam = [_previous(s[fx.CAMERA_TOPIC].log_ns, g) for g in grid]
    assert np.abs(ep.frames["camera"].astype(int) - s[fx.CAMERA_TOPIC].frames[cam]).mean() < 2.0


@pytest.mark.parametrize("encoding", ["bgr8", "mono8"])
def test_raw_image_encodings(tmp_path, encoding):
    truth = fx.write_mcap(tmp_path / "b.mcap", duration_s=0.6, wrist_encoding=encoding)
    reader = McapReader(_spec({"cameras": {"camera": fx.WRIST_TOPIC}}, hz=15))
    ep = _one(reader, tmp_path / "b.mcap")
    s = truth.streams
    grid = _grid([s[fx.JOINT_TOPIC].stamps_ns, s[fx.WRIST_TOPIC].stamps_ns], 15.0)
    picked = [_previous(s[fx.WRIST_TOPIC].stamps_ns, g) for g in grid]
    np.testing.assert_array_equal(ep.frames["camera"], s[fx.WRIST_TOPIC].frames[picked])


def test_options_are_validated():
    with pytest.raises(ConfigError) as exc:
        McapReader(_spec({"camera_topic": "/x"}))
    assert "mcap_robot" in str(exc.value) and "reader.camera_topic" in str(exc.value)
    with pytest.raises(ConfigError, match="reader.control_hz"):
        McapReader(_spec({"control_hz": "fast"}))


# --- bad inputs ---------------------------------------------------------------------------------------


def _bad(path, reader_opts=None) -> BadInput:
    reader = McapReader(_spec(reader_opts))
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(reader.list_units(str(path))[0]))
    return exc.value


@pytest.mark.parametrize("how", ["truncate", "garbage", "magic"])
def test_corrupt_mcap(tmp_path, how):
    fx.write_mcap(tmp_path / "c.mcap", duration_s=1.0, wrist_hz=None)
    fx.corrupt_mcap(tmp_path / "c.mcap", how)
    err = _bad(tmp_path / "c.mcap")
    assert err.reason == "corrupt_mcap" and "c.mcap" in err.message


def test_zero_byte(tmp_path):
    (tmp_path / "z.mcap").write_bytes(b"")
    assert _bad(tmp_path / "z.mcap").reason == "zero_byte"


def test_missing_topic(tmp_path):
    fx.write_mcap(tmp_path / "m.mcap", duration_s=1.0, wrist_hz=None, omit_topics=(fx.JOINT_TOPIC,))
    err = _bad(tmp_path / "m.mcap", {"joint_state_topic": fx.JOINT_TOPIC})
    assert err.reason == "missing_key" and fx.JOINT_TOPIC in err.message


def test_ambiguous_cameras_need_configuration(tmp_path):
    fx.write_mcap(tmp_path / "two.mcap", duration_s=1.0)  # two image topics, one registry camera
    err = _bad(tmp_path / "two.mcap")
    assert err.reason == "missing_key" and "reader.cameras" in err.message


def test_non_monotonic_header_stamps(tmp_path):
    fx.write_mcap(tmp_path / "n.mcap", duration_s=1.0, wrist_hz=None, swap_stamps_at=7)
    err = _bad(tmp_path / "n.mcap")
    assert err.reason == "non_monotonic_time" and fx.JOINT_TOPIC in err.message and "message 8" in err.message
    ep = list(McapReader(_spec({"time_source": "log_time"})).read_unit(f"{tmp_path}#n.mcap"))[0]  # log order is fine
    assert ep.num_steps > 5


def test_nan_in_joint_state(tmp_path):
    fx.write_mcap(tmp_path / "nan.mcap", duration_s=1.0, wrist_hz=None, nan_at=4)
    err = _bad(tmp_path / "nan.mcap")
    assert err.reason == "non_finite" and "message 4" in err.message


def test_path_escape_is_refused(tmp_path):
    fx.write_mcap(tmp_path / "ok.mcap", duration_s=0.5, wrist_hz=None)
    reader = McapReader(_spec())
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(f"{tmp_path / 'sub'}#../ok.mcap"))
    assert exc.value.reason == "path_escape"
    assert os.path.isfile(tmp_path / "ok.mcap")
