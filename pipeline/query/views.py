"""Query every table under a root: DuckDB views for SQL, polars LazyFrames for Python (see docs/query.md).

    from pipeline.query import connect, open_labels
    con = connect("s3://bucket/store")                            # DuckDB, views below (or a local path)
    con.sql("SELECT dataset_id, count(*) FROM labels GROUP BY ALL").show()
    lf = open_labels("/data/store", "lam-v3")                     # polars LazyFrame
    lf.filter(pl.col("dataset_id") == "bridge").select("t", "codes").collect()

Views (one per table of docs/store.md), each over the table's committed part files
(:mod:`pipeline.query.sources`: a unit's files count once its marker is written, never from a listing):

    labels        schema latent_label   <root>/labels/<set>/dataset_id=<id>/part-<unit>.parquet
    label_codes   one row per (label, token position): label columns + pos (0-based) + code; on a local
                  root read from the parts' per-position columns code_0 ... (schema latent_label 1.1;
                  ``codes`` unnested where a part has none), on an object store ``codes`` unnested;
                  ``labels`` and :func:`open_labels` leave the code_j columns out
    episodes      schema episode        <root>/episodes/<id>/episodes/part-<unit>.parquet
    steps         schema step           <root>/episodes/<id>/steps/part-<unit>.parquet
    quality       schema quality        <root>/quality/<id>/scores/part-<unit>.parquet
    segments      schema segment        <root>/quality/<id>/segments/part-<unit>.parquet
    mixtures      one row per (mixture, dataset) of every <root>/mixtures/<name>/manifest.json
    mixture_shards  one row per shard (mixture, split, path, num_samples, bytes, sha256)
    mixture_stats   one row per (mixture, dataset, key in state|action): count, dim, mean, std, min, max, q01, q99
    label_sets    one row per <root>/labels/<set>/manifest.json (checkpoint, counts, codebook size)
    codebook      one row per (label_set, code): its vector (from the label manifest)
    code_counts   (only with ``connect(root, code_counts=True)``) label_set, dataset_id, pos, code, n:
                  the code histogram, counted per part and cached under <root>/_cache/query

Every view is fixed when ``connect`` is called: the units committed then (connect again to see later
ones). The Parquet views are pyarrow datasets opened with pipeline.storage's file systems, registered on
the connection: DuckDB scans them as Arrow, pushing projections and filters into pyarrow, so a root on
an object store needs no DuckDB extension. On a local root, ``labels`` and ``label_codes`` read the same
committed parts with DuckDB's own Parquet reader instead (on the code histogram 2x faster over the
list, 4x over the per-position columns: it hands the aggregation dictionary-encoded vectors; see
docs/decisions.md), with the same columns, types and rows. The connection is made with extension
autoloading and autoinstalling off (nothing is downloaded at run time). A part written under an older
minor schema version reads with the newer columns as NULL, as ``pipeline.schema.read`` does. A storage failure
during a scan is a :class:`pipeline.storage.StorageError` from :func:`run_sql` / :func:`sql` /
:func:`collect` (retried first), never an empty or short answer.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import schema, storage
from pipeline.errors import VillaxError
from pipeline.labeling.writer import CODE_COLUMNS
from pipeline.query.manifests import label_sets_table, mixture_tables
from pipeline.query.sources import TABLES, Part, Snapshot, store_root
from pipeline.query.stats import code_counts_table

# Never fetch or load an extension behind the user's back: the views need none (see the module doc).
DUCKDB_CONFIG = {"autoinstall_known_extensions": False, "autoload_known_extensions": False}
SIDE_VIEWS = ("mixtures", "mixture_shards", "mixture_stats", "label_sets", "codebook")


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


# --------------------------------------------------------------------------------------------- DuckDB
def connect(
    root: str | os.PathLike,
    *,
    database: str = ":memory:",
    threads: int | None = None,
    memory_limit: str | None = None,
    code_counts: bool = False,
) -> duckdb.DuckDBPyConnection:
    """A DuckDB connection with the views of this module over ``root`` (see the module doc).

    ``code_counts=True`` adds the table ``code_counts`` (label_set, dataset_id, pos, code, n): the code
    histogram of every label set, counted per part file and cached (``pipeline.query.stats``), so the
    histogram query costs milliseconds once the parts were counted.
    """
    snap = Snapshot(root)
    con = duckdb.connect(database, config=dict(DUCKDB_CONFIG))
    if threads:
        con.execute(f"SET threads = {int(threads)}")
    if memory_limit:
        con.execute(f"SET memory_limit = {_sql_str(memory_limit)}")
    for name in TABLES:
        con.register(f"_{name}_parts", snap.dataset(name))
        if name != "labels":
            con.execute(f"CREATE OR REPLACE VIEW {name} AS SELECT * FROM _{name}_parts")
    label_parts = snap.parts("labels")
    native = _native_labels(con, label_parts) if label_parts and not storage.is_remote(snap.root) else None
    con.execute(f"CREATE OR REPLACE VIEW _labels_all AS {native or 'SELECT * FROM _labels_parts'}")
    con.execute(f"CREATE OR REPLACE VIEW labels AS SELECT * EXCLUDE ({', '.join(CODE_COLUMNS)}) FROM _labels_all")
    con.execute(f"CREATE OR REPLACE VIEW label_codes AS {_label_codes_sql('_labels_all', native is not None)}")
    side = dict(zip(SIDE_VIEWS, (*mixture_tables(snap.root), *label_sets_table(snap.root, snap))))
    if code_counts:
        side["code_counts"] = code_counts_table(snap.root, snapshot=snap)
    for name, tbl in side.items():
        con.register(f"_{name}_arrow", tbl)
        con.execute(f"CREATE OR REPLACE VIEW {name} AS SELECT * FROM _{name}_arrow")
    return con


_LABEL_KEYS = "label_set, dataset_id, episode_id, segment_index, t, t_next, stride, phase"


def _label_codes_sql(src: str, per_position: bool) -> str:
    """``label_codes`` over the labels view ``src``: one row per (label, token position), the same rows and
    types either way.

    ``per_position`` (DuckDB's own reader, a local root): without unnesting where the part has the plain
    int16 columns ``code_j`` (schema latent_label 1.1), one branch per token position, NULL where the
    labels have no token j (a branch over an all-NULL column is skipped from the Parquet statistics);
    labels without them (parts of schema 1.0, or n above the columns) have code_0 NULL and are unnested
    from ``codes``. Otherwise (the Arrow dataset, an object store) ``codes`` unnested in one scan: there
    each branch would be a scan of its own, and every scan its own requests for the same files
    (measured on the loopback S3 server: 2.3x the time of one unnest)."""
    unnest = f"SELECT {_LABEL_KEYS}, unnest(range(len(codes))) AS pos, unnest(codes) AS code FROM {src}"
    if not per_position:
        return unnest
    per_pos = [
        f"SELECT {_LABEL_KEYS}, CAST({j} AS BIGINT) AS pos, {c} AS code FROM {src} WHERE {c} IS NOT NULL"
        for j, c in enumerate(CODE_COLUMNS)
    ]
    return "\nUNION ALL ".join([*per_pos, f"{unnest} WHERE {CODE_COLUMNS[0]} IS NULL"])


def _native_labels(con: duckdb.DuckDBPyConnection, parts: list[Part]) -> str | None:
    """SQL reading the committed label parts of a local root with DuckDB's own Parquet reader (the Arrow scan
    of ``_labels_parts`` decodes and groups 2-4x slower), as the Arrow dataset reads them: the schema's
    columns in its order and types, a column that a part lacks (an older minor version) NULL, dataset_id
    from the part's ``dataset_id=`` folder (a filter on it skips the other folders' files unopened).

    The parts are grouped by the columns their footers hold, one ``read_parquet`` per group. None when a
    footer cannot be read (a part gone or damaged): the Arrow dataset then reads the labels, so the
    query reports it as before."""
    sch = schema.load("latent_label").arrow
    types = dict((r[0], r[1]) for r in con.sql("DESCRIBE SELECT * FROM _labels_parts").fetchall())

    def present(p: Part) -> tuple[tuple[str, str], ...]:
        return tuple((f.name, str(f.type)) for f in pq.read_schema(p.uri) if f.name in sch.names)

    try:
        with ThreadPoolExecutor(max_workers=min(8, len(parts))) as ex:
            keys = list(ex.map(present, parts))
    except (OSError, pa.ArrowException):
        return None
    groups: dict[tuple[tuple[str, str], ...], list[str]] = {}
    for p, k in zip(parts, keys):
        groups.setdefault(k, []).append(p.uri)
    selects = []
    for key, uris in groups.items():
        have = {n for n, _ in key} | {"dataset_id"}
        cols = ", ".join(
            f"CAST({n} AS {types[n]}) AS {n}" if n in have else f"CAST(NULL AS {types[n]}) AS {n}" for n in sch.names
        )
        files = ", ".join(_sql_str(u) for u in uris)
        selects.append(
            f"SELECT {cols} FROM read_parquet([{files}], hive_partitioning = true, "
            "hive_types = {'dataset_id': VARCHAR}, union_by_name = false)"
        )
    return "\nUNION ALL ".join(selects)


def run_sql(con: duckdb.DuckDBPyConnection, query: str, root: str) -> pa.Table:
    """``query`` on ``con`` as an Arrow table. A storage failure while DuckDB scans the parts (the Arrow scan
    reports pyarrow's error inside a DuckDB error) is retried as pipeline.storage retries, then raises
    :class:`pipeline.storage.StorageError`: never an empty or partial answer, never a "query failed"."""

    def attempt() -> pa.Table:
        try:
            return to_arrow(con.sql(query))
        except duckdb.Error as exc:
            if storage.is_infrastructure(OSError(str(exc))):  # the one classification, on the message
                raise ConnectionError(str(exc)) from exc
            raise

    return storage.call("query", root, attempt)


def sql(root: str | os.PathLike, query: str, **connect_kw: Any) -> pa.Table:
    """Run one SQL statement over ``root``'s views; the result as an Arrow table."""
    con = connect(root, **connect_kw)
    try:
        return run_sql(con, query, store_root(root))
    finally:
        con.close()


def run_query(root: str, sql: str, threads: int | None = None) -> pa.Table:
    """The result of ``sql`` over ``root`` as an Arrow table; DuckDB errors become VillaxError (storage
    failures StorageError)."""
    con = connect(root, threads=threads)
    try:
        return run_sql(con, sql, root)
    except duckdb.Error as exc:
        names = con.sql("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()
        views = ", ".join(sorted(r[0] for r in names if not r[0].startswith("_")))
        first = str(exc).splitlines()[0]
        raise VillaxError(f"query failed: {type(exc).__name__}: {first} (views over {root}: {views})") from None
    finally:
        con.close()


def to_arrow(rel: duckdb.DuckDBPyRelation | None) -> pa.Table:
    """A DuckDB relation's result as one Arrow table (``.arrow()`` is a reader in DuckDB >= 1.4)."""
    if rel is None:
        return pa.table({})
    out = rel.to_arrow_table() if hasattr(rel, "to_arrow_table") else rel.arrow()
    return out.read_all() if isinstance(out, pa.RecordBatchReader) else out


# --------------------------------------------------------------------------------------------- polars
def collect(lf: pl.LazyFrame, root: str) -> pl.DataFrame:
    """``lf.collect()`` for frames over ``root``: a storage failure during the scan (pyarrow's OSError) is
    retried, then raised as :class:`pipeline.storage.StorageError` (a plain ``collect`` raises the OSError)."""
    return storage.call("read", root, lf.collect)


def _scan(
    root: str | os.PathLike, table: str, dataset_id: str | None = None, label_set: str | None = None
) -> pl.LazyFrame:
    return pl.scan_pyarrow_dataset(Snapshot(root).dataset(table, dataset_id, label_set))


def open_labels(root: str | os.PathLike, label_set: str | None = None, dataset_id: str | None = None) -> pl.LazyFrame:
    """Labels (schema latent_label) of one label set (all sets when None), optionally one dataset; without
    the per-position copies code_0 ... of ``codes`` (as the ``labels`` view)."""
    return _scan(root, "labels", dataset_id, label_set).drop(CODE_COLUMNS)


def open_episodes(root: str | os.PathLike, dataset_id: str | None = None) -> pl.LazyFrame:
    return _scan(root, "episodes", dataset_id)


def open_steps(root: str | os.PathLike, dataset_id: str | None = None) -> pl.LazyFrame:
    return _scan(root, "steps", dataset_id)


def open_quality(root: str | os.PathLike, dataset_id: str | None = None) -> pl.LazyFrame:
    return _scan(root, "quality", dataset_id)


def open_segments(root: str | os.PathLike, dataset_id: str | None = None) -> pl.LazyFrame:
    return _scan(root, "segments", dataset_id)


def open_label_codes(
    root: str | os.PathLike, label_set: str | None = None, dataset_id: str | None = None
) -> pl.LazyFrame:
    """One row per (label, token position): pos (0-based, UInt32) and code (Int16)."""
    lf = open_labels(root, label_set, dataset_id)
    return (
        lf.drop("code_vectors", "tokens", "checkpoint_hash", "unit")
        .with_columns(pos=pl.int_ranges(0, pl.col("codes").list.len(), dtype=pl.UInt32))
        .explode("codes", "pos")
        .rename({"codes": "code"})
    )


def open_mixtures(root: str | os.PathLike) -> pl.LazyFrame:
    return pl.from_arrow(mixture_tables(store_root(root))[0]).lazy()


def open_mixture_stats(root: str | os.PathLike) -> pl.LazyFrame:
    return pl.from_arrow(mixture_tables(store_root(root))[2]).lazy()


def open_codebook(root: str | os.PathLike, label_set: str | None = None) -> pl.LazyFrame:
    lf = pl.from_arrow(label_sets_table(store_root(root))[1]).lazy()
    return lf.filter(pl.col("label_set") == label_set) if label_set else lf
