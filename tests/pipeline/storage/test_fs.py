"""The storage layer against a local folder and a real S3 server on loopback."""

from __future__ import annotations

import errno
import os
import subprocess
import threading

import pytest

from pipeline import storage


@pytest.fixture(params=["local", "s3"])
def root(request, tmp_path):
    if request.param == "local":
        return str(tmp_path / "store")
    return request.getfixturevalue("s3_root")


def test_write_read_list_delete(root):
    storage.write_text(storage.join(root, "a", "x.json"), '{"k": 1}')
    storage.write_bytes(storage.join(root, "a", "y.bin"), b"\x00\x01\x02\x03")
    storage.write_bytes(storage.join(root, "a", "sub", "z.bin"), b"zz")
    assert storage.read_text(storage.join(root, "a", "x.json")) == '{"k": 1}'
    assert storage.read_range(storage.join(root, "a", "y.bin"), 1, 2) == b"\x01\x02"
    assert storage.list_files(storage.join(root, "a")) == [
        storage.join(root, "a", "x.json"),
        storage.join(root, "a", "y.bin"),
    ]
    assert storage.list_files(storage.join(root, "a"), recursive=True)[0].endswith("sub/z.bin")
    assert storage.list_dirs(storage.join(root, "a")) == ["sub"]
    assert storage.size(storage.join(root, "a", "y.bin")) == 4
    assert storage.size(storage.join(root, "a", "nope")) is None
    assert storage.list_files(storage.join(root, "absent")) == []
    storage.delete(storage.join(root, "a", "x.json"))
    storage.delete(storage.join(root, "a", "x.json"))  # absent: no error
    assert not storage.exists(storage.join(root, "a", "x.json"))
    storage.delete_tree(storage.join(root, "a"))
    assert storage.list_files(storage.join(root, "a"), recursive=True) == []


def test_failed_write_leaves_nothing_visible(root):
    target = storage.join(root, "b", "part.bin")

    def half(fs, path):
        with fs.open_output_stream(path) as f:
            f.write(b"half")
            raise ValueError("writer died")

    with pytest.raises(ValueError, match="writer died"):
        storage.write_with(target, half)
    assert not storage.exists(target)
    assert storage.list_files(storage.parent(target)) == []


def test_atomic_local_path_publishes_only_complete_files(root):
    target = storage.join(root, "c", "video.mp4")
    with pytest.raises(RuntimeError):
        with storage.atomic_local_path(target) as local:
            open(local, "wb").write(b"partial")
            raise RuntimeError("encoder crashed")
    assert not storage.exists(target)
    with storage.atomic_local_path(target) as local:
        open(local, "wb").write(b"complete")
    assert storage.read_bytes(target) == b"complete"


def test_local_copy_of_remote_file_is_cached_and_bounded(s3_root, tmp_path, monkeypatch):
    monkeypatch.setenv("VILLAX_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("VILLAX_CACHE_BYTES", "2500")
    uris = [storage.join(s3_root, f"v{i}.bin") for i in range(4)]
    for i, u in enumerate(uris):
        storage.write_bytes(u, bytes([i]) * 1000)
    for i, u in enumerate(uris):
        with storage.local_copy(u) as path:
            assert open(path, "rb").read() == bytes([i]) * 1000
            cached = [f for f in os.listdir(tmp_path / "cache") if not f.endswith(".lock")]
            assert sum(os.path.getsize(tmp_path / "cache" / f) for f in cached) <= 2500
    with storage.local_copy(uris[3]) as path:  # still cached: the same file
        assert os.path.dirname(path) == str(tmp_path / "cache")
    monkeypatch.setenv("VILLAX_CACHE_BYTES", "10")  # larger than the budget: private copy, deleted after
    with storage.local_copy(uris[0]) as path:
        assert open(path, "rb").read() == bytes([0]) * 1000
    assert not os.path.exists(path)


def test_missing_key_is_an_answer_missing_bucket_is_a_storage_error(s3_server):
    with pytest.raises(storage.StorageError, match="does not exist"):
        storage.exists("s3://no-such-bucket/key")
    with pytest.raises(FileNotFoundError):
        storage.read_bytes("s3://villax-test/no/such/key")
    with pytest.raises(storage.StorageError, match="bucket 'no-such-bucket' does not exist"):
        storage.read_bytes("s3://no-such-bucket/key")
    with pytest.raises(storage.StorageError, match="no-such-bucket"):
        storage.write_text("s3://no-such-bucket/key.json", "{}")


def test_outage_is_retried_then_fails_loudly(s3_root, monkeypatch):
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "3")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.05")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # nothing listens there
    with pytest.raises(storage.StorageError, match=r"after 3 attempts.*(NETWORK_CONNECTION|connect)"):
        storage.read_text(storage.join(s3_root, "x.json"))


def test_a_short_outage_is_ridden_out(s3_server, s3_root, monkeypatch):
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "8")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.2")
    monkeypatch.setenv("VILLAX_S3_REQUEST_TIMEOUT_S", "1")
    monkeypatch.setenv("VILLAX_S3_CONNECT_TIMEOUT_S", "1")
    uri = storage.join(s3_root, "survives.json")
    storage.write_text(uri, "ok")
    s3_server.pause()
    threading.Timer(2.0, s3_server.resume).start()
    assert storage.read_text(uri) == "ok"


@pytest.mark.parametrize(
    "exc,infra",
    [
        (OSError(errno.ENOSPC, "No space left on device"), True),
        (OSError(errno.EROFS, "Read-only file system"), True),
        (PermissionError(errno.EACCES, "Permission denied"), True),
        (OSError("AWS Error ACCESS_DENIED during GetObject operation"), True),
        (OSError("When reading ...: AWS Error NETWORK_CONNECTION during HeadObject"), True),
        (TimeoutError("timed out"), True),
        (FileNotFoundError(errno.ENOENT, "No such file"), False),
        (OSError("Invalid: Parquet magic bytes not found in footer"), False),
        (ValueError("bad frame"), False),
    ],
)
def test_infrastructure_classification(exc, infra):
    assert storage.is_infrastructure(exc) is infra


@pytest.fixture()
def read_only_dir(tmp_path):
    """A folder nobody can write to: a read-only tmpfs when running as root (root ignores modes), else mode 0500."""
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        ro.chmod(0o500)
        yield ro
        ro.chmod(0o700)
        return
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(ro)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"root without mount rights, cannot make a read-only folder: {r.stderr.strip()}")
    yield ro
    subprocess.run(["umount", str(ro)], check=False)


def test_read_only_root_is_a_storage_error(read_only_dir, monkeypatch):
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "2")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.01")
    with pytest.raises(storage.StorageError, match="(Read-only|Permission denied)"):
        storage.write_text(str(read_only_dir / "x.json"), "{}")
    assert os.listdir(read_only_dir) == []


def test_background_uploads_land_before_wait_returns(root, tmp_path):
    src = tmp_path / "source.bin"
    src.write_bytes(b"s" * 1000)
    with storage.Uploads(threads=2) as up:
        targets = []
        for i in range(5):
            local = up.local_file(f"e{i}.mp4")
            with open(local, "wb") as f:
                f.write(bytes([i]) * (100 + i))
            target = storage.join(root, f"videos/e{i}.mp4")
            up.upload(local, target)
            targets.append(target)
        up.copy(str(src), storage.join(root, "media/source.bin"))
        up.wait()
        assert [storage.read_bytes(t) for t in targets] == [bytes([i]) * (100 + i) for i in range(5)]
        assert up.sizes[targets[4]] == 104
    assert src.exists(), "a copied source stays where it is"
    assert storage.read_bytes(storage.join(root, "media/source.bin")) == b"s" * 1000


def test_background_upload_failure_is_raised_by_wait(s3_root, monkeypatch, tmp_path):
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", "2")
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.05")
    up = storage.Uploads()
    try:
        local = up.local_file("x.mp4")
        with open(local, "wb") as f:
            f.write(b"x")
        up.upload(local, "s3://no-such-bucket/videos/x.mp4")
        with pytest.raises(storage.StorageError, match="no-such-bucket"):
            up.wait()
    finally:
        up.close()
    assert not os.path.exists(local), "temporary files are removed even when the upload failed"
