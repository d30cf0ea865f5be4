"""pipeline.paths.resolve_inside: '..', absolute paths and symlinks must not leave the dataset root."""

from __future__ import annotations

import os

import pytest

from pipeline.errors import BadInput
from pipeline.paths import relative_to_root, resolve_inside


@pytest.fixture()
def root(tmp_path):
    r = tmp_path / "data"
    (r / "videos").mkdir(parents=True)
    (r / "videos" / "a.mp4").write_bytes(b"x")
    (tmp_path / "data-other").mkdir()
    (tmp_path / "data-other" / "b.mp4").write_bytes(b"x")
    (tmp_path / "secret.mp4").write_bytes(b"x")
    return r


def _escape(root, rel) -> BadInput:
    with pytest.raises(BadInput) as ei:
        resolve_inside(root, rel)
    assert ei.value.reason == "path_escape"
    return ei.value


def test_paths_inside_resolve_to_absolute_real_paths(root):
    real = os.path.realpath(root)
    assert resolve_inside(root, "videos/a.mp4") == os.path.join(real, "videos", "a.mp4")
    assert resolve_inside(root, "videos/../videos/./a.mp4") == os.path.join(real, "videos", "a.mp4")
    assert resolve_inside(str(root), "not/yet/there.mp4") == os.path.join(real, "not", "yet", "there.mp4")
    assert resolve_inside(root, str(root / "videos" / "a.mp4")) == os.path.join(real, "videos", "a.mp4")


def test_dotdot_and_absolute_paths_outside_are_escapes(root, tmp_path):
    assert "outside the dataset root" in _escape(root, "../secret.mp4").message
    _escape(root, "videos/../../secret.mp4")
    _escape(root, str(tmp_path / "secret.mp4"))
    _escape(root, "../data-other/b.mp4")  # a sibling sharing the root's name prefix is not inside
    _escape(root, "/etc/passwd")


def test_symlinks(root, tmp_path):
    os.symlink(tmp_path / "secret.mp4", root / "videos" / "link.mp4")
    os.symlink(tmp_path / "data-other", root / "linkdir")
    os.symlink(root / "videos" / "a.mp4", root / "inner.mp4")
    err = _escape(root, "videos/link.mp4")
    assert "symlink" in err.message and "videos/link.mp4" in err.message
    _escape(root, "linkdir/b.mp4")
    assert resolve_inside(root, "inner.mp4") == os.path.join(os.path.realpath(root), "videos", "a.mp4")
    alias = tmp_path / "alias"  # the root itself reached through a symlink is fine
    os.symlink(root, alias)
    assert resolve_inside(alias, "videos/a.mp4") == os.path.join(os.path.realpath(root), "videos", "a.mp4")
    assert resolve_inside(alias, str(alias / "videos" / "a.mp4")).endswith("videos/a.mp4")


def test_empty_or_nul_paths_are_rejected(root):
    for bad in ("", "a\x00b.mp4"):
        with pytest.raises(BadInput) as ei:
            resolve_inside(root, bad)
        assert ei.value.reason == "bad_path"


@pytest.mark.parametrize("root", ["s3://bucket/data", "s3://bucket/data/"])
def test_object_store_roots_are_contained_lexically(root):
    assert resolve_inside(root, "videos/a.mp4") == "s3://bucket/data/videos/a.mp4"
    assert resolve_inside(root, "videos/../videos/./a.mp4") == "s3://bucket/data/videos/a.mp4"
    assert resolve_inside(root, "s3://bucket/data/videos/a.mp4") == "s3://bucket/data/videos/a.mp4"
    assert relative_to_root(root, resolve_inside(root, "videos/a.mp4")) == "videos/a.mp4"
    for bad in (
        "../secret.mp4",
        "videos/../../secret.mp4",
        "../data-other/b.mp4",
        "../../other-bucket/x.mp4",
        "/etc/passwd",
        "s3://bucket/data-other/b.mp4",
        "s3://other/data/a.mp4",
        "gs://bucket/data/a.mp4",
    ):
        err = _escape(root, bad)
        assert bad in err.message and err.path == bad and "outside the dataset root" in err.message
    for bad in ("", "a\x00b.mp4"):
        with pytest.raises(BadInput) as ei:
            resolve_inside(root, bad)
        assert ei.value.reason == "bad_path"
