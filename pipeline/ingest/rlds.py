"""Reader for RLDS datasets stored as TFDS TFRecord shards (Open X-Embodiment, RAIL's bridge_dataset, ...).

Reads without TensorFlow: the TFRecord framing (length, masked CRC32C of the length, data, masked CRC32C
of the data) is parsed and checked by :mod:`pipeline.ingest.tfrecord`, each record (= one episode) is
parsed with tfds' ``ExampleParserNp`` and the features we need are decoded with the dataset's own feature connectors
(``decode_example_np``; images via OpenCV). Memory is bounded by one episode.

Units are shard files: ``list_units(<tfds version dir>)`` returns their absolute paths (or URIs, for a
source in an object store), sorted, all splits. A remote shard is fetched once into the node's bounded
cache (:func:`pipeline.storage.local_copy`) and read from there; the version dir's metadata is parsed
once per process and version of ``dataset_info.json`` + ``features.json`` (one LIST and a GET per metadata
file), so a unit costs a stat (a HEAD) of each of the two to know the parsed copy is current.
Per-dataset layout (state/action/gripper/language) comes from the registry's ``reader:`` options, see
:mod:`pipeline.ingest.rlds_standardize`.
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import json
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow.fs as pafs

from pipeline import storage
from pipeline.errors import BadInput, ConfigError
from pipeline.ingest.base import RawEpisode, file_size, file_version
from pipeline.ingest.rlds_standardize import (
    RldsOptions,
    build_vector,
    episode_language,
    parse_options,
    required_step_paths,
    resolve,
)
from pipeline.ingest.tfrecord import CorruptRecord, iter_tfrecord
from pipeline.registry import DatasetSpec

# --- the reader -------------------------------------------------------------------------------------


@dataclass
class _VersionDir:
    name: str
    features: Any  # tfds FeaturesDict
    parser: Any  # ExampleParserNp
    shards: dict[str, tuple[str, int | None]]  # file name -> (split, expected number of episodes)


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).decode("utf-8", errors="replace")
    if isinstance(v, np.ndarray):
        return [_json_safe(x) for x in v.tolist()] if v.dtype == object else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def _shard_names(meta: dict[str, Any], name: str) -> dict[str, tuple[str, int | None]]:
    """Shard file name -> (split, expected number of episodes), from dataset_info.json's splits."""
    suffix = meta.get("fileFormat", "tfrecord")
    shards: dict[str, tuple[str, int | None]] = {}
    for split in meta.get("splits", []):
        lengths = [int(x) for x in split.get("shardLengths", [])]
        template = split.get("filepathTemplate", "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}")
        for i, n in enumerate(lengths):
            fname = (
                template.replace("{DATASET}", name)
                .replace("{SPLIT}", split["name"])
                .replace("{FILEFORMAT}", suffix)
                .replace("{SHARD_X_OF_Y}", f"{i:05d}-of-{len(lengths):05d}")
                .replace("{SHARD_INDEX}", f"{i:05d}")
            )
            shards[fname] = (split["name"], n)
    return shards


@contextlib.contextmanager
def _tolerate_blocked_tensorflow():
    """tfds/etils take ``'tensorflow' in sys.modules`` to mean 'TF is loaded', so a caller that blocks TF
    with ``sys.modules['tensorflow'] = None`` breaks tfds' own import and feature construction. While
    those run, such a None entry is set aside (TF is never imported by them) and then put back."""
    blocked = "tensorflow" in sys.modules and sys.modules["tensorflow"] is None
    if blocked:
        del sys.modules["tensorflow"]
    try:
        yield
    finally:
        if blocked:
            sys.modules["tensorflow"] = None


with _tolerate_blocked_tensorflow():
    import tensorflow_datasets as tfds  # never imports TensorFlow here (tests/pipeline/ingest/test_rlds.py)
    from tensorflow_datasets.core import example_parser

_METADATA = ("dataset_info.json", "features.json")


def _is_version_dir(d: str) -> bool:
    names = {storage.basename(u) for u in storage.list_files(d)}
    return all(m in names for m in _METADATA)


def _subdirs(d: str) -> list[str]:
    """Folders directly under ``d`` (what pathlib's ``glob("*")`` matched: hidden ones too)."""
    return [storage.join(d, n) for n in storage.list_dirs(d)]


@contextlib.contextmanager
def _local_metadata(vdir: str, files: dict[str, int]) -> Iterator[str]:
    """A local folder holding the version dir's metadata (tfds reads features.json and label files from a
    path): the folder itself when local; for a remote one, its small .json/.txt files (one GET each)."""
    if not storage.is_remote(vdir):
        yield vdir
        return
    with tempfile.TemporaryDirectory(prefix="villax-tfds-") as d:
        for uri in files:
            name = storage.basename(uri)
            if name.endswith((".json", ".txt")):
                with open(os.path.join(d, name), "wb") as f:
                    f.write(storage.read_bytes(uri))
        yield d


@functools.lru_cache(maxsize=8)
def _load_version_dir(vdir: str, info_version: tuple[int, int], features_version: tuple[int, int]) -> _VersionDir:
    """The parsed metadata of a version dir, once per process and version of its two metadata files: an
    ingest unit builds its own reader, and parsing features.json costs ~20 ms per unit (measured)."""
    files = dict(storage.list_sizes(vdir))
    with _tolerate_blocked_tensorflow():
        try:
            meta = json.loads(storage.read_text(storage.join(vdir, "dataset_info.json")))
            with _local_metadata(vdir, files) as local:
                features = tfds.features.FeatureConnector.from_config(local)
            parser = example_parser.ExampleParserNp(features.get_serialized_info())
        except Exception as exc:  # noqa: BLE001 - any parse problem of the metadata
            if storage.is_infrastructure(exc):
                raise
            raise BadInput("bad_encoding", f"{vdir}: cannot read TFDS metadata: {exc}", path=vdir) from None
    name = meta.get("name") or storage.basename(storage.parent(vdir))
    return _VersionDir(name=name, features=features, parser=parser, shards=_shard_names(meta, name))


class RldsReader:
    """SourceReader for ``source_format: rlds``; see the module docstring."""

    format: ClassVar[str] = "rlds"

    def __init__(self, spec: DatasetSpec):
        self.spec = spec
        self.options: RldsOptions = parse_options(spec.dataset_id, spec.reader)
        unknown = sorted(set(self.options.image_keys) - set(spec.cameras))
        if unknown:
            raise ConfigError(
                "registry",
                f"{spec.dataset_id}.reader.image_keys",
                f"cameras {unknown} are not in the entry's cameras {spec.cameras}",
            )
        self._dirs: dict[str, _VersionDir] = {}

    def __getstate__(self) -> dict:  # tfds objects stay out of pickles (Ray); rebuilt on demand
        return {"spec": self.spec, "options": self.options, "_dirs": {}}

    # listing ------------------------------------------------------------------------------------
    def list_units(self, source: str) -> list[str]:
        root = source.rstrip("/") if storage.is_remote(source) else str(Path(source).expanduser().resolve())
        kind = storage.info(root).type
        if kind == pafs.FileType.NotFound:
            raise BadInput("missing_file", f"{root}: RLDS source does not exist", path=root)
        if kind != pafs.FileType.Directory:
            raise ConfigError(
                root,
                "source",
                "is a file, not a TFDS version directory (<name>/<version>/ with dataset_info.json + features.json)",
            )
        if _is_version_dir(root):
            vdir = root
        else:
            level1 = _subdirs(root)
            found = sorted(d for d in level1 + [s for d in level1 for s in _subdirs(d)] if _is_version_dir(d))
            if len(found) != 1:
                what = "no" if not found else f"{len(found)} ({', '.join(found[:5])})"
                raise ConfigError(
                    root,
                    "source",
                    f"holds {what} TFDS version directories "
                    "(<name>/<version>/ with dataset_info.json + features.json); point at exactly one",
                )
            vdir = found[0]
        info = self._version_dir(vdir)
        names = set(info.shards) | {
            n
            for n in map(storage.basename, storage.list_files(vdir))
            if fnmatch.fnmatchcase(n, f"{info.name}-*.tfrecord*")
        }
        return sorted(storage.join(vdir, n) for n in names)

    def _version_dir(self, vdir: str) -> _VersionDir:
        if vdir in self._dirs:
            return self._dirs[vdir]
        versions = []
        for f in _METADATA:
            v = file_version(storage.join(vdir, f))
            if v is None:
                uri = storage.join(vdir, f)
                raise BadInput("missing_file", f"{uri}: TFDS metadata file missing", path=uri)
            versions.append(v)
        info = _load_version_dir(vdir, *versions)
        self._dirs[vdir] = info
        return info

    # reading ------------------------------------------------------------------------------------
    def read_unit(self, unit: str) -> Iterator[RawEpisode | BadInput]:
        """The episodes of one shard: ``unit`` is fetched once (a remote shard into the node's cache)."""
        size = file_size(unit)
        if size is None:
            raise BadInput("missing_file", f"{unit}: RLDS shard not found", path=unit)
        if size == 0:
            raise BadInput("zero_byte", f"{unit}: RLDS shard is empty (0 bytes)", path=unit)
        name = storage.basename(unit)
        info = self._version_dir(storage.parent(unit))
        split, expected = info.shards.get(name, (None, None))
        if split is None:
            m = re.match(rf"^{re.escape(info.name)}-(.+?)\.[a-z_]+-\d+(-of-\d+)?$", name)
            split = m.group(1) if m else "train"
        self._check_features(info, unit)
        count = 0
        with storage.local_copy(unit) as local:
            try:
                for index, _, data in iter_tfrecord(local):
                    count += 1
                    yield self._episode(info, unit, split, index, data)
            except CorruptRecord as exc:
                yield BadInput(
                    "corrupt_tfrecord",
                    f"{unit}: {exc}; this episode and the rest of the shard are skipped",
                    path=unit,
                    episode=f"{split}/{name}#{exc.index}",
                )
                yield from self._lost(
                    unit, split, exc.index + 1, expected, f"follows the corrupt record at byte offset {exc.offset}"
                )
                return
        if expected is not None and count < expected:
            yield from self._lost(
                unit,
                split,
                count,
                expected,
                f"truncated shard: {count} of {expected} episodes (dataset_info.json) end at byte offset {size}",
            )

    @staticmethod
    def _lost(path: str, split: str, start: int, expected: int | None, why: str) -> Iterator[BadInput]:
        """One quarantine row per episode that dataset_info.json promises but that cannot be read."""
        for i in range(start, expected or 0):
            yield BadInput(
                "corrupt_tfrecord",
                f"{path}: record {i} not read: {why}",
                path=path,
                episode=f"{split}/{storage.basename(path)}#{i}",
            )

    def _check_features(self, info: _VersionDir, path: str) -> None:
        steps = info.features["steps"].feature
        obs = steps["observation"] if "observation" in steps.keys() else {}
        for cam in self.spec.cameras:
            key = self.options.image_keys.get(cam, cam)
            if key not in obs.keys():
                raise BadInput(
                    "missing_key",
                    f"{path}: camera '{cam}' -> observation/{key} not in features.json "
                    f"(observation keys: {sorted(obs.keys())})",
                    path=path,
                )

    def _episode(self, info: _VersionDir, path: str, split: str, index: int, data: bytes) -> RawEpisode | BadInput:
        key = f"{split}/{storage.basename(path)}#{index}"
        where = f"{path}#{index}"
        try:
            parsed = info.parser.parse_example(data)
        except Exception as exc:  # noqa: BLE001 - a record whose CRC is fine but whose proto is not
            return BadInput("bad_encoding", f"{where}: cannot parse tf.Example: {exc}", path=path, episode=key)
        try:
            return self._standardize(info, parsed, path, split, index, key, where)
        except BadInput as bad:
            bad.path, bad.episode = path, key
            return bad

    def _decode(self, feature: Any, values: Any, num_steps: int, where: str, name: str) -> np.ndarray:
        values = np.asarray(values)
        if len(values) != num_steps:
            raise BadInput("length_mismatch", f"{where}: '{name}' has {len(values)} steps, the episode {num_steps}")
        try:
            rows = [feature.decode_example_np(values[t]) for t in range(num_steps)]
        except Exception as exc:  # noqa: BLE001 - undecodable image bytes etc.
            raise BadInput("bad_encoding", f"{where}: cannot decode '{name}': {exc}") from None
        return np.stack(rows) if rows else values

    def _standardize(self, info, parsed, path, split, index, key, where) -> RawEpisode:
        opts, feats = self.options, info.features
        raw_steps, step_feats = parsed["steps"], feats["steps"].feature
        try:
            num_raw = len(np.asarray(resolve(raw_steps, "is_terminal")))
        except KeyError:
            raise BadInput("missing_key", f"{where}: step key 'is_terminal' not found") from None
        steps: dict[str, Any] = {}
        for p in sorted(required_step_paths(opts) | {"is_terminal"}):
            try:
                value, feature = resolve(raw_steps, p), resolve(step_feats, p)
            except KeyError:
                raise BadInput("missing_key", f"{where}: step key '{p}' not found") from None
            steps[p] = self._decode(feature, value, num_raw, where, p)
        is_terminal = bool(steps["is_terminal"][-1]) if num_raw else False
        cams: dict[str, np.ndarray] = {}
        for cam in self.spec.cameras:
            k = f"observation/{opts.image_keys.get(cam, cam)}"
            cams[cam] = self._decode(resolve(step_feats, k), resolve(raw_steps, k), num_raw, where, k)
        episode = {k: v for k, v in parsed.items() if k != "steps"}
        language = episode_language(opts, steps, episode, where)  # from all raw steps, before any drop
        keep = np.arange(num_raw)
        if opts.drop_first_step:
            keep = keep[1:]
            steps = {k: v[1:] for k, v in steps.items()}
            cams = {k: v[1:] for k, v in cams.items()}
        t = len(keep)
        if t == 0:
            raise BadInput("length_mismatch", f"{where}: no steps left ({num_raw} raw, after dropping)")
        states, _ = build_vector(opts.state, steps, t, where)
        actions, motion = build_vector(opts.action_parts, steps, t, where)
        if opts.drop_zero_action_steps and actions is not None and motion.any():
            moving = np.any(actions[:, motion] != 0, axis=1)
            keep, states, actions = keep[moving], None if states is None else states[moving], actions[moving]
            cams = {k: v[moving] for k, v in cams.items()}
        frames = {}
        for cam, arr in cams.items():
            if arr.dtype != np.uint8:
                raise BadInput("bad_encoding", f"{where}: camera '{cam}' is {arr.dtype}, not uint8 RGB")
            frames[cam] = np.repeat(arr, 3, axis=-1) if arr.shape[-1] == 1 else arr
        if len(keep) == 0:
            raise BadInput("length_mismatch", f"{where}: no steps left after drop_zero_action_steps")
        extra = {}
        for k, v in episode.items():
            try:
                extra[k] = feats[k].decode_example_np(v)
            except Exception:  # noqa: BLE001 - metadata stays best-effort
                extra[k] = v
        extra = _json_safe(extra)
        meta = extra.pop("episode_metadata", {})
        extra = {**(meta if isinstance(meta, dict) else {"episode_metadata": meta}), **extra}
        extra["rlds"] = {"raw_num_steps": int(num_raw), "dropped_steps": int(num_raw - len(keep)), "record": index}
        hz = float(self.spec.control_hz)
        return RawEpisode(
            dataset_id=self.spec.dataset_id,
            source_key=key,
            source_uri=f"{path}#{index}",
            split=split,
            language=language,
            timestamps=(keep - keep[0]).astype(np.float64) / hz,
            measured_time=False,  # RLDS steps carry no clock: gaps here are the steps this reader dropped
            states=states,
            actions=actions,
            is_terminal=is_terminal,
            frames=frames,
            extra=extra,
        )
