"""Pass 1 on object-store videos: bytes that were read but do not decode are bad data (the episode's
``error``); a video that cannot be fetched is a storage failure and raises (tests/pipeline/stages/
test_quality_stage.py runs a whole stage through an outage)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import storage, video
from pipeline.errors import BadInput
from pipeline.quality.config import load_config
from pipeline.quality.scan import measure_episode
from pipeline.quality.scorer import FrameScorer
from tests.pipeline.quality.helpers import human_pan, texture


def _episode(uri: str, n: int = 20) -> dict:
    return dict(
        dataset_id="d",
        episode_id="e1",
        kind="human",
        num_steps=n,
        fps=15.0,
        control_hz=15.0,
        videos=[dict(camera="ego", uri=uri, start_s=0.0, end_s=None, num_frames=n, encoded=False)],
    )


def test_object_store_video_measured_junk_is_undecodable_unreachable_raises(s3_root, tmp_path, monkeypatch):
    analysis = load_config().resolve("d", "human").analysis
    local = str(tmp_path / "clip.mp4")
    video.encode_mp4(human_pan(texture(1, 160, 320, octaves=True), 20), local, fps=15.0)
    good, junk = storage.join(s3_root, "v/clip.mp4"), storage.join(s3_root, "v/junk.mp4")
    storage.upload(local, good)
    storage.write_bytes(junk, b"\x00\x00\x00\x18ftypmp42" + b"junk" * 200)

    rec = measure_episode(_episode(good), analysis)
    assert rec["error"] is None and rec["num_frames"] == 20 and (rec["width"], rec["height"]) == (160, 120)
    assert np.isfinite(rec["blur"]).any()
    rec = measure_episode(_episode(junk), analysis)
    assert rec["num_frames"] == 0 and rec["error"].startswith("undecodable_video: ") and junk in rec["error"]
    rec = measure_episode(_episode(storage.join(s3_root, "v/gone.mp4")), analysis)
    assert rec["error"].startswith("missing_file: ")  # the store lacks it: a fact about the data

    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "1")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing listens there: the store is down
    with pytest.raises(storage.StorageError, match="clip.mp4"):
        measure_episode(_episode(good), analysis)


class _FakeStream:
    """``video.iter_frames`` stand-in: ``n`` frames, then ``error`` (if any); records that it was closed."""

    closed = 0

    def __init__(self, frames, error=None):
        self.frames, self.error = frames, error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        _FakeStream.closed += 1

    def __iter__(self):
        yield from enumerate(self.frames)
        if self.error is not None:
            raise self.error


def test_frames_decoded_before_an_error_are_scored_then_the_error_recorded(monkeypatch):
    analysis = load_config().resolve("d", "human").analysis
    frames = human_pan(texture(2, 200, 400, octaves=True), 21, h=120, w=160)  # a full batch and a part
    err = BadInput("undecodable_video", "clip.mp4: decoding failed after 21 clip frames", "clip.mp4")
    monkeypatch.setattr(video, "iter_frames", lambda *a, **k: _FakeStream(frames, err))
    rec = measure_episode(_episode("clip.mp4", n=40), analysis)
    assert rec["error"].startswith("undecodable_video: ") and rec["num_frames"] == 21
    scorer = FrameScorer(40, 15.0, analysis)  # the same frames scored in one thread, for an episode of 40
    for f in frames:
        scorer.add(f)
    want = scorer.finish()
    for k, v in want.frames.items():
        np.testing.assert_array_equal(rec[k], v)
    assert rec["hashes"] == want.hashes and rec["hash_pos"] == want.hash_positions


def test_a_scoring_failure_is_recorded_once_and_closes_the_stream(monkeypatch):
    analysis = load_config().resolve("d", "human").analysis
    frames = np.zeros((500, 120, 160, 3), np.uint8)  # far more than the decoder may run ahead
    monkeypatch.setattr(video, "iter_frames", lambda *a, **k: _FakeStream(frames))
    calls = []

    def add(self, f):
        calls.append(1)
        if len(calls) == 20:
            raise RuntimeError("metric bug")

    monkeypatch.setattr(FrameScorer, "add", add)
    closed = _FakeStream.closed
    rec = measure_episode(_episode("clip.mp4", n=500), analysis)
    assert rec["error"].startswith("unexpected: RuntimeError: metric bug") and len(calls) == 20
    assert _FakeStream.closed == closed + 1
