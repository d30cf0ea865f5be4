"""Pass 1 on object-store videos: bytes that were read but do not decode are bad data (the episode's
``error``); a video that cannot be fetched is a storage failure and raises (tests/pipeline/stages/
test_quality_stage.py runs a whole stage through an outage)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import storage, video
from pipeline.quality.config import load_config
from pipeline.quality.scan import measure_episode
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
