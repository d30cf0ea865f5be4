"""What a query reads: the committed part files of each table under a root, and pyarrow datasets over them.

    snap = Snapshot("s3://bucket/store")                  # or a local path: the same code
    snap.parts("labels", label_set="lam-v3")              # [Part(uri, size, unit, stamp, dataset_id, label_set)]
    snap.dataset("steps", dataset_id="bridge")            # a pyarrow Dataset over those files

Files come from the units' completion markers (:class:`pipeline.engine.UnitLedger`), never from a
directory listing: a part whose unit has no marker yet (being written, killed half-way, being redone) is
not read. A :class:`Snapshot` reads each scope's markers once, so every view of one connection sees the
same committed units. The datasets open the files through :func:`pipeline.storage.filesystem` (pyarrow's
own S3 client for ``s3://``): DuckDB and polars scan them as Arrow, so neither needs an extension or its
own object-store client.

Tables (the schema of each in ``schemas/``) and the scope whose markers list their files:

    labels    latent_label   labels/<set>/_units             pipeline.labeling.labelset's ``labels`` table, parts
                                                             under dataset_id=<id>/ (hive: the folder's
                                                             value fills dataset_id, and a dataset_id filter
                                                             skips other folders' files unopened)
    episodes  episode        episodes/<dataset>/_units       (pipeline.store.EpisodeStore)
    steps     step           episodes/<dataset>/_units
    quality   quality        quality/<dataset>/_units        the ``scores`` of pipeline.quality.results'
    segments  segment        quality/<dataset>/_units        decide pass; datasets with a completed run only
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import pyarrow.compute as pc
import pyarrow.dataset as pds

from pipeline import schema, storage
from pipeline.engine import UnitLedger
from pipeline.labeling import labelset
from pipeline.layout import StoreLayout
from pipeline.quality import results as quality_results
from pipeline.store import EpisodeStore

# view / table name -> schema id
TABLES: dict[str, str] = {
    "labels": "latent_label",
    "episodes": "episode",
    "steps": "step",
    "quality": "quality",
    "segments": "segment",
}
# the table under which each scope's markers list the files (the quality stage calls its scores "scores")
_LEDGER_TABLE = {
    "labels": labelset.LABELS,
    "episodes": "episodes",
    "steps": "steps",
    "quality": "scores",
    "segments": "segments",
}
_HIVE_KEY = "dataset_id="


def store_root(root: str | os.PathLike) -> str:
    """A root as the layout wants it: URIs as they are, local paths absolute."""
    r = os.fspath(root)
    return r.rstrip("/") if storage.is_remote(r) else os.path.abspath(r)


@dataclass(frozen=True)
class Part:
    """One committed part file."""

    uri: str
    size: int | None  # bytes, as the marker recorded it
    unit: str  # the unit id that owns it
    stamp: str  # the unit's fingerprint and commit time: changes whenever the unit is redone
    dataset_id: str
    label_set: str | None = None


def hive_dataset(uri: str) -> str | None:
    """``.../dataset_id=<id>/part-*.parquet`` -> ``<id>`` (None outside a hive folder)."""
    folder = storage.basename(storage.parent(uri))
    return folder[len(_HIVE_KEY) :] if folder.startswith(_HIVE_KEY) else None


class Snapshot:
    """The committed files under ``root`` at one moment (each scope's markers are read once)."""

    def __init__(self, root: str | os.PathLike):
        self.root = store_root(root)
        self.layout = StoreLayout(self.root)
        self._markers: dict[str, dict[str, dict[str, Any]]] = {}

    # ---- scopes
    def episode_datasets(self) -> list[str]:
        return EpisodeStore(self.root).datasets()

    def quality_datasets(self) -> list[str]:
        """Datasets whose quality run completed (pipeline.quality.results: its record is written last)."""
        return quality_results.datasets(self.root)

    def label_sets(self) -> list[str]:
        """The folders under ``<root>/labels`` (label sets; ``_``/``.`` names are not sets)."""
        return _visible(storage.list_dirs(self.layout.labels_root()))

    def _ledger(self, table: str, scope: str) -> UnitLedger:
        if table == "labels":
            return labelset.ledger(self.root, scope)
        if table in ("episodes", "steps"):
            return EpisodeStore(self.root).ledger(scope)
        return quality_results.decide_ledger(self.root, scope)

    def markers(self, ledger: UnitLedger) -> dict[str, dict[str, Any]]:
        if ledger.units_dir not in self._markers:
            self._markers[ledger.units_dir] = ledger.markers()
        return self._markers[ledger.units_dir]

    # ---- files
    def parts(self, table: str, dataset_id: str | None = None, label_set: str | None = None) -> list[Part]:
        """The committed parts of ``table`` (optionally one dataset; for labels optionally one label set)."""
        if table == "labels":
            sets = [label_set] if label_set is not None else self.label_sets()
            return [
                p
                for s in sets
                for p in self._scope_parts(table, s, label_set=s)
                if dataset_id is None or p.dataset_id == dataset_id
            ]
        return [p for d in self._datasets(table, dataset_id) for p in self._scope_parts(table, d)]

    def _datasets(self, table: str, dataset_id: str | None) -> list[str]:
        if table in ("episodes", "steps"):
            return [dataset_id] if dataset_id is not None else self.episode_datasets()
        if dataset_id is None:
            return self.quality_datasets()
        return [dataset_id] if quality_results.done_record(self.root, dataset_id) is not None else []

    def _scope_parts(self, table: str, scope: str, label_set: str | None = None) -> list[Part]:
        ledger = self._ledger(table, scope)
        ms = self.markers(ledger)
        out = []
        for uid in sorted(ms):
            m = ms[uid]
            entries = m.get("files", {}).get(_LEDGER_TABLE[table], [])
            stamp = f"{m.get('fingerprint', '')}@{m.get('committed_at', '')}"
            for uri, entry in zip(ledger.files(_LEDGER_TABLE[table], {uid: m}), entries):
                ds = hive_dataset(uri) if label_set is not None else scope
                if ds is None:
                    raise ValueError(f"{ledger.marker_uri(uid)}: label part {uri} is not in a {_HIVE_KEY}<id> folder")
                out.append(Part(uri, entry.get("size"), uid, stamp, ds, label_set))
        return out

    def dataset(self, table: str, dataset_id: str | None = None, label_set: str | None = None) -> pds.Dataset:
        return arrow_dataset(self.parts(table, dataset_id, label_set), TABLES[table])


def _visible(names: list[str]) -> list[str]:
    return [n for n in names if not n.startswith(("_", "."))]


def arrow_dataset(parts: list[Part], schema_id: str) -> pds.Dataset:
    """A pyarrow dataset over ``parts`` with the schema's columns in its order.

    A part written under an older minor schema version reads with the newer columns as NULL (as
    ``pipeline.schema.read``); a label part's folder names its dataset (and its label set), so a filter
    on either skips the other parts without opening them. Nothing is read here."""
    sch = schema.load(schema_id).arrow
    fmt = pds.ParquetFileFormat()
    if not parts:
        return pds.FileSystemDataset([], sch, fmt, storage.filesystem(".")[0])
    fs = storage.filesystem(parts[0].uri)[0]
    frags = []
    for p in parts:
        expr = None
        if p.label_set is not None:
            expr = (pc.field("dataset_id") == p.dataset_id) & (pc.field("label_set") == p.label_set)
        frags.append(
            fmt.make_fragment(storage.filesystem(p.uri)[1], filesystem=fs, partition_expression=expr, file_size=p.size)
        )
    return pds.FileSystemDataset(frags, sch, fmt, fs)
