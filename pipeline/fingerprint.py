"""The one way to fingerprint: what a unit's, a node's or a file's outputs depend on, as a short hex string.

    fingerprint(spec.model_dump(), fmt, crf)      # sha256 of canonical JSON, 16 hex chars
    stable_id(f"{dataset_id}|{source_key}")       # sha1 of a text, 16 hex chars: ids that name files and rows
    code_version()                                 # hash of the package sources

Canonical JSON: keys sorted, no whitespace variations, anything not JSON-native via ``str``. Changing
either hash changes ids or fingerprints of stored data: ``stable_id`` names episodes and units on disk,
so its algorithm is part of the store format (docs/store.md).
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import pipeline
import schemas
import villax_models


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def fingerprint(*parts: Any, length: int = 16) -> str:
    """sha256 of the canonical JSON of ``parts``, first ``length`` hex characters."""
    return hashlib.sha256(canonical_json(list(parts)).encode()).hexdigest()[:length]


def stable_id(text: str, length: int = 16) -> str:
    """sha1 of ``text``, first ``length`` hex characters (episode ids, unit ids)."""
    return hashlib.sha1(text.encode()).hexdigest()[:length]


def bytes_digest(data: bytes, length: int = 16) -> str:
    return hashlib.sha256(data).hexdigest()[:length]


@lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the package sources: any code change reruns every node (safe rather than clever)."""
    h = hashlib.sha256()
    for pkg in (pipeline, villax_models, schemas):
        base = Path(pkg.__file__).parent
        for f in sorted(base.rglob("*")):
            if f.suffix in {".py", ".json", ".yaml"} and "__pycache__" not in f.parts:
                h.update(str(f.relative_to(base.parent)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]
