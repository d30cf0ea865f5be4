"""Readers for human egocentric video: Ego4D, EPIC-KITCHENS-100, Something-Something V2, generic manifests.

One work unit = one source video (``"<dataset root>#<video path, %-quoted>"``); it yields one
:class:`RawEpisode` per annotated clip, pointing at the original file by time range (``VideoRef``; never
re-encoded), or a :class:`BadInput` for a clip that cannot be ingested. Registry options (``reader:``,
validated, unknown keys rejected):

    - {dataset_id: ego4d, source_format: ego4d, ..., reader: {half_window_s: 2.0, min_words: 4}}
    - {dataset_id: my_clips, source_format: video_manifest, ..., reader: {manifest: clips.jsonl}}

Clip times come from the annotation (Ego4D point narrations: ``[t - half_window_s, t + half_window_s]``
clamped to the video, or ``clip_start``/``clip_end`` when a narration has them, EgoClip style); ``fps``,
frame count and ``timestamps`` (seconds from the clip's first frame) come from the file itself, since
annotation and container frame rates differ. Frame i of the episode is frame i of
``pipeline.video.read_frames(uri, start_s=..., end_s=...)``.

Bad input: ``missing_file``, ``zero_byte``, ``undecodable_video`` (incl. truncated), ``path_escape`` (a
video path or the manifest leaving the root, also via symlink) fail every clip of the video;
``implausible_rate``, ``duration_mismatch``, ``frame_count_mismatch`` (a header that lies about its
frames: :func:`pipeline.ingest.timing.check_video`) fail every clip of the video too; ``bad_range`` (clip
outside the video, allowing the end one frame interval past the last frame for annotation rounding, or
holding no frame), ``non_monotonic_time`` (end not after start), ``rate_mismatch`` (a manifest ``fps``
that the clip's frame times contradict; the header's rate against them is the writer's check, as are
``time_gap`` jumps inside the clip), ``bad_encoding``, ``bad_value``, ``missing_key`` fail one clip;
rows that name no video at all come out of one extra unit with an empty video key (``"<root>#"``).
Manifest-wide problems raise from ``list_units``. Encoding policy: :mod:`pipeline.ingest.manifests`.
Captions shorter than ``min_words`` words are skipped (a curation choice, not bad input).

The parsed manifest is cached per process (keyed by path, mtime and size), so the per-video units of
one dataset parse it once per worker, not once per video.

The dataset root may be an object-store URI. Then the manifest costs a HEAD per unit (is the cached
parse current?) and one GET per worker, finding each video's extension one LIST of ``video_dir`` (not a
request per video), and each video a HEAD plus one GET into the node's cache (probe and frame times).
"""

from __future__ import annotations

import functools
import os
import posixpath
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any, ClassVar

import numpy as np
import pyarrow.fs as pafs
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline import storage, video
from pipeline.errors import BadInput, config_error
from pipeline.ingest import manifests as mf
from pipeline.ingest import timing
from pipeline.ingest.base import RawEpisode, VideoRef, file_size, file_version, source_root, video_ref
from pipeline.paths import resolve_inside
from pipeline.registry import DatasetSpec


class EgoOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    manifest: str = Field(description="annotation file, relative to the dataset root")
    video_dir: str = Field("", description="folder of the videos, relative to the dataset root")
    split: str = "train"
    min_words: int = Field(0, ge=0, description="skip clips whose caption has fewer words")
    check_tail: bool = Field(True, description="decode each video's last GOP to catch truncated files")


class Ego4DOptions(EgoOptions):
    manifest: str = "annotations/narration.json"
    video_dir: str = "full_scale"
    video_exts: list[str] = [".mp4"]
    passes: list[str] = Field(
        default_factory=lambda: ["narration_pass_1"],
        description="narration passes to use; pass 2 re-narrates the same video",
    )
    half_window_s: float = Field(1.0, gt=0, description="clip = [t - w, t + w] around a point narration")
    strip_tags: bool = Field(True, description="drop '#C', '#O', '#unsure' tags from captions")


class EpicOptions(EgoOptions):
    manifest: str = "EPIC_100_train.csv"
    video_exts: list[str] = [".MP4", ".mp4"]


class SSv2Options(EgoOptions):
    manifest: str = "something-something-v2-train.json"
    video_dir: str = "20bn-something-something-v2"
    video_exts: list[str] = [".webm", ".mp4"]
    labels: str | None = Field(None, description="something-something-v2-labels.json, for extra.label_index")


class ManifestOptions(EgoOptions):
    manifest: str | None = Field(None, description="None: manifest.csv or manifest.jsonl at the root")


_SAFE = "".join(chr(c) for c in range(0x20, 0x7F) if chr(c) not in "%#")


def make_unit(root: str, video: str) -> str:
    return f"{root}#{urllib.parse.quote(video.encode('utf-8', 'surrogateescape'), safe=_SAFE)}"


def split_unit(unit: str) -> tuple[str, str]:
    root, sep, q = unit.rpartition("#")
    if not sep:
        raise BadInput("bad_unit", f"'{unit}' is not '<root>#<video>'", unit)
    return root, urllib.parse.unquote_to_bytes(q).decode("utf-8", "surrogateescape")


def _norm(rel: str) -> str:
    return posixpath.normpath(rel.replace(os.sep, "/"))


def _file_exists(root: str, folder: str) -> Callable[[str], bool]:
    """``exists(rel)`` for files under ``root``: a stat per call locally; on an object store one recursive
    LIST of ``root/folder`` (made on the first call), not a request per video."""
    if not storage.is_remote(root):
        return lambda rel: os.path.isfile(os.path.join(root, rel))
    listed: list[set[str]] = []

    def exists(rel: str) -> bool:
        if not listed:
            base = root.rstrip("/") + "/"
            listed.append({u[len(base) :] for u in storage.list_files(storage.join(root, folder), recursive=True)})
        return _norm(rel) in listed[0]

    return exists


def _with_ext(exists: Callable[[str], bool], rel: str, exts: list[str]) -> str:
    for ext in exts:
        if exists(rel + ext):
            return _norm(rel + ext)
    return _norm(rel + (exts[0] if exts else ""))


@functools.lru_cache(maxsize=4)
def _index(
    fmt: str, root: str, manifest: str, mtime_ns: int, size: int, opts_json: str
) -> dict[str, tuple[mf.ClipRow, ...]]:
    cls = _READERS[fmt]
    rows = cls.parse(root, manifest, cls.Options.model_validate_json(opts_json))
    by_video: dict[str, list[mf.ClipRow]] = {}
    for r in rows:
        by_video.setdefault(r.video, []).append(r)
    return {v: tuple(sorted(rs, key=_clip_order)) for v, rs in by_video.items()}


def _clip_order(r: mf.ClipRow) -> tuple:
    t = r.point_s if r.point_s is not None else (r.start_s or 0.0)
    return (t, r.end_s if r.end_s is not None else float("inf"), r.order)


class _EgoReader:
    """Shared machinery; the subclasses below set ``format``, ``Options`` and ``parse``."""

    Options: ClassVar[type[EgoOptions]] = EgoOptions

    def __init__(self, spec: DatasetSpec):
        self.spec = spec
        try:
            self.opts = self.Options.model_validate(spec.reader)
        except ValidationError as exc:
            raise config_error(exc, "registry", f"{spec.dataset_id}.reader") from None
        self.camera = spec.primary_camera or "ego"

    @staticmethod
    def parse(root: str, manifest: str, opts: Any) -> list[mf.ClipRow]:
        raise NotImplementedError

    def manifest_path(self, root: str) -> str:
        return resolve_inside(root, self.opts.manifest)

    def _rows(self, root: str) -> dict[str, tuple[mf.ClipRow, ...]]:
        is_dir = storage.info(root).type == pafs.FileType.Directory if storage.is_remote(root) else os.path.isdir(root)
        if not is_dir:
            raise BadInput("missing_file", f"{root}: dataset root is not a folder", root)
        path = self.manifest_path(root)
        v = file_version(path)
        if v is None:
            raise BadInput("missing_file", f"{path}: manifest not found", path)
        return _index(self.format, root, path, v[1], v[0], self.opts.model_dump_json())

    def list_units(self, source: str) -> list[str]:
        root = source_root(source)
        return [make_unit(root, v) for v in sorted(self._rows(root))]

    def read_unit(self, unit: str) -> Iterator[RawEpisode | BadInput]:
        root, rel = split_unit(unit)
        rows = self._rows(root).get(rel)
        if rows is None:
            raise BadInput("bad_unit", f"{unit}: the manifest lists no clips for '{rel}'", unit)
        keys = {r.clip_id: f"{rel}#{r.clip_id}" for r in rows}
        pending = []
        for r in rows:
            if r.error:
                yield BadInput(r.error[0], r.error[1], self._manifest_or(root), keys[r.clip_id])
            elif len(r.caption.split()) >= self.opts.min_words:
                pending.append(r)
        if not pending:
            return
        try:
            ref, info, times = self._open(root, rel)  # StorageError (cannot fetch) propagates: not bad data
        except BadInput as bad:
            for r in pending:
                yield BadInput(bad.reason, bad.message, bad.path, keys[r.clip_id])
            return
        seen: set[str] = set()
        for r in pending:
            key = keys[r.clip_id]
            if key in seen:
                yield BadInput(
                    "duplicate_key",
                    f"{self._manifest_or(root)}: clip id '{r.clip_id}' of {rel} appears twice",
                    self._manifest_or(root),
                    key,
                )
                continue
            seen.add(key)
            yield self._episode(r, key, rel, ref, info, times)

    def _manifest_or(self, root: str) -> str:
        try:
            return self.manifest_path(root)
        except BadInput:
            return root

    def _open(self, root: str, rel: str) -> tuple[VideoRef, video.VideoInfo, np.ndarray]:
        uri = resolve_inside(root, rel)
        info = video.probe(uri, check_tail=self.opts.check_tail)
        times = video.frame_times(uri)
        timing.check_video(uri, info, times, self.spec.timing)  # each clip's own times: the writer's check_timing
        return video_ref(root, uri), info, times

    def _episode(
        self, r: mf.ClipRow, key: str, rel: str, ref: VideoRef, info: video.VideoInfo, times: np.ndarray
    ) -> RawEpisode | BadInput:
        uri = ref.uri
        fps = float(info.fps)
        dur = float(times[-1]) + 1.0 / fps if len(times) else 0.0
        tol = 1.0 / fps
        if r.point_s is not None:
            w = self.opts.half_window_s
            if not 0.0 <= r.point_s <= dur + tol:
                return BadInput(
                    "bad_range", f"{uri}: narration at {r.point_s} s lies outside the video (0-{dur:.3f} s)", uri, key
                )
            start, end = max(0.0, r.point_s - w), min(dur, r.point_s + w)
        else:
            start, end = (r.start_s or 0.0), r.end_s
        if start >= dur - 1e-6 or (end is not None and end > dur + tol):
            return BadInput(
                "bad_range", f"{uri}: clip [{start}, {end}) s lies outside the video (0-{dur:.3f} s)", uri, key
            )
        a, b = video.clip_range(times, start, end)
        if b == a:
            return BadInput("bad_range", f"{uri}: clip [{start}, {end}) s holds no frame", uri, key)
        ts = np.asarray(times[a:b], dtype=np.float64) - float(times[a])
        measured = timing.measured_rate(ts)
        if r.fps is not None and measured is not None:
            try:
                timing.check_agree(
                    r.fps, "the manifest's fps", measured, "its frames are timestamped at", uri, self.spec.timing, key
                )
            except BadInput as bad:
                return bad
        extra = dict(
            r.extra,
            clip_id=r.clip_id,
            video=rel,
            clip_start_s=start,
            clip_end_s=end,
            first_frame_s=float(times[a]),
            num_frames=int(b - a),
            video_fps=fps,
            video_num_frames=int(len(times)),
            video_duration_s=dur,
            width=info.width,
            height=info.height,
            codec=info.codec,
        )
        if r.fps is not None:
            extra["manifest_fps"] = r.fps
        return RawEpisode(
            dataset_id=self.spec.dataset_id,
            source_key=key,
            source_uri=f"{uri}#{r.clip_id}",
            split=self.opts.split,
            language=r.caption,
            timestamps=ts,
            videos={self.camera: replace(ref, start_s=float(start), end_s=end)},
            fps=fps,
            rate_source="the video header's frame rate",
            extra=extra,
        )


class Ego4DReader(_EgoReader):
    """Ego4D ``narration.json`` + ``<video_uid>.mp4``: one clip per narration of the chosen passes."""

    format: ClassVar[str] = "ego4d"
    Options = Ego4DOptions

    @staticmethod
    def parse(root: str, manifest: str, opts: Ego4DOptions) -> list[mf.ClipRow]:
        exists = _file_exists(root, opts.video_dir)
        return mf.parse_ego4d(
            manifest,
            list(opts.passes),
            lambda uid: _with_ext(exists, posixpath.join(opts.video_dir, uid), opts.video_exts),
            strip_tags=opts.strip_tags,
        )


class EpicKitchensReader(_EgoReader):
    """EPIC-KITCHENS-100 ``EPIC_100_*.csv`` + ``<Pxx>/videos/<video_id>.MP4``: one clip per narration."""

    format: ClassVar[str] = "epic_kitchens"
    Options = EpicOptions

    @staticmethod
    def parse(root: str, manifest: str, opts: EpicOptions) -> list[mf.ClipRow]:
        exists = _file_exists(root, opts.video_dir)
        return mf.parse_epic(
            manifest,
            lambda pid, vid: _with_ext(exists, posixpath.join(opts.video_dir, pid, "videos", vid), opts.video_exts),
        )


class SSv2Reader(_EgoReader):
    """Something-Something V2 ``*-train.json`` + ``<id>.webm``: the whole video is the clip, caption = label."""

    format: ClassVar[str] = "ssv2"
    Options = SSv2Options

    @staticmethod
    def parse(root: str, manifest: str, opts: SSv2Options) -> list[mf.ClipRow]:
        labels = resolve_inside(root, opts.labels) if opts.labels else None
        exists = _file_exists(root, opts.video_dir)
        return mf.parse_ssv2(
            manifest, lambda vid: _with_ext(exists, posixpath.join(opts.video_dir, vid), opts.video_exts), labels
        )


class VideoManifestReader(_EgoReader):
    """Generic ``manifest.csv`` / ``manifest.jsonl``: path, start, end (optional), caption (+ id, extras)."""

    format: ClassVar[str] = "video_manifest"
    Options = ManifestOptions

    def manifest_path(self, root: str) -> str:
        if self.opts.manifest:
            return resolve_inside(root, self.opts.manifest)
        for name in ("manifest.csv", "manifest.jsonl"):
            if file_size(storage.join(root, name)) is not None:
                return resolve_inside(root, name)
        raise BadInput("missing_file", f"{root}: no manifest.csv or manifest.jsonl", root)

    @staticmethod
    def parse(root: str, manifest: str, opts: ManifestOptions) -> list[mf.ClipRow]:
        if storage.is_remote(root):
            prefix = root.rstrip("/") + "/"

            def locate_uri(p: str) -> str:  # object stores: a URI under the root, else as written (escapes)
                if storage.is_remote(p):
                    return _norm(p[len(prefix) :]) if p.startswith(prefix) else p
                return p if p.startswith("/") else _norm(posixpath.join(opts.video_dir, p))

            return mf.parse_generic(manifest, locate_uri)
        real_root = os.path.realpath(root)

        def locate(p: str) -> str:
            if not os.path.isabs(p):
                return _norm(posixpath.join(opts.video_dir, p))
            ap = os.path.normpath(p)
            for base, cand in ((root, ap), (real_root, os.path.realpath(ap))):
                if os.path.commonpath([base, cand]) == base:
                    return _norm(os.path.relpath(cand, base))
            return ap  # outside the root: read_unit reports path_escape

        return mf.parse_generic(manifest, locate)


_READERS: dict[str, type[_EgoReader]] = {
    c.format: c for c in (Ego4DReader, EpicKitchensReader, SSv2Reader, VideoManifestReader)
}
