"""RawEpisode -> episode-store rows: checks every episode, encodes image streams once, keeps nothing.

Checks that apply to every source live here, so no reader can forget them: finite states/actions,
equal lengths of timestamps/states/actions/frames, strictly increasing timestamps (:func:`check_episode`);
and a believable timeline (:func:`check_timing`): a plausible rate, no jump in the timestamps, and the
rate that goes into the row agreeing with the timestamps and, for robots, with the videos' frame rate.

Where an episode's videos end up (``videos[].uri`` of its row):

* image streams (``RawEpisode.frames``) are encoded once, to ``episodes/<ds>/videos/<camera>/<id>.mp4``
  under the root (local or remote: :func:`pipeline.video.encode_mp4` uploads when complete);
* existing videos (``RawEpisode.videos``: human clips, AgiBot, LeRobot) are referenced in place, never
  re-encoded. The one exception: a LOCAL source ingested into a REMOTE root. Other nodes of a cluster
  cannot read this machine's folder, so each referenced file is byte-copied, once per unit, to
  ``episodes/<ds>/media/<path in the source>`` (:meth:`pipeline.layout.StoreLayout.media`) and the row
  references the copy; the copies are listed in the unit's marker (``media``). A copy already there
  with the source's size and uploaded after the source's last change is reused (a rerun, or a LeRobot
  v3 file that many episodes share). A remote source is always referenced in place.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from pipeline import __version__, faults, storage, video
from pipeline.errors import BadInput
from pipeline.fingerprint import stable_id
from pipeline.ingest import timing
from pipeline.ingest.base import RawEpisode, VideoRef
from pipeline.registry import DatasetSpec
from pipeline.store import EpisodeStore, episode_id_for


def check_episode(ep: RawEpisode) -> None:
    n = ep.num_steps
    if n == 0:
        raise BadInput("empty_episode", f"{ep.source_uri}: episode has no steps", ep.source_uri, ep.source_key)
    arrays = (("timestamps", ep.timestamps), ("states", ep.states), ("actions", ep.actions), *ep.frames.items())
    for name, arr in arrays:
        if arr is not None and len(arr) != n:
            raise BadInput(
                "length_mismatch",
                f"{ep.source_uri}: {name} has {len(arr)} rows, expected {n}",
                ep.source_uri,
                ep.source_key,
            )
    for name, arr in (("states", ep.states), ("actions", ep.actions)):
        if arr is not None and not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).sum())
            raise BadInput(
                "non_finite", f"{ep.source_uri}: {bad} NaN/Inf value(s) in {name}", ep.source_uri, ep.source_key
            )
    if ep.timestamps is not None and n > 1 and not (np.diff(ep.timestamps) > 0).all():
        i = int(np.argmax(np.diff(ep.timestamps) <= 0))
        raise BadInput(
            "non_monotonic_time",
            f"{ep.source_uri}: timestamp {i + 1} ({ep.timestamps[i + 1]:.6f}s) "
            f"does not increase after {ep.timestamps[i]:.6f}s",
            ep.source_uri,
            ep.source_key,
        )


def check_timing(ep: RawEpisode, spec: DatasetSpec, hz: float, fps: float) -> None:
    """The rate ``hz`` (the row's ``control_hz``, i.e. the embodiment context) and ``fps`` against the
    dataset's plausible range and against what the episode's own clock says (:mod:`pipeline.ingest.timing`)."""
    lim, where, key = spec.timing, ep.source_uri, ep.source_key
    source = ep.rate_source or f"the registry's control_hz of '{spec.dataset_id}'"
    timing.check_rate(hz, f"the rate ({source})", where, lim, key)
    if fps != hz:
        timing.check_rate(fps, "the videos' frame rate", where, lim, key)
    if ep.measured_time and ep.timestamps is not None:
        timing.check_gaps(ep.timestamps, "timestamps", where, lim, key)
        measured = timing.measured_rate(ep.timestamps)
        if measured is not None:
            timing.check_agree(hz, source, measured, "its timestamps advance at", where, lim, key)
    # step i is frame i (docs/store.md): a robot's videos must run at its control rate (human clips are
    # stepped at their frame rate, so there is nothing to compare)
    if spec.kind == "robot" and ep.fps:
        timing.check_agree(hz, source, ep.fps, "its videos' frame rate is", where, lim, key)


class EpisodeWriter:
    """Turns one unit's RawEpisodes into rows (and MP4s) for :meth:`EpisodeStore.write_parts`."""

    def __init__(
        self,
        store: EpisodeStore,
        spec: DatasetSpec,
        unit: str,
        *,
        crf: int = 18,
        preset: str = "veryfast",
        background_uploads: bool = False,
    ):
        self.store, self.spec, self.unit, self.crf, self.preset = store, spec, unit, crf, preset
        self.episodes: list[dict[str, Any]] = []
        self.steps: list[dict[str, Any]] = []
        self.frames_written = 0
        self.videos: list[str] = []  # the MP4s this unit encoded (listed in its marker)
        self.media: list[str] = []  # byte copies of local source videos under a remote root (ditto)
        self.uploaded: dict[str, int] = {}  # URI -> bytes of the background uploads, once finish() returned
        self._copy_media = storage.is_remote(store.root)
        # background_uploads: on an object store, MP4 and media uploads overlap with reading and encoding
        # the next episode; finish() waits for them, before the unit's parts and marker are written.
        # Off, every add() returns with its files in place (what callers that never call finish() need).
        self._uploads = storage.Uploads() if background_uploads and storage.is_remote(store.root) else None
        # ... and on a local root, the fsync of each encoded MP4 overlaps the next episode (fsync is a wait
        # on the disk, not CPU work); synced() waits for them, so the marker is still written last.
        local_sync = background_uploads and not storage.is_remote(store.root)
        self._syncer = ThreadPoolExecutor(1, thread_name_prefix="villax-fsync") if local_sync else None
        self._syncs: list[Future] = []

    def finish(self) -> None:
        """Wait for the unit's uploads (raises the first StorageError); call before writing the parts."""
        if self._uploads is not None:
            try:
                self._uploads.wait()
                self.uploaded = dict(self._uploads.sizes)
            finally:
                self._uploads.close()
                self._uploads = None

    def synced(self) -> None:
        """Wait for the fsyncs of the unit's MP4s on a local root (raises the first failure); call after
        writing the parts (their writes overlap the last fsyncs) and before the marker."""
        syncs, self._syncs = self._syncs, []
        try:
            errors = [f.exception() for f in syncs]
            first = next((e for e in errors if e is not None), None)
            if first is not None:
                raise first
        finally:
            self.close()

    def close(self) -> None:
        """Release the upload threads and their temporary files (after finish(), or when the unit failed:
        objects uploaded by then are named by no marker, so no reader sees them)."""
        if self._uploads is not None:
            self._uploads.close()
            self._uploads = None
        if self._syncer is not None:
            self._syncer.shutdown(wait=True)
            self._syncer = None

    def add(self, ep: RawEpisode) -> str:
        check_episode(ep)
        eid = episode_id_for(self.spec.dataset_id, ep.source_key)
        n = ep.num_steps
        # Human video has no control loop: its "rate" is the probed frame rate of the file (the
        # registry only holds a nominal value), so steps and the embodiment context agree with frames.
        human_rate = ep.fps if self.spec.kind == "human" else None
        hz = float(ep.control_hz or human_rate or self.spec.control_hz)
        fps = float(ep.fps or hz)
        check_timing(ep, self.spec, hz, fps)
        ts = ep.timestamps if ep.timestamps is not None else np.arange(n) / hz
        refs = []
        for cam, frames in ep.frames.items():
            uri = self.store.video_uri(self.spec.dataset_id, cam, eid)
            video.encode_mp4(
                frames,
                uri,
                fps=hz,
                crf=self.crf,
                preset=self.preset,
                uploads=self._uploads,
                fsync=self._syncer is None,
            )
            if self._syncer is not None:
                self._syncs.append(self._syncer.submit(_fsync, uri))
            self.videos.append(uri)
            refs.append(dict(camera=cam, uri=uri, start_s=0.0, end_s=n / hz, num_frames=n, encoded=True))
            self.frames_written += n
        for cam, ref in ep.videos.items():
            end = ref.end_s if ref.end_s is not None else float(ref.start_s + n / fps)
            refs.append(
                dict(
                    camera=cam,
                    uri=self._placed(ref),
                    start_s=float(ref.start_s),
                    end_s=float(end),
                    num_frames=n,
                    encoded=False,
                )
            )
            self.frames_written += n
        self.episodes.append(
            dict(
                dataset_id=self.spec.dataset_id,
                episode_id=eid,
                dataset_index=self.spec.index,
                kind=self.spec.kind,
                source_uri=ep.source_uri,
                source_key=ep.source_key,
                split=ep.split,
                num_steps=n,
                control_hz=hz,
                fps=fps if refs else hz,
                language=ep.language or "",
                cameras=[r["camera"] for r in refs],
                has_state=ep.states is not None,
                has_action=ep.actions is not None,
                state_dim=int(ep.states.shape[1]) if ep.states is not None else 0,
                action_dim=int(ep.actions.shape[1]) if ep.actions is not None else 0,
                is_terminal=bool(ep.is_terminal),
                videos=refs,
                extra_json=json.dumps(ep.extra, sort_keys=True, default=str),
                ingest_unit=self.unit,
                ingest_version=__version__,
            )
        )
        if ep.states is not None or ep.actions is not None:
            st = ep.states.astype(np.float32) if ep.states is not None else None
            ac = ep.actions.astype(np.float32) if ep.actions is not None else None
            for i in range(n):
                self.steps.append(
                    dict(
                        dataset_id=self.spec.dataset_id,
                        episode_id=eid,
                        step_index=i,
                        timestamp=float(ts[i]),
                        state=st[i].tolist() if st is not None else None,
                        action=ac[i].tolist() if ac is not None else None,
                        is_first=i == 0,
                        is_last=i == n - 1,
                        is_terminal=bool(ep.is_terminal and i == n - 1),
                    )
                )
        faults.point("ingest.episode")  # the episode's rows and MP4s are done; the unit is not
        return eid

    def _placed(self, ref: VideoRef) -> str:
        """Where the episode row points for a referenced video (see the module docstring)."""
        if not self._copy_media or storage.is_remote(ref.uri):
            return ref.uri
        # A ref built without its path in the root (tests, benchmarks): one folder per source folder.
        src = os.path.abspath(ref.uri)
        rel = ref.rel or f"_by_folder/{stable_id(os.path.dirname(src))}/{os.path.basename(src)}"
        dst = self.store.layout.media(self.spec.dataset_id, rel)
        if dst not in self.media:
            if not _current_copy(ref.uri, dst):
                if self._uploads is not None:
                    self._uploads.copy(ref.uri, dst)
                else:
                    storage.upload(ref.uri, dst)
            self.media.append(dst)
        return dst


def _fsync(path: str) -> None:
    """Make a finished local file durable (background thread of :class:`EpisodeWriter`)."""
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError as exc:
        if storage.is_infrastructure(exc):
            raise storage.StorageError(path, "write", exc) from exc
        raise


def _current_copy(src: str, dst: str) -> bool:
    """True when ``dst`` already holds ``src``: same size, and written after ``src`` last changed (one HEAD)."""
    try:
        st = os.stat(src)
    except FileNotFoundError:
        raise BadInput("missing_file", f"{src}: video file not found", src) from None
    info = storage.info(dst)
    return info.size == st.st_size and (info.mtime_ns or 0) >= st.st_mtime_ns
