"""The ingest encode path (issue 14): RGB -> yuv420p outside swscale, the store's x264 settings, MP4 fsyncs
overlapped with the next episode but finished before the marker, and the RLDS metadata parsed once per
process and file version. Reruns stay byte-identical."""

from __future__ import annotations

import hashlib
import os

import av
import numpy as np
import pytest

from pipeline import ingest, storage
from pipeline.engine import WorkUnit, commit_unit
from pipeline.fixtures.rlds import write_rlds
from pipeline.fixtures.video import synthetic_frames
from pipeline.ingest import rlds as rlds_mod
from pipeline.ingest import writer as writer_mod
from pipeline.ingest.job import IngestWork
from pipeline.ingest.rlds import RldsReader
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore, unit_id_for
from pipeline.video import encode_mp4, read_frames
from pipeline.video.encode import STORE_X264_ANALYSIS, rgb_to_i420


@pytest.fixture(scope="module")
def spec():
    return load_registry().get("demo_rlds")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("rlds_enc")
    return write_rlds("demo_rlds", out, 4, [6, 5, 7, 4], image_size=(32, 48), seed=3, episodes_per_shard=2)


def _bt601_reference(frame: np.ndarray) -> np.ndarray:
    """Exact BT.601 limited range in float: Y per pixel, Cb/Cr of each 2x2 block's mean RGB."""
    f = frame.astype(np.float64)
    h, w = f.shape[:2]
    y = 16 + (65.481 * f[..., 0] + 128.553 * f[..., 1] + 24.966 * f[..., 2]) / 255
    m = f.reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
    cb = 128 + (-37.797 * m[..., 0] - 74.203 * m[..., 1] + 112.0 * m[..., 2]) / 255
    cr = 128 + (112.0 * m[..., 0] - 93.786 * m[..., 1] - 18.214 * m[..., 2]) / 255
    return np.concatenate([y.ravel(), cb.ravel(), cr.ravel()]).reshape(h * 3 // 2, w)


@pytest.mark.parametrize("shape", [(2, 2), (6, 10), (32, 48), (94, 126), (128, 128)])
def test_rgb_to_i420_is_bt601_with_block_mean_chroma(shape):
    rng = np.random.default_rng(shape[0])
    frame = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    frame[: shape[0] // 2] = frame[0, 0]  # a flat region too
    out = rgb_to_i420(frame)
    assert out.dtype == np.uint8 and out.shape == (shape[0] * 3 // 2, shape[1])
    # Y: OpenCV's fixed-point coefficients, rounded once; chroma: the 2x2 mean, full-range CbCr and the
    # range table each round once
    err = np.abs(out.astype(np.float64) - _bt601_reference(frame))
    assert err[: shape[0]].max() <= 0.6 and err[shape[0] :].max() <= 1.5
    vf = av.VideoFrame.from_numpy_buffer(out, format="yuv420p")  # what the encoder is handed
    assert np.array_equal(vf.to_ndarray(), out)


def _swscale_encode(frames: np.ndarray, path: str) -> None:
    """The former path: rgb24 frames, converted by swscale inside ``stream.encode``, plain veryfast."""
    with av.open(path, "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=10)
        s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        s.options = {"g": "10", "bf": "0", "crf": "18", "preset": "veryfast", "threads": "1"}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def test_store_encode_is_no_worse_than_the_swscale_path(tmp_path):
    frames, _ = synthetic_frames(30, (64, 96), seed=5, motion="objects")
    new, old = str(tmp_path / "new.mp4"), str(tmp_path / "old.mp4")
    info = encode_mp4(frames, new, fps=10)
    _swscale_encode(frames, old)
    err_new = np.abs(read_frames(new).frames.astype(int) - frames).mean()
    err_old = np.abs(read_frames(old).frames.astype(int) - frames).mean()
    assert info.pix_fmt == "yuv420p" and err_new <= err_old + 0.05, (err_new, err_old)
    with av.open(new) as c:  # the analysis settings reached x264 (it writes them into the stream)
        sei = bytes(next(iter(c.demux(video=0))))
    assert STORE_X264_ANALYSIS == "me=dia:subme=1:partitions=none:weightp=0"
    for opt in (b"me=dia", b"subme=1", b"analyse=0x3:0", b"weightp=0", b"bframes=0", b"threads=1", b"mbtree=1"):
        assert b" " + opt + b" " in sei, opt


def _ingest(spec, source, root: str, unit: str) -> dict:
    work = IngestWork(root, spec.model_dump_json(), "rlds", 18, "veryfast")
    return commit_unit(EpisodeStore(root).ledger(spec.dataset_id), work, WorkUnit(unit_id_for(unit), unit, "t"))


def _videos(root: str, spec, marker: dict) -> list[str]:
    base = EpisodeStore(root).dataset_dir(spec.dataset_id)
    return sorted(os.path.join(base, v["path"]) for v in marker["files"]["videos"])


def _digests(paths) -> list[str]:
    return [hashlib.sha256(storage.read_bytes(p)).hexdigest() for p in paths]


def test_rerun_and_another_root_give_identical_mp4s(spec, source, tmp_path):
    unit = RldsReader(spec).list_units(str(source))[0]
    ra, rb = str(tmp_path / "a"), str(tmp_path / "b")
    va = _videos(ra, spec, _ingest(spec, source, ra, unit))
    first = _digests(va)
    again = _videos(ra, spec, _ingest(spec, source, ra, unit))
    vb = _videos(rb, spec, _ingest(spec, source, rb, unit))
    assert len(va) == 2 and first == _digests(again) == _digests(vb)


def test_mp4s_are_fsynced_before_the_marker(spec, source, tmp_path, monkeypatch):
    unit = RldsReader(spec).list_units(str(source))[1]
    root = str(tmp_path / "root")
    marker = EpisodeStore(root).ledger(spec.dataset_id).marker_uri(unit_id_for(unit))
    synced: list[tuple[str, bool]] = []
    real = writer_mod._fsync

    def record(path: str) -> None:
        real(path)
        synced.append((path, os.path.exists(marker)))

    monkeypatch.setattr(writer_mod, "_fsync", record)
    videos = _videos(root, spec, _ingest(spec, source, root, unit))
    assert sorted(os.path.abspath(p) for p, _ in synced) == videos and not any(seen for _, seen in synced)


def test_a_failed_fsync_fails_the_unit_without_a_marker(spec, source, tmp_path, monkeypatch):
    unit = RldsReader(spec).list_units(str(source))[1]
    root = str(tmp_path / "root")

    def eio(path: str) -> None:
        raise storage.StorageError(path, "write", OSError(5, "Input/output error"))

    monkeypatch.setattr(writer_mod, "_fsync", eio)
    with pytest.raises(storage.StorageError):
        _ingest(spec, source, root, unit)
    assert not EpisodeStore(root).ledger(spec.dataset_id).markers()


def test_rlds_metadata_is_parsed_once_per_version(spec, tmp_path):
    src = write_rlds("demo_rlds", tmp_path / "src", 2, [3], image_size=(16, 16), seed=1)
    ingest.clear_caches()
    for _ in range(3):  # three units' readers (IngestWork builds one per unit)
        reader = RldsReader(spec)
        assert [len(ep.frames["image_0"]) for u in reader.list_units(str(src)) for ep in reader.read_unit(u)]
    assert rlds_mod._load_version_dir.cache_info().misses == 1
    # the dataset rewritten in place with other image sizes: the next reader parses it again
    src = write_rlds("demo_rlds", tmp_path / "src", 2, [3], image_size=(24, 32), seed=1)
    os.utime(src / "features.json", ns=(1, 1))  # a different version even within one clock tick
    reader = RldsReader(spec)
    shapes = {ep.frames["image_0"].shape[1:3] for u in reader.list_units(str(src)) for ep in reader.read_unit(u)}
    assert shapes == {(24, 32)} and rlds_mod._load_version_dir.cache_info().misses == 2
    ingest.clear_caches()
    assert rlds_mod._load_version_dir.cache_info().currsize == 0
