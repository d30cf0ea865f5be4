"""Implausible inputs: real files whose metadata lies are quarantined with a reason naming the file.

Each case writes a real file (a video whose container header contradicts its frames, an HDF5 or Parquet
timeline that jumps, a LeRobot info.json whose fps the data does not have, an MCAP stream that stalls)
and ingests it in this process (reader -> store writer -> quarantine table), beside a clean control that
must be stored: the checks catch the lie and nothing else.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.engine import RunContext
from pipeline.errors import ConfigError
from pipeline.fixtures import agibot as agx
from pipeline.fixtures import lerobot as lrx
from pipeline.fixtures import mcap_logs as mcx
from pipeline.fixtures.video import patch_avi_frame_count, patch_mp4_duration, write_timed_video
from pipeline.ingest.job import run_ingest
from pipeline.registry import DatasetSpec, load_registry
from pipeline.store import EpisodeStore


class _Here(RunContext):
    """Units run in this process (no Ray): these tests are about what a unit writes."""

    def tasks(self, num_cpus=1.0, *, local_source=None, max_in_flight=None, in_process=False):
        return super().tasks(num_cpus, local_source=local_source, max_in_flight=max_in_flight, in_process=True)


def _ingest(spec: DatasetSpec, source, root) -> tuple[dict[str, dict], dict[str, dict]]:
    """(stored episode rows by source key, quarantine rows by episode key)."""
    r = run_ingest(spec, str(source), str(root), _Here(workdir=str(root), quiet=True))
    assert r.count_in == r.count_out + r.count_quarantined
    store = EpisodeStore(str(root))
    eps = {e["source_key"]: e for e in store.episodes(spec.dataset_id).to_pylist()}
    return eps, {q["episode"]: q for q in store.quarantine(spec.dataset_id).to_pylist()}


# --- human video: container headers that lie --------------------------------------------------------

EGO = DatasetSpec(
    dataset_id="t_ego",
    index=9801,
    kind="human",
    source_format="video_manifest",
    control_hz=30,
    embodiment="human",
    cameras=["ego"],
)


def _manifest(root: Path, rows: list[dict]) -> Path:
    """A generic manifest (path, id, start, end, caption, fps) over ``root``'s videos; returns the root."""
    with open(root / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["path", "id", "start", "end", "caption", "fps"])
        w.writeheader()
        blank = {"id": "", "start": 0.0, "end": "", "caption": "the person moves the cup", "fps": ""}
        w.writerows({**blank, **r} for r in rows)
    return root


def _grid(n: int, fps: float) -> np.ndarray:
    return np.arange(n) / fps


@pytest.fixture()
def ego(tmp_path):
    root = tmp_path / "src"
    write_timed_video(str(root / "videos/clean.mp4"), _grid(30, 10), declared_fps=10)  # the control
    return root


def test_header_rates_outside_the_plausible_range(ego, tmp_path):
    write_timed_video(str(ego / "videos/fast.mp4"), _grid(30, 1000), declared_fps=1000)  # timestamps agree: 1000 fps
    # Matroska keeps its rate apart from the timestamps: the header says 1000 fps, the frames are 0.1 s apart
    write_timed_video(str(ego / "videos/liar.mkv"), _grid(30, 10), declared_fps=1000, container="matroska")
    rows = [{"path": "videos/clean.mp4"}, {"path": "videos/fast.mp4"}, {"path": "videos/liar.mkv"}]
    eps, bad = _ingest(EGO, _manifest(ego, rows), tmp_path / "store")
    assert list(eps) == ["videos/clean.mp4#0"] and eps["videos/clean.mp4#0"]["control_hz"] == 10.0
    for name in ("fast.mp4", "liar.mkv"):
        q = bad[f"videos/{name}#0"]
        assert q["reason"] == "implausible_rate", q
        assert str(ego / "videos" / name) in q["message"] and "header's frame rate is 1000 Hz" in q["message"]


def test_header_rate_that_the_frame_times_contradict(ego, tmp_path):
    write_timed_video(str(ego / "videos/liar.mkv"), _grid(30, 10), declared_fps=60, container="matroska")
    eps, bad = _ingest(EGO, _manifest(ego, [{"path": "videos/clean.mp4"}, {"path": "videos/liar.mkv"}]), tmp_path / "s")
    assert list(eps) == ["videos/clean.mp4#0"]
    q = bad["videos/liar.mkv#0"]
    assert q["reason"] == "rate_mismatch" and str(ego / "videos/liar.mkv") in q["message"]
    assert "timestamps advance at 10 Hz" in q["message"] and "header's frame rate is 60 Hz" in q["message"]


def test_header_duration_and_frame_count_that_lie(ego, tmp_path):
    shutil.copy(ego / "videos/clean.mp4", ego / "videos/short_header.mp4")
    patch_mp4_duration(str(ego / "videos/short_header.mp4"), 0.2)  # mdhd: 0.6 s, the 30 frames span 3 s
    write_timed_video(str(ego / "videos/count.avi"), _grid(30, 10), declared_fps=10, container="avi")
    patch_avi_frame_count(str(ego / "videos/count.avi"), 300)
    rows = [{"path": "videos/clean.mp4"}, {"path": "videos/short_header.mp4"}, {"path": "videos/count.avi"}]
    eps, bad = _ingest(EGO, _manifest(ego, rows), tmp_path / "s")
    assert list(eps) == ["videos/clean.mp4#0"]
    q = bad["videos/short_header.mp4#0"]
    assert q["reason"] == "duration_mismatch" and "declares 0.600 s, but its 30 frames span 3.000 s" in q["message"]
    q = bad["videos/count.avi#0"]
    assert q["reason"] == "frame_count_mismatch" and "declares 300 frames, the file holds 30" in q["message"]
    assert str(ego / "videos/count.avi") in q["message"]


def test_time_jump_inside_a_clip(ego, tmp_path):
    # 15 frames, then nothing for 3.6 s, then 15 more (a camera that paused); Matroska declares 10 fps
    jump = np.r_[_grid(15, 10), 5.0 + _grid(15, 10)]
    write_timed_video(str(ego / "videos/paused.mkv"), jump, declared_fps=10, container="matroska")
    rows = [
        {"path": "videos/paused.mkv", "id": "across", "start": 1.0, "end": 5.5},
        {"path": "videos/paused.mkv", "id": "before", "start": 0.0, "end": 1.4},
    ]
    eps, bad = _ingest(EGO, _manifest(ego, rows), tmp_path / "s")
    assert list(eps) == ["videos/paused.mkv#before"] and eps["videos/paused.mkv#before"]["num_steps"] == 14
    q = bad["videos/paused.mkv#across"]
    assert q["reason"] == "time_gap" and str(ego / "videos/paused.mkv") in q["message"]
    assert "jump by 3.600 s" in q["message"] and "36 times the usual step of 100.0 ms" in q["message"]


def test_manifest_fps_that_the_video_contradicts(ego, tmp_path):
    rows = [{"path": "videos/clean.mp4", "end": 1.5, "fps": 10}, {"path": "videos/clean.mp4", "start": 1.5, "fps": 30}]
    eps, bad = _ingest(EGO, _manifest(ego, rows), tmp_path / "s")
    assert (
        list(eps) == ["videos/clean.mp4#0"]
        and json.loads(eps["videos/clean.mp4#0"]["extra_json"])["manifest_fps"] == 10
    )
    q = bad["videos/clean.mp4#1"]
    assert q["reason"] == "rate_mismatch" and "the manifest's fps is 30 Hz" in q["message"]
    assert "frames are timestamped at 10 Hz" in q["message"] and str(ego / "videos/clean.mp4") in q["message"]


# --- AgiBot World: HDF5 timelines and camera files --------------------------------------------------

AGIBOT = load_registry().get("agibot_world_beta").model_copy(update={"cameras": ["head_color"]})


def _hz(message: str, what: str) -> float:
    """The rate a message reports after ``what`` ("timestamps advance at 9.998 Hz" -> 9.998)."""
    return float(re.search(re.escape(what) + r" ([\d.]+) Hz", message)[1])


def test_agibot_timelines_and_cameras_that_lie(tmp_path):
    root = tmp_path / "agibot"
    truth = agx.write_agibot(root, seed=3, episodes={327: [1, 2, 3, 4, 5, 6]}, num_steps=20, cameras=("head_color",))
    clean, slow, paused, fast_cam, slow_cam, jumpy_cam = sorted(truth)
    agx.retime(root, slow, scale=3.0)  # stamped ~0.1 s apart: 10 Hz, where the registry says 30
    agx.retime(root, paused, jump_at=8, jump_s=2.0)

    def camera(key: str) -> Path:
        return agx.video_path(root, key, "head_color")

    n = {k: truth[k].num_steps for k in truth}
    agx.write_mp4(agx.synthetic_frames(n[fast_cam], key=1), camera(fast_cam), 1000)  # 1000 fps, as many frames
    agx.write_mp4(agx.synthetic_frames(n[slow_cam], key=1), camera(slow_cam), 10)
    times = np.r_[_grid(10, 30), 1.0 + _grid(n[jumpy_cam] - 10, 30)]  # as many frames, a 0.7 s hole between
    write_timed_video(str(camera(jumpy_cam)), times, declared_fps=30, size=(64, 64))

    eps, bad = _ingest(AGIBOT, root, tmp_path / "s")
    assert list(eps) == [clean] and eps[clean]["control_hz"] == 30.0
    q = bad[slow]
    assert q["reason"] == "rate_mismatch" and str(agx.h5_path(root, slow)) in q["message"]
    assert _hz(q["message"], "timestamps advance at") == pytest.approx(10.0, rel=0.02)
    assert "but the registry's control_hz of 'agibot_world_beta' is 30 Hz" in q["message"]
    q = bad[paused]
    assert q["reason"] == "time_gap" and str(agx.h5_path(root, paused)) in q["message"]
    gap = float(re.search(r"jump by ([\d.]+) s after", q["message"])[1])
    assert gap == pytest.approx(2.0 + 1 / 30, abs=0.005)  # 2 s more than one step (+- the fixture's jitter)
    q = bad[fast_cam]
    assert q["reason"] == "implausible_rate" and str(camera(fast_cam)) in q["message"]
    assert "the header's frame rate is 1000 Hz" in q["message"]
    q = bad[slow_cam]
    assert q["reason"] == "rate_mismatch" and "its videos' frame rate is 10 Hz, but the registry's" in q["message"]
    q = bad[jumpy_cam]
    assert q["reason"] == "time_gap" and str(camera(jumpy_cam)) in q["message"]
    assert "frame timestamps jump by 0.700 s after 0.300 s" in q["message"]


# --- LeRobot: info.json fps, the timestamp column, the videos ---------------------------------------

LEROBOT = load_registry().get("lerobot_dataset")


@pytest.mark.parametrize("fps, reason", [(30, "rate_mismatch"), (1000, "implausible_rate")])
def test_lerobot_info_fps_the_data_does_not_have(tmp_path, fps, reason):
    root = tmp_path / "lr"
    lrx.write_lerobot_v3(root, seed=2, lengths=(12, 15), cameras=("top",), fps=10)
    lrx.set_info(root, fps=fps)
    eps, bad = _ingest(LEROBOT, root, tmp_path / "s")
    assert not eps and sorted(bad) == ["episode_000000", "episode_000001"]
    info = str(root / "meta" / "info.json")
    for q in bad.values():
        assert q["reason"] == reason and f"{info} fps" in q["message"] and "data/chunk-000" in q["message"]
        if reason == "rate_mismatch":
            assert f"timestamps advance at 10 Hz, but {info} fps is 30 Hz" in q["message"]


def test_lerobot_timestamp_column_and_video_that_jump(tmp_path):
    root = tmp_path / "lr"
    lrx.write_lerobot_v21(root, seed=4, lengths=(12, 15, 10), cameras=("top",), fps=10)
    lrx.jump_timestamps(root, 1, from_frame=6, seconds=4.0)
    times = np.r_[_grid(5, 10), 2.0 + _grid(5, 10)]  # episode 2's video: 10 frames, as the data, with a hole
    write_timed_video(str(lrx.video_v21(root, 2, "top")), times, declared_fps=10, size=(64, 64))
    eps, bad = _ingest(LEROBOT, root, tmp_path / "s")
    assert list(eps) == ["episode_000000"] and eps["episode_000000"]["control_hz"] == 10.0
    q = bad["episode_000001"]
    assert q["reason"] == "time_gap" and str(lrx.data_file(root, 1)) in q["message"]
    assert "timestamps jump by 4.100 s after 0.500 s" in q["message"]
    q = bad["episode_000002"]
    assert q["reason"] == "time_gap" and str(lrx.video_v21(root, 2, "top")) in q["message"]


# --- MCAP: streams that stall or run slower than the grid -------------------------------------------


def _mcap_spec(**reader) -> DatasetSpec:
    return load_registry().get("mcap_robot").model_copy(update={"reader": reader})


def test_mcap_streams_that_stall_run_slow_or_imply_a_rate_nobody_controls(tmp_path):
    src = tmp_path / "logs"
    mcx.write_mcap(src / "clean.mcap", seed=1, wrist_hz=None)
    mcx.write_mcap(src / "stall.mcap", seed=2, wrist_hz=None, dropout=(mcx.CAMERA_TOPIC, 0.6, 1.4))
    mcx.write_mcap(src / "slow.mcap", seed=3, wrist_hz=None, camera_hz=5.0)  # the grid runs at 10 Hz
    eps, bad = _ingest(_mcap_spec(), src, tmp_path / "s")
    assert list(eps) == ["clean.mcap"]
    q = bad["stall.mcap"]
    assert q["reason"] == "time_gap" and str(src / "stall.mcap") in q["message"]
    assert f"topic '{mcx.CAMERA_TOPIC}' header stamps jump" in q["message"]
    q = bad["slow.mcap"]
    assert q["reason"] == "rate_mismatch" and "advance at 5" in q["message"]
    assert "the control grid (the registry's control_hz of 'mcap_robot') is 10 Hz" in q["message"]

    fast = tmp_path / "fast"
    mcx.write_mcap(
        fast / "kHz.mcap", seed=4, wrist_hz=None, camera_hz=400.0, joint_hz=500.0, duration_s=0.3, jitter_ms=0.2
    )
    # log times: the fixture's transport latency (1-4 ms) would reorder header stamps 2 ms apart
    eps, bad = _ingest(_mcap_spec(control_hz="infer", time_source="log_time"), fast, tmp_path / "s2")
    q = bad["kHz.mcap"]
    assert not eps and q["reason"] == "implausible_rate" and str(fast / "kHz.mcap") in q["message"]
    assert _hz(q["message"], f"(the rate inferred from '{mcx.CAMERA_TOPIC}') is") == pytest.approx(400, rel=0.05)
    assert "outside the plausible 1-240 Hz" in q["message"]


# --- the registry's own rate ------------------------------------------------------------------------


def test_registry_control_hz_outside_the_plausible_range(tmp_path):
    f = tmp_path / "reg.yaml"
    arm = "dataset_id: my_arm, kind: robot, source_format: rlds, embodiment: a, index: 5100"
    f.write_text(f"datasets:\n  - {{{arm}, control_hz: 500}}\n")
    with pytest.raises(ConfigError, match=r"datasets\[0\] \(my_arm\).*control_hz 500 is outside the plausible 1-240"):
        load_registry([f])
    f.write_text(f"datasets:\n  - {{{arm}, control_hz: 500, timing: {{max_hz: 1000}}}}\n")
    assert load_registry([f]).get("my_arm").timing.max_hz == 1000
