"""The contract between source readers and the episode store.

A reader turns one *unit* of a source (a file, a folder, an episode: whatever one Ray task should
handle) into canonical :class:`RawEpisode` records. It never writes anything; the store writer
(:mod:`pipeline.store`) encodes video, validates against ``schemas/`` and writes atomically.

Readers raise :class:`pipeline.errors.BadInput` for a bad episode; the ingest stage turns it into a
quarantine row and goes on. A reader that can tell several episodes apart inside one unit may instead
yield ``BadInput`` instances (not raise them) so the good episodes of the unit still land.

Sources may be local folders or object-store URIs (``s3://bucket/prefix``): readers list and read
through :mod:`pipeline.storage` with a constant number of requests per unit (one GET per file, not per
step or frame). A storage failure (:class:`pipeline.storage.StorageError`, or any error that
:func:`pipeline.storage.is_infrastructure` classifies as one) is never turned into BadInput: it
propagates and fails the unit.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
import pyarrow.fs as pafs
from pydantic import BaseModel, ValidationError

from pipeline import storage
from pipeline.errors import BadInput, config_error
from pipeline.paths import relative_to_root, resolve_inside


@dataclass(frozen=True)
class VideoRef:
    """A time range of an existing video file: used as is, never re-encoded (human video, AgiBot, LeRobot).

    ``uri`` is absolute (already checked to lie inside its dataset root). ``start_s``/``end_s`` bound the
    clip in the file's own timeline; ``end_s=None`` means to the end of the file. ``rel`` is the file's
    path relative to the dataset root: where its byte copy goes when a local source is ingested into a
    remote store (:class:`pipeline.ingest.writer.EpisodeWriter`); see :func:`video_ref`.
    """

    uri: str
    start_s: float = 0.0
    end_s: float | None = None
    rel: str = ""


@dataclass
class RawEpisode:
    """One episode (robot trajectory or human clip) in canonical form, before it is stored.

    Arrays are aligned on the step axis T (one row per control step at ``control_hz``):
    ``states`` [T, Ds] float32 and ``actions`` [T, Da] float32 (canonical vectors, rotations as Euler
    angles, gripper +1 = open / 0 = closed), ``timestamps`` [T] float64 seconds from episode start.
    ``frames`` maps camera name -> uint8 [T, H, W, 3] RGB arrays that the store encodes to MP4 once;
    ``videos`` maps camera name -> existing video clips used in place. A camera appears in one of the two.
    For human video, ``states``/``actions`` are None and T is the clip's frame count at the video's fps.
    """

    dataset_id: str
    source_key: str  # unique and stable within the dataset: drives the episode id
    source_uri: str  # where it came from (file path, with '#index' for multi-episode files)
    split: str = "train"
    language: str = ""
    timestamps: np.ndarray | None = None
    states: np.ndarray | None = None
    actions: np.ndarray | None = None
    is_terminal: bool = False  # RLDS is_terminal of the last step (True = real end, not truncation)
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    videos: dict[str, VideoRef] = field(default_factory=dict)
    control_hz: float | None = None  # None: the registry's value; set when inferred from the data (MCAP)
    fps: float | None = None  # frame rate of ``videos`` when it differs from control_hz
    rate_source: str = ""  # who declared the rate, for messages ("meta/info.json fps"); "": the registry
    # False when ``timestamps`` are step index / rate (RLDS), not a clock of the source: nothing to check them against
    measured_time: bool = True
    extra: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable: tasks, sub-task segments, ...

    @property
    def num_steps(self) -> int:
        for arr in (self.timestamps, self.states, self.actions):
            if arr is not None:
                return int(len(arr))
        for arr in self.frames.values():
            return int(len(arr))
        return 0


class SourceReader(Protocol):
    """What every reader implements. ``format`` is the registry's ``source_format`` it serves."""

    format: ClassVar[str]

    def list_units(self, source: str) -> list[str]:
        """Cheap listing of the work units under ``source`` (no decoding). Sorted, deterministic."""
        ...

    def read_unit(self, unit: str) -> Iterator[RawEpisode | BadInput]:
        """Yield the unit's episodes (or BadInput for episodes that fail); raise BadInput if the whole unit fails."""
        ...


def reader_options(spec, model: type[BaseModel]):
    """Validate ``spec.reader`` with a reader's pydantic options model; errors name dataset and field."""
    try:
        return model.model_validate(spec.reader)
    except ValidationError as exc:
        raise config_error(exc, f"registry dataset '{spec.dataset_id}'", "reader") from None


def source_root(source: str) -> str:
    """A source folder as unit keys spell it: a URI without its trailing '/', a local path made absolute."""
    return source.rstrip("/") if storage.is_remote(source) else os.path.abspath(source)


def inside_root(root: str, rel: str, episode: str) -> str:
    """``pipeline.paths.resolve_inside`` with the episode named in the BadInput (path_escape)."""
    try:
        return str(resolve_inside(root, rel))
    except BadInput as exc:
        raise BadInput(exc.reason, exc.message, exc.path, episode) from None


def video_ref(root: str, uri: str, start_s: float = 0.0, end_s: float | None = None) -> VideoRef:
    """A VideoRef to ``uri`` (a result of :func:`inside_root` under ``root``) that knows its path in the root."""
    return VideoRef(uri=uri, start_s=start_s, end_s=end_s, rel=relative_to_root(root, uri))


def file_version(uri: str) -> tuple[int, int] | None:
    """(size, mtime_ns) of a source file, None when there is none: what per-process caches are keyed by.

    A stat locally, one HEAD on object stores (StorageError when the store cannot answer)."""
    if storage.is_remote(uri):
        info = storage.info(uri)
        return (int(info.size), int(info.mtime_ns or 0)) if info.type == pafs.FileType.File else None
    try:
        st = os.stat(uri)
    except (FileNotFoundError, NotADirectoryError):
        return None
    return (int(st.st_size), int(st.st_mtime_ns)) if stat.S_ISREG(st.st_mode) else None


def file_size(uri: str) -> int | None:
    """Size of a source file, None when there is none (see :func:`file_version`)."""
    v = file_version(uri)
    return None if v is None else v[0]
