"""ROS 2 MCAP robot logs -> RawEpisode, one unit (and one episode) per ``.mcap`` file.

Streams are picked by schema name, topics are configurable:

* cameras: ``sensor_msgs/msg/CompressedImage`` (JPEG/PNG, decoded with OpenCV) or ``sensor_msgs/msg/Image``
  (``rgb8``, ``bgr8``, ``mono8``); ``reader.cameras`` maps camera name -> topic. Without it, a dataset with
  one registry camera takes the file's only image topic.
* state: ``position`` of a ``sensor_msgs/msg/JointState`` topic (``reader.joint_state_topic``, or the only
  JointState topic that is not the action topic), in ``reader.joint_names`` order (default: the names of
  its first message; every message is reordered by name).
* action: with ``reader.action_topic`` (a JointState topic of commanded positions), its ``position``
  in the same joint order; otherwise the next-step state delta ``a[t] = s[t+1] - s[t]`` with
  ``a[T-1] = 0`` (``extra["action"]`` says which).

Alignment: every stream is stamped by ``reader.time_source`` (``header`` stamp, default, or MCAP
``log_time``) and must not go backwards in log order. The grid runs at the control rate (registry
``control_hz``, a number in ``reader.control_hz``, or ``infer``: 1 / median spacing of the first camera,
snapped to the nearest integer when within 2 %, recorded in ``RawEpisode.control_hz``) from the latest
first sample to the earliest last sample of all used streams (their overlap). Each grid point takes the
latest sample at or before it (nearest previous; with equal stamps the later message wins);
``reader.tolerance_s`` (default 0) lets a sample stamped up to that much after a grid time count as at it,
which absorbs stamp jitter when a camera runs at the control rate.
Resampling would hide a stream that jumps in time or runs slower than the grid (a grid point takes the
last sample before it), so each stream is checked over the span the grid uses: ``time_gap`` for a step
of more than ``timing.max_gap_periods`` median steps, ``rate_mismatch`` for a stream slower than the
grid (:mod:`pipeline.ingest.timing`). Only the image messages picked are decoded. ``language``: the
MCAP metadata record ``reader.language_metadata`` (``name.key``, default ``episode.language``), else
``reader.language``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
import pyarrow.fs as pafs
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from pydantic import BaseModel, ConfigDict, Field, field_validator

from pipeline import storage
from pipeline.errors import BadInput, ConfigError
from pipeline.ingest import timing
from pipeline.ingest.base import RawEpisode, file_size, inside_root, reader_options
from pipeline.registry import DatasetSpec

COMPRESSED = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
JOINT_STATE = "sensor_msgs/msg/JointState"
_IMAGE_SCHEMAS = (COMPRESSED, IMAGE)


class McapOptions(BaseModel):
    """``reader:`` options of an ``mcap`` dataset in the registry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cameras: dict[str, str] = Field(default_factory=dict)  # camera name -> image topic ({}: auto, one camera)
    joint_state_topic: str | None = None  # None: the only JointState topic
    joint_names: list[str] | None = None  # state order; None: names of the first message
    action_topic: str | None = None  # commanded JointState; None: next-step state delta
    time_source: Literal["header", "log_time"] = "header"
    control_hz: float | Literal["infer"] | None = None  # None: the registry's control_hz
    tolerance_s: float = Field(default=0.0, ge=0.0)  # a sample this much after a grid time counts as at it
    language_metadata: str = "episode.language"  # MCAP metadata "name.key" holding the instruction
    language: str = ""  # fallback instruction for every file

    @field_validator("control_hz")
    @classmethod
    def _positive(cls, v: Any) -> Any:
        if isinstance(v, float) and not v > 0:
            raise ValueError("must be > 0 or 'infer'")
        return v


@dataclass
class _Stream:
    topic: str
    schema: str
    stamps: list[int] = field(default_factory=list)
    payloads: list[Any] = field(default_factory=list)  # images: (fmt, h, w, step, bytes); joints: (names, pos)


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def decode_image(schema: str, payload: tuple) -> np.ndarray:
    """One CompressedImage / Image payload -> uint8 [H, W, 3] RGB. Raises ValueError if it cannot."""
    fmt, h, w, step, data = payload
    if schema == COMPRESSED:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot decode compressed image (format '{fmt}')")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    ch = {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(fmt)
    if ch is None:
        raise ValueError(f"unsupported Image encoding '{fmt}' (rgb8, bgr8, mono8 are)")
    buf = np.frombuffer(data, np.uint8)
    if step < w * ch or len(buf) < h * step:
        raise ValueError(f"Image data has {len(buf)} bytes, expected {h} x step {step} for {w}x{h} {fmt}")
    img = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if fmt == "bgr8":
        img = img[..., ::-1]
    elif fmt == "mono8":
        img = np.repeat(img, 3, axis=-1)
    return np.ascontiguousarray(img)


def infer_rate(stamps_ns: np.ndarray) -> float:
    """1 / median spacing, snapped to the nearest integer Hz when within 2 %."""
    dt = np.diff(stamps_ns.astype(np.int64))
    dt = dt[dt > 0]
    if len(dt) == 0:
        raise ValueError("fewer than two distinct stamps")
    hz = 1e9 / float(np.median(dt))
    return float(round(hz)) if round(hz) > 0 and abs(hz - round(hz)) <= 0.02 * hz else hz


def align_previous(stamps_ns: np.ndarray, grid_ns: np.ndarray, tolerance_ns: int = 0) -> np.ndarray:
    """Index of the latest sample stamped at or before each grid time (+ tolerance), never before sample 0."""
    return np.maximum(np.searchsorted(stamps_ns, grid_ns + tolerance_ns, side="right") - 1, 0)


class McapReader:
    format: ClassVar[str] = "mcap"

    def __init__(self, spec: DatasetSpec):
        self.spec = spec
        self.opts: McapOptions = reader_options(spec, McapOptions)
        if self.opts.cameras and set(self.opts.cameras) != set(spec.cameras) and spec.cameras:
            raise ConfigError(
                f"registry dataset '{spec.dataset_id}'",
                "reader.cameras",
                f"names {sorted(self.opts.cameras)} differ from the dataset's cameras {spec.cameras}",
            )

    def list_units(self, source: str) -> list[str]:
        src = source.rstrip("/") if storage.is_remote(source) else os.path.abspath(source)
        kind = storage.info(src).type
        if kind == pafs.FileType.File:
            return [f"{storage.parent(src)}#{storage.basename(src)}"]
        if kind != pafs.FileType.Directory:
            raise BadInput("missing_file", f"{src}: no such file or folder", src)
        if not storage.is_remote(src):  # as always locally: pathlib's walk (symlinked folders not followed)
            return [f"{src}#{p.relative_to(src).as_posix()}" for p in sorted(Path(src).rglob("*.mcap")) if p.is_file()]
        rels = [u[len(src) + 1 :] for u in storage.list_files(src, ".mcap", recursive=True)]
        return [f"{src}#{r}" for r in sorted(rels, key=lambda r: r.split("/"))]  # pathlib's order

    # --- reading --------------------------------------------------------------------------------------
    def read_unit(self, unit: str) -> Iterator[RawEpisode | BadInput]:
        root, sep, rel = unit.rpartition("#")
        if not sep:
            root, rel = os.path.dirname(unit), os.path.basename(unit)
        path = inside_root(root, rel, rel)
        size = file_size(path)
        if size is None:
            raise BadInput("missing_file", f"{path}: MCAP file not found", path, rel)
        if size == 0:
            raise BadInput("zero_byte", f"{path}: MCAP file is empty", path, rel)
        with storage.local_copy(path) as local:  # a remote log: one GET into the node's cache
            streams, language = self._scan(local, path, rel)
        o = self.opts
        cam_topics, joint_topic = self._topics(streams, path, rel)
        wanted = {joint_topic: (JOINT_STATE,), **{t: _IMAGE_SCHEMAS for t in cam_topics.values()}}
        if o.action_topic:
            wanted[o.action_topic] = (JOINT_STATE,)
        for topic, schemas in wanted.items():
            self._check_stream(streams, topic, schemas, path, rel)

        names = list(o.joint_names or streams[joint_topic].payloads[0][0] or [])
        state_src = self._joint_matrix(streams[joint_topic], names, path, rel)
        action_src = self._joint_matrix(streams[o.action_topic], names, path, rel) if o.action_topic else None

        stamps = {t: np.asarray(streams[t].stamps, np.int64) for t in wanted}
        first = next(iter(cam_topics.values()), joint_topic)
        grid, start, hz_out = self._grid(stamps, first, path, rel)
        self._check_rates(stamps, grid, hz_out, first, path, rel)
        tol = int(round(o.tolerance_s * 1e9))
        idx = {t: align_previous(st, grid, tol) for t, st in stamps.items()}

        states = state_src[idx[joint_topic]].astype(np.float32)
        if action_src is not None:
            actions = action_src[idx[o.action_topic]].astype(np.float32)
        else:
            actions = np.zeros_like(states)
            actions[:-1] = np.diff(state_src[idx[joint_topic]], axis=0).astype(np.float32)
        frames = {cam: self._frames(streams[t], idx[t], path, rel) for cam, t in cam_topics.items()}
        topics = {"state": joint_topic, "action": o.action_topic, **{f"camera.{c}": t for c, t in cam_topics.items()}}
        extra = dict(
            topics=topics,
            joint_names=names,
            time_source=o.time_source,
            action="command" if o.action_topic else "next_state_delta",
            grid_start_ns=int(start),
            message_counts={t: len(streams[t].stamps) for t in wanted},
        )
        yield RawEpisode(
            dataset_id=self.spec.dataset_id,
            source_key=rel,
            source_uri=path,
            language=language or o.language,
            timestamps=(grid - start).astype(np.float64) / 1e9,
            states=states,
            actions=actions,
            is_terminal=False,
            frames=frames,
            control_hz=hz_out,
            rate_source=self._rate_source(first),
            extra=extra,
        )

    def _rate_source(self, first: str) -> str:
        if self.opts.control_hz == "infer":
            return f"the rate inferred from '{first}'"
        return "reader.control_hz" if self.opts.control_hz is not None else ""

    def _check_rates(
        self, stamps: dict[str, np.ndarray], grid: np.ndarray, hz_out: float | None, first: str, path: str, rel: str
    ) -> None:
        """Each stream over the part the grid uses (from the sample at or before its start to its end): no
        jump in time, and no slower than the grid. Resampling hides both: a grid point inside a dropout
        takes the last sample before it, and a grid faster than a stream repeats its samples, so the
        episode would claim a rate its data does not have."""
        lim = self.spec.timing
        hz = hz_out or float(self.spec.control_hz)
        source = self._rate_source(first) or f"the registry's control_hz of '{self.spec.dataset_id}'"
        for topic, st in stamps.items():
            a = max(int(np.searchsorted(st, grid[0], side="right")) - 1, 0)
            b = int(np.searchsorted(st, grid[-1], side="right"))
            used = st[a:b].astype(np.float64) / 1e9
            what = f"topic '{topic}' {self.opts.time_source} stamps"
            timing.check_gaps(used, what, path, lim, rel)
            rate = timing.measured_rate(used)
            if rate is not None and lim.tolerance is not None and rate < hz * (1 - lim.tolerance):
                timing.check_agree(hz, f"the control grid ({source})", rate, f"{what} advance at", path, lim, rel)

    def _topics(self, streams: dict[str, _Stream], path: str, rel: str) -> tuple[dict[str, str], str]:
        """(camera -> image topic, joint-state topic): as configured, else the file's only candidates."""
        o = self.opts
        cam_topics = dict(o.cameras)
        if not cam_topics:
            image_topics = sorted(t for t, s in streams.items() if s.schema in _IMAGE_SCHEMAS)
            if len(self.spec.cameras) == 1 and len(image_topics) == 1:
                cam_topics = {self.spec.cameras[0]: image_topics[0]}
            elif self.spec.cameras:
                raise BadInput(
                    "missing_key",
                    f"{path}: cannot match cameras {self.spec.cameras} to image topics "
                    f"{image_topics}; set reader.cameras",
                    path,
                    rel,
                )
        joint_topic = o.joint_state_topic
        if joint_topic is None:
            cands = sorted(t for t, s in streams.items() if s.schema == JOINT_STATE and t != o.action_topic)
            if len(cands) != 1:
                raise BadInput(
                    "missing_key",
                    f"{path}: expected one {JOINT_STATE} topic, found {cands}; set reader.joint_state_topic",
                    path,
                    rel,
                )
            joint_topic = cands[0]
        return cam_topics, joint_topic

    def _check_stream(
        self, streams: dict[str, _Stream], topic: str, schemas: tuple[str, ...], path: str, rel: str
    ) -> None:
        """The topic exists with a wanted schema, has two or more messages, and its time moves forward."""
        o = self.opts
        if topic not in streams:
            raise BadInput(
                "missing_key",
                f"{path}: topic '{topic}' not found (topics with a supported schema: {sorted(streams)})",
                path,
                rel,
            )
        if streams[topic].schema not in schemas:
            raise BadInput(
                "wrong_schema",
                f"{path}: topic '{topic}' has schema {streams[topic].schema}, expected {' or '.join(schemas)}",
                path,
                rel,
            )
        s = streams[topic]
        if len(s.stamps) < 2:
            raise BadInput("too_short", f"{path}: topic '{topic}' has {len(s.stamps)} message(s)", path, rel)
        d = np.diff(np.asarray(s.stamps, np.int64))
        if (d < 0).any():
            i = int(np.argmax(d < 0)) + 1
            raise BadInput(
                "non_monotonic_time",
                f"{path}: topic '{topic}' {o.time_source} time goes back at message {i}",
                path,
                rel,
            )
        if s.stamps[-1] == s.stamps[0]:
            raise BadInput(
                "non_monotonic_time",
                f"{path}: topic '{topic}' {o.time_source} time never advances "
                "(unset header stamps? try time_source: log_time)",
                path,
                rel,
            )

    def _grid(
        self, stamps: dict[str, np.ndarray], first: str, path: str, rel: str
    ) -> tuple[np.ndarray, int, float | None]:
        """(grid times ns, grid start ns, the rate to record or None): the control-rate grid over the overlap
        of all streams (module docstring); ``first`` is the stream an ``infer`` rate is measured on."""
        o = self.opts
        if o.control_hz == "infer":
            try:
                hz = hz_out = infer_rate(stamps[first])
            except ValueError as exc:
                raise BadInput("too_short", f"{path}: cannot infer the rate from '{first}': {exc}", path, rel) from None
        elif o.control_hz is not None:
            hz = hz_out = float(o.control_hz)
        else:
            hz, hz_out = float(self.spec.control_hz), None
        start = max(int(s[0]) for s in stamps.values())
        end = min(int(s[-1]) for s in stamps.values())
        if end < start:
            raise BadInput("no_overlap", f"{path}: the streams {sorted(stamps)} do not overlap in time", path, rel)
        n = int(math.floor((end - start) * hz / 1e9 + 1e-9)) + 1
        grid = start + np.round(np.arange(n) * (1e9 / hz)).astype(np.int64)
        return grid[grid <= end], start, hz_out

    def _scan(self, local: str, path: str, rel: str) -> tuple[dict[str, _Stream], str]:
        """One pass over the local file ``local`` (a copy of ``path``): stamps and payloads of the supported
        schemas, plus the language metadata."""
        o = self.opts
        streams: dict[str, _Stream] = {}
        decoders: dict[int, Any] = {}  # channel id -> decoder, or None to skip the channel
        factory = DecoderFactory()
        md_name, _, md_key = o.language_metadata.partition(".")
        language = ""
        try:
            with open(local, "rb") as fh:
                reader = make_reader(fh)
                for schema, channel, message in reader.iter_messages(log_time_order=True):
                    if channel.id not in decoders:
                        name = schema.name if schema is not None else ""
                        if name in _IMAGE_SCHEMAS:
                            use = not o.cameras or channel.topic in o.cameras.values()
                        elif name == JOINT_STATE:
                            use = o.joint_state_topic is None or channel.topic in (o.joint_state_topic, o.action_topic)
                        else:
                            use = False  # other schemas are never decoded
                        decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema) if use else None
                    dec = decoders[channel.id]
                    if dec is None:
                        continue
                    name = schema.name
                    msg = dec(message.data)
                    s = streams.setdefault(channel.topic, _Stream(channel.topic, name))
                    s.stamps.append(_stamp_ns(msg) if o.time_source == "header" else int(message.log_time))
                    if name == JOINT_STATE:
                        s.payloads.append((tuple(msg.name), np.asarray(msg.position, np.float64)))
                    elif name == COMPRESSED:
                        s.payloads.append((msg.format, 0, 0, 0, msg.data))
                    else:
                        s.payloads.append((msg.encoding, int(msg.height), int(msg.width), int(msg.step), msg.data))
                fh.seek(0)
                for md in make_reader(fh).iter_metadata():
                    if md.name == md_name and md_key in md.metadata:
                        language = str(md.metadata[md_key])
        except BadInput:
            raise
        except Exception as exc:  # mcap/CDR errors of every kind, truncated files, bad magic, ...
            if storage.is_infrastructure(exc):
                raise  # the disk failed (EIO, ...), not the log
            raise BadInput(
                "corrupt_mcap", f"{path}: cannot read MCAP ({type(exc).__name__}: {exc})", path, rel
            ) from None
        return streams, language

    @staticmethod
    def _joint_matrix(s: _Stream, names: list[str], path: str, rel: str) -> np.ndarray:
        """JointState positions [N, J] in ``names`` order (by name when messages name their joints)."""
        rows = []
        for i, (msg_names, pos) in enumerate(s.payloads):
            if names and msg_names:
                lookup = {nm: j for j, nm in enumerate(msg_names)}
                missing = [nm for nm in names if nm not in lookup]
                if missing or len(pos) != len(msg_names):
                    raise BadInput(
                        "missing_key",
                        f"{path}: topic '{s.topic}' message {i} lacks joints {missing}"
                        if missing
                        else f"{path}: topic '{s.topic}' message {i}: {len(pos)} positions for {len(msg_names)} names",
                        path,
                        rel,
                    )
                pos = pos[[lookup[nm] for nm in names]]
            elif rows and len(pos) != len(rows[0]):
                raise BadInput(
                    "length_mismatch",
                    f"{path}: topic '{s.topic}' message {i} has {len(pos)} positions, expected {len(rows[0])}",
                    path,
                    rel,
                )
            rows.append(pos)
        mat = np.stack(rows) if rows else np.zeros((0, 0))
        if mat.size == 0:
            raise BadInput("missing_key", f"{path}: topic '{s.topic}' has no joint positions", path, rel)
        if not np.isfinite(mat).all():
            i = int(np.argwhere(~np.isfinite(mat))[0][0])
            raise BadInput("non_finite", f"{path}: NaN/Inf in topic '{s.topic}' position (message {i})", path, rel)
        return mat

    @staticmethod
    def _frames(s: _Stream, idx: np.ndarray, path: str, rel: str) -> np.ndarray:
        cache: dict[int, np.ndarray] = {}
        out = []
        for i in idx.tolist():
            if i not in cache:
                try:
                    cache[i] = decode_image(s.schema, s.payloads[i])
                except ValueError as exc:
                    raise BadInput("bad_encoding", f"{path}: topic '{s.topic}' message {i}: {exc}", path, rel) from None
                if out and cache[i].shape != out[0].shape:
                    raise BadInput(
                        "length_mismatch",
                        f"{path}: topic '{s.topic}' image size changes from "
                        f"{out[0].shape} to {cache[i].shape} at message {i}",
                        path,
                        rel,
                    )
            out.append(cache[i])
        return np.stack(out)
