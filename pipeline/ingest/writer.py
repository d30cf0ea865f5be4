"""RawEpisode -> episode-store rows: checks every episode, encodes image streams once, keeps nothing.

Checks that apply to every source live here, so no reader can forget them: finite states/actions,
equal lengths of timestamps/states/actions/frames, strictly increasing timestamps.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.errors import BadInput
from pipeline.ingest.base import RawEpisode
from pipeline.registry import DatasetSpec
from pipeline.store import EpisodeStore, episode_id_for


def check_episode(ep: RawEpisode) -> None:
    n = ep.num_steps
    if n == 0:
        raise BadInput("empty_episode", f"{ep.source_uri}: episode has no steps", ep.source_uri, ep.source_key)
    for name, arr in (("timestamps", ep.timestamps), ("states", ep.states), ("actions", ep.actions), *ep.frames.items()):
        if arr is not None and len(arr) != n:
            raise BadInput("length_mismatch", f"{ep.source_uri}: {name} has {len(arr)} rows, expected {n}",
                           ep.source_uri, ep.source_key)
    for name, arr in (("states", ep.states), ("actions", ep.actions)):
        if arr is not None and not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).sum())
            raise BadInput("non_finite", f"{ep.source_uri}: {bad} NaN/Inf value(s) in {name}", ep.source_uri, ep.source_key)
    if ep.timestamps is not None and n > 1 and not (np.diff(ep.timestamps) > 0).all():
        i = int(np.argmax(np.diff(ep.timestamps) <= 0))
        raise BadInput("non_monotonic_time", f"{ep.source_uri}: timestamp {i + 1} ({ep.timestamps[i + 1]:.6f}s) "
                       f"does not increase after {ep.timestamps[i]:.6f}s", ep.source_uri, ep.source_key)


class EpisodeWriter:
    """Turns one unit's RawEpisodes into rows (and MP4s) for :meth:`EpisodeStore.write_parts`."""

    def __init__(self, store: EpisodeStore, spec: DatasetSpec, unit: str, *, crf: int = 18, preset: str = "veryfast"):
        self.store, self.spec, self.unit, self.crf, self.preset = store, spec, unit, crf, preset
        self.episodes: list[dict[str, Any]] = []
        self.steps: list[dict[str, Any]] = []
        self.frames_written = 0
        self.videos: list[str] = []   # the MP4s this unit encoded (listed in its marker)

    def add(self, ep: RawEpisode) -> str:
        from pipeline import video

        check_episode(ep)
        eid = episode_id_for(self.spec.dataset_id, ep.source_key)
        n = ep.num_steps
        # Human video has no control loop: its "rate" is the probed frame rate of the file (the
        # registry only holds a nominal value), so steps and the embodiment context agree with frames.
        human_rate = ep.fps if self.spec.kind == "human" else None
        hz = float(ep.control_hz or human_rate or self.spec.control_hz)
        fps = float(ep.fps or hz)
        ts = ep.timestamps if ep.timestamps is not None else np.arange(n) / hz
        refs = []
        for cam, frames in ep.frames.items():
            uri = self.store.video_uri(self.spec.dataset_id, cam, eid)
            video.encode_mp4(frames, uri, fps=hz, crf=self.crf, preset=self.preset)
            self.videos.append(uri)
            refs.append(dict(camera=cam, uri=uri, start_s=0.0, end_s=n / hz, num_frames=n, encoded=True))
            self.frames_written += n
        for cam, ref in ep.videos.items():
            end = ref.end_s if ref.end_s is not None else float(ref.start_s + n / fps)
            refs.append(dict(camera=cam, uri=ref.uri, start_s=float(ref.start_s), end_s=float(end), num_frames=n, encoded=False))
            self.frames_written += n
        self.episodes.append(dict(
            dataset_id=self.spec.dataset_id, episode_id=eid, dataset_index=self.spec.index, kind=self.spec.kind,
            source_uri=ep.source_uri, source_key=ep.source_key, split=ep.split, num_steps=n, control_hz=hz,
            fps=fps if refs else hz, language=ep.language or "", cameras=[r["camera"] for r in refs],
            has_state=ep.states is not None, has_action=ep.actions is not None,
            state_dim=int(ep.states.shape[1]) if ep.states is not None else 0,
            action_dim=int(ep.actions.shape[1]) if ep.actions is not None else 0,
            is_terminal=bool(ep.is_terminal), videos=refs, extra_json=json.dumps(ep.extra, sort_keys=True, default=str),
            ingest_unit=self.unit, ingest_version=__version__))
        if ep.states is not None or ep.actions is not None:
            st = ep.states.astype(np.float32) if ep.states is not None else None
            ac = ep.actions.astype(np.float32) if ep.actions is not None else None
            for i in range(n):
                self.steps.append(dict(
                    dataset_id=self.spec.dataset_id, episode_id=eid, step_index=i, timestamp=float(ts[i]),
                    state=st[i].tolist() if st is not None else None, action=ac[i].tolist() if ac is not None else None,
                    is_first=i == 0, is_last=i == n - 1, is_terminal=bool(ep.is_terminal and i == n - 1)))
        return eid
