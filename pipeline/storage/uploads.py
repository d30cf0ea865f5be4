"""Uploads that overlap with the work producing them: encode the next episode while the last one uploads.

    with storage.Uploads() as up:              # local targets: nothing changes, files are placed at once
        video.encode_mp4(frames, uri, fps=10, uploads=up)
        up.copy(local_source_video, media_uri)
        ...
        up.wait()                              # every upload done (raises the first failure), before the marker

On an object store an upload is latency-bound (tens of ms per object on S3), so a unit that writes one
MP4 per episode would otherwise wait for each PUT in turn. A few threads upload finished local files
while the caller goes on; :meth:`wait` is where a unit must block before it publishes its marker, so the
marker-last rule is unchanged: a kill before ``wait`` returns leaves objects no marker names.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor

from pipeline.storage import fs as _fs


class Uploads:
    """A bounded set of background uploads to object-store URIs (``threads`` at once)."""

    def __init__(self, threads: int = 4):
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="villax-upload")
        self._pending: list[Future] = []
        self.sizes: dict[str, int] = {}  # bytes of every file uploaded so far, by URI
        self._tmp = tempfile.mkdtemp(prefix="villax-uploads-")

    def local_file(self, uri: str) -> str:
        """A fresh local path to write ``uri``'s content to before :meth:`upload` (removed after)."""
        return tempfile.mkstemp(dir=self._tmp, suffix="-" + _fs.basename(uri))[1]

    def upload(self, local_path: str, uri: str, remove: bool = True) -> None:
        """Upload a finished local file in the background (``remove``: delete the local file afterwards)."""

        self.sizes[uri] = os.path.getsize(local_path)

        def job() -> None:
            try:
                _fs.upload(local_path, uri)
            finally:
                if remove:
                    os.unlink(local_path)

        self._pending.append(self._pool.submit(job))

    def copy(self, local_path: str, uri: str) -> None:
        """Upload a local file that must stay where it is (a source video)."""
        self.upload(local_path, uri, remove=False)

    def wait(self) -> None:
        """Block until every upload finished; raise the first failure (a StorageError after retries)."""
        pending, self._pending = self._pending, []
        errors = [f.exception() for f in pending]
        first = next((e for e in errors if e is not None), None)
        if first is not None:
            raise first

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> Uploads:
        return self

    def __exit__(self, *exc) -> None:
        try:
            if exc[0] is None:
                self.wait()
        finally:
            self.close()
