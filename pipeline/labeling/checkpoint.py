"""The LAM checkpoint a label set is made with: a local folder or an object-store URI (``s3://.../final``).

``villax_models`` loads local folders only (it never imports ``pipeline``), so a remote checkpoint is
first copied to a local temporary folder with :func:`pipeline.storage.local_tree` and loaded from there.

Who loads it. The driver loads it once (:func:`load`: the hash, the manifest's identity, the config).
Every IDM actor loads it again itself, on whatever node Ray put it (:func:`local_folder` over a
:class:`CheckpointSource`): from the URI when the checkpoint is on an object store (every node reaches
it), or from the bytes the driver put in Ray's object store when it is a folder on the driver's disk
(no other node can read that folder). Actors check the hash of what they loaded against the driver's,
so a checkpoint rewritten during a run cannot mix two models in one label set.

The hash (``checkpoint.hash`` in the manifest) = sha256 over the bytes of ``model.safetensors``
followed by the canonical JSON (sorted keys, no spaces) of ``model_config.json``'s ``config``: the same
files give the same hash wherever they are stored.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray

from pipeline import storage
from pipeline.errors import VillaxError
from villax_models.lam import CheckpointError, LatentActionModel
from villax_models.lam.checkpoint import CONFIG_FILE, WEIGHTS_FILE, resolve_dir


def hash_folder(folder: str | Path) -> str:
    """The checkpoint hash of a local folder (or its ``lam/`` sub-folder, hub layout)."""
    d = resolve_dir(folder)
    h = hashlib.sha256()
    with open(d / WEIGHTS_FILE, "rb") as fh:
        for block in iter(lambda: fh.read(8 << 20), b""):
            h.update(block)
    cfg = json.loads((d / CONFIG_FILE).read_text()).get("config", {})
    h.update(json.dumps(cfg, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


def checkpoint_hash(uri: str | Path) -> str:
    """The checkpoint hash of a local folder or a URI (downloaded first)."""
    with storage.local_tree(str(uri)) as d:
        return hash_folder(d)


@dataclass
class LoadedCheckpoint:
    """A checkpoint as the driver loaded it."""

    uri: str  # as given
    path: str  # the folder holding model_config.json (the given one or its lam/), as a URI if remote
    hash: str
    meta: dict[str, Any]  # model_config.json
    model: LatentActionModel


def _fail(uri: str, local: str, exc: BaseException) -> VillaxError:
    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if local != uri:
        msg = msg.replace(local, uri.rstrip("/"))  # name the URI, not the temporary copy
    return VillaxError(f"checkpoint {uri}: does not load as a villa-X LAM: {msg}")


def load(uri: str) -> LoadedCheckpoint:
    """Load ``uri`` in this process. Storage failures raise :class:`~pipeline.storage.StorageError` (retried,
    loud); a folder that is missing or does not hold a villa-X LAM is one :class:`VillaxError` line."""
    try:
        with storage.local_tree(uri) as local:
            try:
                model = LatentActionModel.from_pretrained(local)
                d = resolve_dir(local)
                meta = json.loads((d / CONFIG_FILE).read_text())
                digest = hash_folder(d)
            except (CheckpointError, OSError, ValueError) as exc:
                raise _fail(uri, local, exc) from None
            rel = os.path.relpath(d, local)
    except FileNotFoundError as exc:  # a remote folder that does not exist (or is empty)
        raise _fail(uri, uri, exc) from None
    if storage.is_remote(uri):
        path = uri.rstrip("/") if rel == "." else storage.join(uri, rel)
    else:
        path = str(d)
    return LoadedCheckpoint(uri=uri, path=path, hash=digest, meta=meta, model=model)


@dataclass(frozen=True)
class CheckpointSource:
    """What an actor needs to load the checkpoint itself, on any node: the URI, or (for a folder on the
    driver's disk) a Ray object holding ``{file name: bytes}`` of the model files."""

    uri: str
    hash: str
    files: Any = None  # ray.ObjectRef | None

    @classmethod
    def for_actors(cls, ckpt: LoadedCheckpoint) -> CheckpointSource:
        if storage.is_remote(ckpt.uri):
            return cls(ckpt.uri, ckpt.hash)
        d = resolve_dir(ckpt.uri)
        files = {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}
        return cls(ckpt.uri, ckpt.hash, ray.put(files))


@contextlib.contextmanager
def local_folder(source: CheckpointSource | str) -> Iterator[str]:
    """A local folder holding the checkpoint for the duration of the block."""
    if isinstance(source, str) or source.files is None:
        with storage.local_tree(source if isinstance(source, str) else source.uri) as d:
            yield d
        return
    files: dict[str, bytes] = ray.get(source.files)
    with tempfile.TemporaryDirectory(prefix="villax-ckpt-") as d:
        for name, data in files.items():
            Path(d, name).write_bytes(data)
        yield d


def load_for_actor(source: CheckpointSource | str) -> LatentActionModel:
    """Load the model where this actor runs; with a :class:`CheckpointSource`, refuse other files than the driver's."""
    with local_folder(source) as d:
        model = LatentActionModel.from_pretrained(d)
        here = hash_folder(d) if isinstance(source, CheckpointSource) else None
    if here is not None and here != source.hash:
        raise VillaxError(
            f"checkpoint {source.uri}: changed during the run (hash {here[:12]}... on this worker, "
            f"{source.hash[:12]}... in the driver); rerun the job"
        )
    return model
