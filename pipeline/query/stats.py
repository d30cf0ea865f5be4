"""Code statistics of a label set in one pass over its committed part files (pyarrow + numpy, threads).

``code_stats(root, label_set)`` -> :class:`CodeStats`: per dataset, the count of each code at each
token position ([n, K]) and the co-occurrence of codes at each pair of positions in the same label
([n, n, K, K], i < j). The same numbers as the SQL histogram over the ``label_codes`` view
(tests check both), computed without unnesting: each part's ``codes`` column is read as one flat int16
buffer (all labels of a set hold n codes, checked) and counted with ``np.bincount``.

Metrics: ``perplexity`` = exp(entropy in nats) of a code distribution (K when uniform, 1 when one code
is used); ``usage`` = fraction of the K codes used at least once; dead codes = never used.

Cache: each part's counts are kept in ``<root>/_cache/query/<set>/<dataset>/<part>.npz`` (the layout's
``cache.query``, written through pipeline.storage, so on an object store too), keyed by the part's size
and its unit's fingerprint and commit time from the marker: a part whose unit was redone (a relabel) is
counted again, a part whose unit is gone is simply not asked for. ``cache=False`` reads everything. A
root the cache cannot be written to (read-only) still counts, uncached.
"""

from __future__ import annotations

import io
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline import storage
from pipeline.fingerprint import fingerprint
from pipeline.query.manifests import codebook
from pipeline.query.sources import Part, Snapshot

log = logging.getLogger(__name__)
CACHE_VERSION = 2


@dataclass
class CodeStats:
    label_set: str
    n_codes: int  # K (the codebook size, or max code + 1)
    n_tok: int  # n
    counts: dict[str, np.ndarray] = field(default_factory=dict)  # dataset -> int64 [n, K]
    pairs: dict[str, np.ndarray] = field(default_factory=dict)  # dataset -> int64 [n, n, K, K] (i < j filled)
    labels: dict[str, int] = field(default_factory=dict)  # dataset -> number of labels

    @property
    def datasets(self) -> list[str]:
        return sorted(self.counts)

    def total(self) -> np.ndarray:
        """[n, K] over every dataset."""
        return sum(self.counts.values()) if self.counts else np.zeros((self.n_tok, self.n_codes), np.int64)

    def dead_codes(self, dataset_id: str | None = None) -> list[int]:
        c = self.total() if dataset_id is None else self.counts[dataset_id]
        return np.flatnonzero(c.sum(0) == 0).tolist()

    def cooccurrence(self, dataset_id: str | None = None) -> np.ndarray:
        """[K, K]: labels in which code a sits at an earlier position than code b, summed over position pairs."""
        ps = list(self.pairs.values()) if dataset_id is None else [self.pairs[dataset_id]]
        if not ps:
            return np.zeros((self.n_codes, self.n_codes), np.int64)
        return sum(p.sum(axis=(0, 1)) for p in ps)


def perplexity(counts: np.ndarray) -> float:
    c = np.asarray(counts, np.float64).ravel()
    n = c.sum()
    if n <= 0:
        return float("nan")
    p = c[c > 0] / n
    return float(np.exp(-(p * np.log(p)).sum()))


def usage(counts: np.ndarray) -> float:
    c = np.asarray(counts).ravel()
    return float((c > 0).mean()) if c.size else float("nan")


def label_parts(root: str, label_set: str, snapshot: Snapshot | None = None) -> dict[str, list[Part]]:
    """dataset -> the label set's committed parts."""
    out: dict[str, list[Part]] = {}
    for p in (snapshot or Snapshot(root)).parts("labels", label_set=label_set):
        out.setdefault(p.dataset_id, []).append(p)
    return out


# --------------------------------------------------------------------------------------------- one part
def _open(part: Part) -> pq.ParquetFile:
    fs, path = storage.filesystem(part.uri)
    return pq.ParquetFile(fs.open_input_file(path))


def _max_code(part: Part) -> int:
    """The largest code in a part from its row-group statistics (a full read when they are missing)."""

    def read() -> int:
        pf = _open(part)
        md, best = pf.metadata, -1
        leaf = next((j for j in range(md.num_columns) if md.schema.column(j).path.startswith("codes.")), None)
        for rg in range(md.num_row_groups):
            st = md.row_group(rg).column(leaf).statistics if leaf is not None else None
            if st is None or not st.has_min_max:
                col = pf.read(columns=["codes"])["codes"]
                m = pc.max(pc.list_flatten(col)).as_py() if len(col) else None
                return int(m) if m is not None else -1
            best = max(best, int(st.max))
        return best

    return storage.call("read", part.uri, read)


def _count_codes(uri: str, col: pa.ListArray, K: int, with_pairs: bool, pairs: np.ndarray | None):
    """Counts [n, K] of one row group's ``codes`` (and its position pairs added into ``pairs``)."""
    m = len(col)
    off = col.offsets.to_numpy()
    lens = np.diff(off)
    n = int(lens[0])
    if (lens != n).any():
        raise ValueError(f"{uri}: labels hold different numbers of codes ({sorted(set(lens.tolist()))[:5]})")
    v = col.values.to_numpy()[off[0] : off[-1]].reshape(m, n)
    if v.size and (v.min() < 0 or v.max() >= K):
        raise ValueError(f"{uri}: code {int(v.min()) if v.min() < 0 else int(v.max())} outside [0, {K})")
    key = v.astype(np.int32) + (np.arange(n, dtype=np.int32) * K)[None, :]
    counts = np.bincount(key.ravel(), minlength=n * K).reshape(n, K)
    if with_pairs and n > 1:
        pairs = np.zeros((n, n, K, K), np.int64) if pairs is None else pairs
        v32 = v.astype(np.int32)
        for i in range(n):
            for j in range(i + 1, n):
                pairs[i, j] += np.bincount((v32[:, i] * K + v32[:, j]), minlength=K * K).reshape(K, K)
    return n, counts, pairs


def _part_counts(part: Part, K: int, with_pairs: bool) -> tuple[np.ndarray, np.ndarray | None, int, int]:
    """(counts [n, K], pairs or None, rows, n) of one part; the whole read retried on storage failures."""

    def read():
        pf = _open(part)
        counts, pairs, rows, n = None, None, 0, -1
        for rg in range(pf.num_row_groups):
            col = pf.read_row_group(rg, columns=["codes"], use_threads=False)["codes"].combine_chunks()
            if len(col) == 0:
                continue
            n_rg, c, pairs = _count_codes(part.uri, col, K, with_pairs, pairs)
            if n >= 0 and n_rg != n:
                raise ValueError(f"{part.uri}: labels hold different numbers of codes ({n}, {n_rg})")
            n = n_rg
            counts = c if counts is None else counts + c
            rows += len(col)
        if counts is None:
            return np.zeros((0, K), np.int64), None, 0, 0
        return counts.astype(np.int64), pairs, rows, n

    return storage.call("read", part.uri, read)


# --------------------------------------------------------------------------------------------- the cache
class _PartCache:
    """Per-part counts under ``_cache/query`` (see the module doc)."""

    def __init__(self, snapshot: Snapshot, label_set: str, enabled: bool):
        self.snapshot, self.label_set, self.enabled = snapshot, label_set, enabled

    def _uri(self, part: Part) -> str:
        name = storage.basename(part.uri).removesuffix(".parquet")
        return self.snapshot.layout.query_cache(self.label_set, part.dataset_id, name)

    @staticmethod
    def _key(part: Part, K: int) -> str:
        return fingerprint(CACHE_VERSION, storage.basename(part.uri), part.size, part.stamp, K)

    def counts(self, part: Part, K: int, with_pairs: bool):
        if not self.enabled:
            return _part_counts(part, K, with_pairs)
        uri, key = self._uri(part), self._key(part, K)
        hit = self._read(uri, key, with_pairs)
        if hit is not None:
            return hit
        counts, pairs, rows, n = _part_counts(part, K, with_pairs)
        buf = io.BytesIO()
        np.savez(
            buf,
            key=np.array(key),
            counts=counts,
            rows=np.int64(rows),
            n=np.int64(n),
            **({"pairs": pairs} if pairs is not None else {}),
        )
        try:
            storage.write_bytes(uri, buf.getvalue())
        except (OSError, storage.StorageError) as exc:  # a read-only root: counting works, uncached
            log.warning("%s: query cache not written (%s); counting without it", uri, exc)
            self.enabled = False
        return counts, pairs, rows, n

    @staticmethod
    def _read(uri: str, key: str, with_pairs: bool):
        try:
            data = storage.read_bytes(uri)
        except FileNotFoundError:
            return None
        try:
            with np.load(io.BytesIO(data)) as z:
                if str(z["key"]) != key or (with_pairs and "pairs" not in z):
                    return None
                return z["counts"], (z["pairs"] if "pairs" in z else None), int(z["rows"]), int(z["n"])
        except (OSError, KeyError, ValueError):  # an entry of another version or a damaged one: recount
            return None


# --------------------------------------------------------------------------------------------- all parts
def code_stats(
    root: str,
    label_set: str,
    *,
    n_codes: int | None = None,
    with_pairs: bool = True,
    datasets: list[str] | None = None,
    threads: int | None = None,
    cache: bool = True,
    snapshot: Snapshot | None = None,
) -> CodeStats:
    """Counts per dataset x position x code (and co-occurrences) of a label set; see the module doc."""
    snap = snapshot or Snapshot(root)
    parts = label_parts(root, label_set, snap)
    if datasets is not None:
        parts = {d: f for d, f in parts.items() if d in set(datasets)}
    K = n_codes
    if K is None:
        cb = codebook(snap.root, label_set)
        K = int(cb.shape[0]) if cb is not None else None
    if K is None:  # no codebook in a manifest: the largest code + 1, from the Parquet statistics
        K = max((_max_code(p) for ps in parts.values() for p in ps), default=0) + 1
    jobs = [p for _, ps in sorted(parts.items()) for p in ps]
    store = _PartCache(snap, label_set, cache)
    with ThreadPoolExecutor(max_workers=threads or min(len(jobs) or 1, os.cpu_count() or 2)) as ex:
        results = list(ex.map(lambda p: (p.dataset_id, store.counts(p, K, with_pairs)), jobs))
    st = CodeStats(label_set, K, 0)
    for d, (c, p, rows, n) in results:
        if rows == 0:
            continue
        if st.n_tok and n != st.n_tok:
            raise ValueError(f"label set '{label_set}': {d} holds {n} codes per label, others {st.n_tok}")
        st.n_tok = n
        st.counts[d] = st.counts[d] + c if d in st.counts else c
        if p is not None:
            st.pairs[d] = st.pairs[d] + p if d in st.pairs else p
        st.labels[d] = st.labels.get(d, 0) + rows
    return st


def code_counts_table(root: str, label_sets: list[str] | None = None, snapshot: Snapshot | None = None) -> pa.Table:
    """(label_set, dataset_id, pos, code, n) for every label set, from :func:`code_stats` (cached per part)."""
    snap = snapshot or Snapshot(root)
    cols: dict[str, list] = {k: [] for k in ("label_set", "dataset_id", "pos", "code", "n")}
    for s in label_sets if label_sets is not None else snap.label_sets():
        st = code_stats(snap.root, s, with_pairs=False, snapshot=snap)
        for d in st.datasets:
            p, c = np.nonzero(st.counts[d])
            cols["label_set"] += [s] * len(p)
            cols["dataset_id"] += [d] * len(p)
            cols["pos"] += p.tolist()
            cols["code"] += c.tolist()
            cols["n"] += st.counts[d][p, c].tolist()
    return pa.table(
        {
            "label_set": pa.array(cols["label_set"], pa.string()),
            "dataset_id": pa.array(cols["dataset_id"], pa.string()),
            "pos": pa.array(cols["pos"], pa.int32()),
            "code": pa.array(cols["code"], pa.int16()),
            "n": pa.array(cols["n"], pa.int64()),
        }
    )
