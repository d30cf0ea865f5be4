"""AgiBot World (Alpha/Beta) raw layout -> RawEpisode, one unit per episode.

Layout read (``<root>`` = the ``source`` given to :meth:`AgibotReader.list_units`)::

    <root>/task_info/task_<task>.json                              # list of episode records
    <root>/observations/<task>/<episode>/videos/<camera>.mp4       # head_color, hand_left_color, ...
    <root>/proprio_stats/<task>/<episode>/proprio_stats.h5         # state/*, action/*, timestamp

Units are ``"<abs root>#<task>/<episode>"``, one per record of the task_info files (episodes that have
no task_info record carry no language and are not listed). ``source_key`` is ``"<task>/<episode>"``.
The root may be an object-store URI: per unit, the task_info JSON is read once per worker (a HEAD
per unit to see that it is unchanged), ``proprio_stats.h5`` with one GET (h5py reads it from memory),
and each camera MP4 with a HEAD and, when ``check_videos`` probes it, one GET into the node's cache.

Canonical vectors (default ``reader.state`` / ``reader.action``, as LeRobot's AgiBot port):

* state  [T, 20] = head.position(2: yaw, pitch) + joint.position[0:7] (left arm) + left gripper
  + joint.position[7:14] (right arm) + right gripper + waist.position(2: pitch rad, lift m)
* action [T, 22] = the same from ``action/*`` + robot.velocity(2: x_vel, yaw_rate)

Grippers are mapped to the canonical +1 = open / 0 = closed with ``open_closed`` (the raw values that
mean open and closed; default (0, 1), i.e. AgiBot's 0 = open ... 1 = closed). Parts of kind
``quat_xyzw`` (e.g. ``state/end/orientation``, 2 x 4 per frame) become roll-pitch-yaw (extrinsic x-y-z,
radians), 3 numbers per quaternion; to use end poses instead of joints, list e.g.
``{key: state/end/position}`` (6) and ``{key: state/end/orientation, kind: quat_xyzw}`` (6).

``action/<part>/index`` quirk: a command stream may hold fewer rows than there are frames; its
``index`` says at which frames it was issued. With ``action_fill: state`` (default, as any4lerobot) the
action at a non-indexed frame is the matching ``state/<part>/<field>`` value at that frame (the robot
holds where it is; zeros when no such state exists, e.g. robot velocity), an empty index falls back to
``action/joint/index``, and an action longer than the state is ``length_mismatch``.
``action_fill: error`` makes every short action stream ``length_mismatch``. The number of filled
frames per key goes to ``extra["action_filled"]``.

Timestamps: the HDF5 ``timestamp`` (unit auto-detected from the median step: ns, us, ms or s, or set
``timestamp_unit``) minus the first one, in seconds, strictly increasing; the store writer checks them
against the registry's ``control_hz`` and for jumps. Each camera's header must agree with its frames
(:func:`pipeline.ingest.timing.check_video`), and its frame rate with ``control_hz``.
"""

from __future__ import annotations

import fnmatch
import io
import json
import os
import re
from collections.abc import Iterator
from functools import lru_cache
from typing import Any, ClassVar, Literal

import h5py
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline import storage, video
from pipeline.errors import BadInput
from pipeline.ingest import timing
from pipeline.ingest.base import (
    RawEpisode,
    file_size,
    file_version,
    inside_root,
    reader_options,
    source_root,
    video_ref,
)
from pipeline.registry import DatasetSpec


class H5Part(BaseModel):
    """One slice of the canonical vector, read from one HDF5 dataset."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    key: str  # dataset path in proprio_stats.h5, e.g. "state/joint/position"
    cols: tuple[int, int] | None = None  # [start, stop) of the flattened per-frame values; None: all
    kind: Literal["value", "gripper", "quat_xyzw"] = "value"
    open_closed: tuple[float, float] = (0.0, 1.0)  # gripper only: raw values meaning fully open, fully closed

    @field_validator("key")
    @classmethod
    def _relative(cls, v: str) -> str:
        if not v or v.startswith("/") or ".." in v.split("/"):
            raise ValueError(f"'{v}' must be a relative HDF5 path like 'state/joint/position'")
        return v

    @field_validator("open_closed")
    @classmethod
    def _distinct(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] == v[1]:
            raise ValueError("open and closed values must differ")
        return v


_SHORT = re.compile(r"^(?P<key>[^\[\]]+)(\[(?P<a>\d+):(?P<b>\d+)\])?$")


def _part(v: Any) -> Any:
    """Accept the shorthand ``"state/joint/position[0:7]"`` for a plain value part."""
    if isinstance(v, str):
        m = _SHORT.match(v.strip())
        if not m:
            raise ValueError(f"'{v}' is not 'path' or 'path[start:stop]'")
        return {"key": m["key"], "cols": (int(m["a"]), int(m["b"])) if m["a"] is not None else None}
    return v


def _layout(prefix: str, with_velocity: bool) -> list[H5Part]:
    parts = [
        H5Part(key=f"{prefix}/head/position"),
        H5Part(key=f"{prefix}/joint/position", cols=(0, 7)),
        H5Part(key=f"{prefix}/effector/position", cols=(0, 1), kind="gripper"),
        H5Part(key=f"{prefix}/joint/position", cols=(7, 14)),
        H5Part(key=f"{prefix}/effector/position", cols=(1, 2), kind="gripper"),
        H5Part(key=f"{prefix}/waist/position"),
    ]
    if with_velocity:
        parts.append(H5Part(key=f"{prefix}/robot/velocity"))
    return parts


class AgibotOptions(BaseModel):
    """``reader:`` options of an ``agibot`` dataset in the registry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    state: list[H5Part] = Field(default_factory=lambda: _layout("state", False))  # canonical state, in order
    action: list[H5Part] = Field(default_factory=lambda: _layout("action", True))  # canonical action, in order
    action_fill: Literal["state", "error"] = "state"  # short action/* streams: fill from state, or reject
    timestamp_key: str = "timestamp"
    timestamp_unit: Literal["auto", "s", "ms", "us", "ns"] = "auto"
    video_dir: str = "videos"  # under observations/<task>/<episode>/
    video_ext: str = ".mp4"  # camera c -> <video_dir>/<c><video_ext>
    max_frame_diff: int = Field(default=0, ge=0)  # tolerated |video frames - T| (0: exact)
    check_videos: bool = True  # probe every camera for its frame count

    @field_validator("state", "action", mode="before")
    @classmethod
    def _shorthand(cls, v: Any) -> Any:
        return [_part(p) for p in v] if isinstance(v, list) else v


def quat_xyzw_to_euler(q: np.ndarray) -> np.ndarray:
    """[..., 4] quaternions (x, y, z, w) -> [..., 3] roll, pitch, yaw (extrinsic x-y-z), radians."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


_UNIT_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


def timestamps_to_seconds(raw: np.ndarray, unit: str = "auto") -> np.ndarray:
    """Raw HDF5 timestamps -> float64 seconds from the first one (unit guessed from the median step)."""
    t = np.asarray(raw, dtype=np.float64).reshape(-1)
    if unit == "auto":
        step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        # a 0.67-667 Hz stream is unambiguous: its step lies in [1.5e-3, 1.5) of its own unit
        unit = "s" if step < 1.5 else "ms" if step < 1.5e3 else "us" if step < 1.5e6 else "ns"
    flat = np.asarray(raw).reshape(-1)
    rel = flat - flat[0]  # subtract in the raw dtype: int64 nanoseconds stay exact
    return rel.astype(np.float64) * _UNIT_SCALE[unit]


@lru_cache(maxsize=16)
def _task_info_cached(path: str, mtime_ns: int, size: int) -> dict[str, dict]:
    try:
        records = json.loads(storage.read_text(path))
    except FileNotFoundError:
        raise BadInput("missing_file", f"{path}: task_info file not found", path) from None
    except ValueError as exc:  # invalid JSON or UTF-8 (storage failures raise StorageError instead)
        raise BadInput("bad_json", f"{path}: cannot read task_info ({exc})", path) from None
    if not isinstance(records, list):
        raise BadInput("bad_json", f"{path}: expected a list of episode records", path)
    return {str(r["episode_id"]): r for r in records if isinstance(r, dict) and "episode_id" in r}


def load_task_info(path: str) -> dict[str, dict]:
    """episode id -> task_info record (read-only; cached per process and file version, so a Ray worker
    parses a task's JSON once)."""
    v = file_version(path)
    if v is None:
        raise BadInput("missing_file", f"{path}: task_info file not found", path)
    return _task_info_cached(path, v[1], v[0])


def _open_h5(path: str, key: str) -> h5py.File:
    """The HDF5 file ``path``: opened in place when local, from memory after one GET when remote."""
    if file_size(path) is None:
        raise BadInput("missing_file", f"{path}: proprio_stats.h5 not found", path, key)
    src = io.BytesIO(storage.read_bytes(path)) if storage.is_remote(path) else path
    try:
        return h5py.File(src, "r")
    except OSError as exc:
        if storage.is_infrastructure(exc):
            raise
        raise BadInput("corrupt_hdf5", f"{path}: cannot open HDF5 ({exc})", path, key) from None


def _natural(s: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", s))


class AgibotReader:
    format: ClassVar[str] = "agibot"

    def __init__(self, spec: DatasetSpec):
        self.spec = spec
        self.opts: AgibotOptions = reader_options(spec, AgibotOptions)

    # --- listing --------------------------------------------------------------------------------------
    def list_units(self, source: str) -> list[str]:
        root = source_root(source)
        info_dir = storage.join(root, "task_info")
        local_dir = not storage.is_remote(info_dir) and os.path.isdir(info_dir)
        files = storage.list_files(info_dir) if local_dir or storage.is_remote(info_dir) else []
        if not files and not local_dir:  # on an object store a folder exists when something is in it
            raise BadInput(
                "missing_file", f"{info_dir}: no task_info folder (is {root} an AgiBot World root?)", info_dir
            )
        names = sorted((n for n in map(storage.basename, files) if fnmatch.fnmatchcase(n, "task_*.json")), key=_natural)
        units = []
        for name in names:
            task = name[len("task_") : -len(".json")]
            for ep in sorted(load_task_info(storage.join(info_dir, name)), key=_natural):
                units.append(f"{root}#{task}/{ep}")
        return units

    # --- reading --------------------------------------------------------------------------------------
    def read_unit(self, unit: str) -> Iterator[RawEpisode | BadInput]:
        root, sep, key = unit.rpartition("#")
        if not sep or key.count("/") != 1:
            raise BadInput("bad_unit", f"'{unit}' is not '<root>#<task>/<episode>'", unit)
        task, ep = key.split("/")
        info_path = inside_root(root, f"task_info/task_{task}.json", key)
        record = load_task_info(info_path).get(ep)
        if record is None:
            raise BadInput("missing_key", f"{info_path}: no record for episode {ep}", info_path, key)
        h5 = inside_root(root, f"proprio_stats/{task}/{ep}/proprio_stats.h5", key)
        states, actions, ts, filled = self._read_h5(h5, key)
        n = len(states)

        videos, fps = {}, None
        for cam in self.spec.cameras:
            uri = inside_root(root, f"observations/{task}/{ep}/{self.opts.video_dir}/{cam}{self.opts.video_ext}", key)
            size = file_size(uri)
            if size is None:
                raise BadInput("missing_file", f"{uri}: camera '{cam}' video not found", uri, key)
            if size == 0:
                raise BadInput("zero_byte", f"{uri}: camera '{cam}' video is empty", uri, key)
            if self.opts.check_videos:
                fps = self._check_video(uri, cam, n, key) or fps
            videos[cam] = video_ref(root, uri)

        labels = record.get("label_info") or record.get("lable_info") or {}
        segments = [
            dict(
                start_frame=int(s.get("start_frame", 0)),
                end_frame=int(s.get("end_frame", 0)),
                action_text=str(s.get("action_text", "")),
                skill=str(s.get("skill", "")),
            )
            for s in (labels.get("action_config") or [])
            if isinstance(s, dict)
        ]
        extra = dict(
            task_id=task,
            episode_id=ep,
            init_scene_text=str(record.get("init_scene_text", "")),
            segments=segments,
            action_filled=filled,
            state_layout=[p.model_dump(mode="json") for p in self.opts.state],
            action_layout=[p.model_dump(mode="json") for p in self.opts.action],
        )
        yield RawEpisode(
            dataset_id=self.spec.dataset_id,
            source_key=key,
            source_uri=h5,
            language=str(record.get("task_name", "")),
            timestamps=ts,
            states=states,
            actions=actions,
            is_terminal=True,
            videos=videos,
            fps=fps if fps and abs(fps - self.spec.control_hz) > 1e-3 else None,
            extra=extra,
        )

    def _check_video(self, uri: str, cam: str, n: int, key: str) -> float | None:
        try:
            info = video.probe(uri)
        except BadInput as exc:
            raise BadInput(exc.reason, exc.message, exc.path or uri, key) from None
        except Exception as exc:  # decoder errors of any kind: the file is unusable
            if storage.is_infrastructure(exc):
                raise  # could not be fetched: says nothing about the file
            raise BadInput("undecodable_video", f"{uri}: cannot probe camera '{cam}' ({exc})", uri, key) from None
        times = video.frame_times(uri)
        timing.check_video(uri, info, times, self.spec.timing, key, frames=(0, len(times)))
        if abs(int(info.num_frames) - n) > self.opts.max_frame_diff:
            raise BadInput(
                "length_mismatch",
                f"{uri}: camera '{cam}' has {info.num_frames} frames, proprio_stats has {n}",
                uri,
                key,
            )
        return float(info.fps) if info.fps else None

    def _read_h5(self, path: str, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
        with _open_h5(path, key) as f:

            def load(k: str) -> np.ndarray:
                if k not in f or not isinstance(f[k], h5py.Dataset):
                    raise BadInput("missing_key", f"{path}: HDF5 dataset '{k}' not found", path, key)
                return np.asarray(f[k][()])

            raw_state = {p.key: load(p.key) for p in self.opts.state}
            n = len(next(iter(raw_state.values())))
            for k, arr in raw_state.items():
                if len(arr) != n:
                    raise BadInput(
                        "length_mismatch",
                        f"{path}: '{k}' has {len(arr)} rows, '{self.opts.state[0].key}' has {n}",
                        path,
                        key,
                    )
            raw_action, filled = {}, {}
            for p in self.opts.action:
                if p.key not in raw_action:
                    raw_action[p.key], nfill = self._action_stream(f, load, p.key, n, path, key)
                    if nfill:
                        filled[p.key] = nfill
            ts = load(self.opts.timestamp_key)
            if len(ts) != n:
                raise BadInput(
                    "length_mismatch",
                    f"{path}: '{self.opts.timestamp_key}' has {len(ts)} rows, state has {n}",
                    path,
                    key,
                )
        for raws in (raw_state, raw_action):
            for k, arr in raws.items():
                if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                    i = int(np.argwhere(~np.isfinite(arr.reshape(n, -1)))[0][0])
                    raise BadInput("non_finite", f"{path}: NaN/Inf in '{k}' (first at frame {i})", path, key)
        seconds = timestamps_to_seconds(ts, self.opts.timestamp_unit)
        if n > 1 and not (np.diff(seconds) > 0).all():
            i = int(np.argmax(np.diff(seconds) <= 0)) + 1
            raise BadInput(
                "non_monotonic_time", f"{path}: '{self.opts.timestamp_key}' does not increase at frame {i}", path, key
            )
        states = self._assemble(self.opts.state, raw_state, n, path, key)
        actions = self._assemble(self.opts.action, raw_action, n, path, key)
        return states, actions, seconds, filled

    def _action_stream(self, f, load, k: str, n: int, path: str, key: str) -> tuple[np.ndarray, int]:
        """The action dataset ``k`` as [n, ...]: short streams are filled from state (see module doc)."""
        arr = load(k)
        if len(arr) == n:
            return arr, 0
        if len(arr) > n or self.opts.action_fill == "error":
            raise BadInput("length_mismatch", f"{path}: '{k}' has {len(arr)} rows, state has {n}", path, key)
        part_dir = k.rsplit("/", 1)[0]
        index_key = f"{part_dir}/index"
        index = np.asarray(f[index_key][()]).reshape(-1) if index_key in f else None
        if (index is None or len(index) == 0) and len(arr) > 0:
            if "action/joint/index" in f:  # "agibot lost end index": the joint stream's index stands in
                index = np.asarray(f["action/joint/index"][()]).reshape(-1)
            elif index is None:
                raise BadInput(
                    "missing_key", f"{path}: '{k}' has {len(arr)} of {n} rows and no '{index_key}'", path, key
                )
        index = np.zeros(0, np.int64) if index is None else index
        if len(index) != len(arr):
            raise BadInput(
                "length_mismatch", f"{path}: '{k}' has {len(arr)} rows but its index has {len(index)}", path, key
            )
        if len(index) and (index.min() < 0 or index.max() >= n):
            raise BadInput("length_mismatch", f"{path}: '{part_dir}/index' points outside 0..{n - 1}", path, key)
        state_key = "state/" + k.split("/", 1)[1]
        if state_key in f and len(f[state_key]) == n and f[state_key].shape[1:] == arr.shape[1:]:
            full = np.asarray(f[state_key][()], dtype=np.float64)
        else:
            full = np.zeros((n,) + arr.shape[1:], np.float64)
        full[index.astype(np.int64)] = arr
        return full, n - len(np.unique(index))

    @staticmethod
    def _assemble(parts: list[H5Part], raws: dict[str, np.ndarray], n: int, path: str, key: str) -> np.ndarray:
        cols = []
        for p in parts:
            arr = raws[p.key].astype(np.float64)
            if p.kind == "quat_xyzw":
                if arr.shape[-1] != 4:
                    raise BadInput(
                        "bad_shape",
                        f"{path}: '{p.key}' has shape {arr.shape}, expected [..., 4] quaternions",
                        path,
                        key,
                    )
                arr = quat_xyzw_to_euler(arr)
            arr = arr.reshape(n, -1)
            if p.cols is not None:
                a, b = p.cols
                if b > arr.shape[1] or a >= b:
                    raise BadInput(
                        "bad_shape",
                        f"{path}: '{p.key}' has {arr.shape[1]} values per frame, cannot take [{a}:{b}]",
                        path,
                        key,
                    )
                arr = arr[:, a:b]
            if p.kind == "gripper":
                o, c = p.open_closed
                arr = (arr - c) / (o - c)
            cols.append(arr)
        out = np.concatenate(cols, axis=1).astype(np.float32)
        if not np.isfinite(out).all():
            raise BadInput("non_finite", f"{path}: NaN/Inf after conversion (zero quaternion?)", path, key)
        return out
