"""Helpers for ingest tests on the loopback S3 server: upload a local fixture folder, compare two ingests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipeline import storage
from pipeline.store import EpisodeStore


def upload_tree(local: str | Path, uri: str) -> str:
    """Upload every file under ``local`` to ``uri`` (one ``storage.upload`` per file); returns ``uri``."""
    local = Path(local)
    for path in sorted(local.rglob("*")):
        if path.is_file():
            storage.upload(str(path), storage.join(uri, path.relative_to(local).as_posix()))
    return uri


def _swap(value: Any, prefixes: dict[str, str]) -> Any:
    if isinstance(value, str):
        for old, new in prefixes.items():
            value = value.replace(old, new)
        return value
    if isinstance(value, list):
        return [_swap(v, prefixes) for v in value]
    if isinstance(value, dict):
        return {k: _swap(v, prefixes) for k, v in value.items()}
    return value


def episode_rows(root: str, dataset: str, prefixes: dict[str, str]) -> list[dict[str, Any]]:
    """The committed episode rows, with every path prefix in ``prefixes`` (source folder, store root)
    replaced by its placeholder: what is left must not depend on where source and store live."""
    rows = EpisodeStore(root).episodes(dataset).to_pylist()
    for r in rows:
        r["extra_json"] = json.dumps(_swap(json.loads(r["extra_json"]), prefixes), sort_keys=True)
    return [_swap(r, prefixes) for r in rows]


def step_rows(root: str, dataset: str) -> list[dict[str, Any]]:
    t = EpisodeStore(root).steps(dataset)
    return sorted(t.to_pylist(), key=lambda r: (r["episode_id"], r["step_index"]))
