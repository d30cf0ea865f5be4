"""Query benchmark: a synthetic label table (default 50M rows, n=4 int16 codes) under a real root layout.

    .venv/bin/python benchmarks/query.py                         # 50M rows, 10 datasets, all sections
    .venv/bin/python benchmarks/query.py --sections hist --keep --json /tmp/bench/query.json
    .venv/bin/python benchmarks/query.py --rows 5e6 --keep       # smaller; keep the generated root
    .venv/bin/python benchmarks/query.py --sections reader       # only the ACT reader vs decode limit

The generated root is reused when its ``_bench.json`` matches (same rows, datasets, layout version), which
needs ``--keep`` on the run that made it (without it the root is removed at the end).

Sections (each engine reads the Parquet files itself, end to end; ``--repeat`` rounds interleave the
engines, so a load spike on the shared machine hits them alike, and each figure is an engine's best
round; the OS page cache is warm after the first round):

    hist     code histogram per dataset and token position (dataset_id, pos, code, n):
             sql                  what ``villax query --root ROOT SQL`` runs for the SQL a user types,
                                  SELECT dataset_id, pos, code, count(*) AS n FROM label_codes GROUP BY ALL:
                                  connect, query, the Arrow result; cold (no cache of the project's)
             sql_unnest_labels    the same histogram unnesting ``codes`` of the labels view (what
                                  label_codes did before the per-position columns of schema 1.1)
             sql_before           the label_codes view as it was: unnest over the Arrow dataset of the
                                  parts (DuckDB's Arrow scan, as before local roots had DuckDB's reader)
             polars               baseline: pl.scan_parquet over the files, explode the list + group_by
             polars_code_columns  polars over the stored per-position columns code_0 ... (informative)
             code_stats_cold      pipeline.query.stats.code_stats (pyarrow + numpy bincount per part)
             code_stats_cached    the same from the per-part counts in <root>/_cache/query
             duckdb_code_counts_cached  DuckDB over connect(code_counts=True) (that cache)
             pandas               baseline, vectorised: pyarrow read, numpy reshape of the flat code
                                  values, value_counts per position
             every result is checked equal to the SQL one
    join     a selective filter-join: the labels of one dataset whose code sequence equals a pattern,
             joined with their episode's language instruction (SQL through run_query as ``villax query``;
             polars scan_parquet; pandas vectorised); every result checked equal
    reader   pipeline.act.ActDataset samples/s on a small world with frames, vs the decode limit
             (pipeline.frames.read_episode_frames of the same single frames, nothing else); no goal

``--json PATH`` writes benchmarks/report.py's shape: ``hist_sql_cold_s`` (goal: at most 2.0 s, wall
clock), and informative: ``hist_sql_cold_cpu_s`` (the CPU seconds of that run, all threads: on the
shared 2-core machine the wall time depends on the other jobs, this much less), ``hist_sql_over_<engine>``
and ``join_sql_over_<engine>`` (the other engine's seconds over the SQL's), ``hist_code_stats_cold_s``,
``hist_code_stats_cold_over_pandas``, ``reader_over_decode_limit`` (ActDataset over the decode limit).
Each result line also carries ``cpu_seconds`` (the least of the rounds).

Disk: ~5.4 bytes/row (int16 codes, the list and the per-position columns; strings dictionary-encoded):
~0.27 GB for 50M.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from a checkout

from benchmarks.report import write_json
from pipeline import schema, storage
from pipeline.act import ActConfig, ActDataset, MixtureSampler
from pipeline.engine import Counts, UnitOutcome, WorkUnit, commit_unit
from pipeline.fixtures.video import _texture
from pipeline.frames import read_episode_frames
from pipeline.labeling import labelset
from pipeline.labeling.writer import code_columns
from pipeline.layout import StoreLayout
from pipeline.query import connect, run_query
from pipeline.query.stats import code_stats
from pipeline.store import EpisodeStore, unit_id_for
from tests.pipeline.query import factory as F

N_TOK, N_CODES, EP_LEN = 4, 32, 200
LABEL_SET = "bench"


# ----------------------------------------------------------------------------------------------- data
def generate(root: str, rows: int, datasets: int, chunk: int = 2_500_000, seed: int = 0) -> dict:
    """Write the label table (and a matching episodes table) under ``root``, each part committed by its
    unit's marker as the stages do; returns what was written."""

    def commit(ledger, key: str, table_name: str, tbl: pa.Table, uri: str, schema_id: str, **kw) -> None:
        def work(_: WorkUnit) -> UnitOutcome:
            schema.write(tbl, uri, schema_id, **kw)
            return UnitOutcome(files={table_name: [uri]}, counts=Counts(read=len(tbl), written=len(tbl)))

        commit_unit(ledger, work, WorkUnit(unit_id_for(key), key, "bench"))

    marker = os.path.join(root, "_bench.json")
    want = dict(rows=rows, datasets=datasets, chunk=chunk, seed=seed, n=N_TOK, K=N_CODES, ep_len=EP_LEN, v=5)
    if os.path.exists(marker) and json.loads(open(marker).read()).get("want") == want:
        return json.loads(open(marker).read())
    shutil.rmtree(root, ignore_errors=True)
    rng = np.random.default_rng(seed)
    t0 = time.monotonic()
    per_ds = [rows // datasets + (1 if i < rows % datasets else 0) for i in range(datasets)]
    ep_count = 0
    for d, n_ds in enumerate(per_ds):
        ds = f"ds{d:02d}"
        n_eps = -(-n_ds // EP_LEN)
        eids = np.array([f"{d:02d}{i:014x}" for i in range(n_eps)])
        ep_count += n_eps
        # codes: dataset-specific skew (a Zipf-like preference), so histograms differ between datasets
        p = 1.0 / (1 + (np.arange(N_CODES) + 3 * d) % N_CODES) ** 0.7
        p /= p.sum()
        for k, a in enumerate(range(0, n_ds, chunk)):
            m = min(chunk, n_ds - a)
            g = np.arange(a, a + m)
            codes = rng.choice(N_CODES, size=(m, N_TOK), p=p).astype(np.int16)
            t = (g % EP_LEN).astype(np.int64)

            def constant(value: str, m: int = m) -> pa.Array:  # one dictionary-encoded value, m times
                return pa.DictionaryArray.from_arrays(np.zeros(m, np.int8), pa.array([value])).cast(pa.string())

            tbl = pa.table(
                {
                    "label_set": constant(LABEL_SET),
                    "dataset_id": constant(ds),
                    "episode_id": pa.array(eids).take(pa.array(g // EP_LEN)),
                    "segment_index": pa.array(np.zeros(m, np.int32)),
                    "t": pa.array(t),
                    "t_next": pa.array(t + 3),
                    "stride": pa.array(np.full(m, 3, np.int32)),
                    "phase": pa.array((t % 3).astype(np.int32)),
                    "codes": pa.ListArray.from_arrays(
                        pa.array(np.arange(0, m * N_TOK + 1, N_TOK, dtype=np.int32)), pa.array(codes.ravel())
                    ),
                    "checkpoint_hash": constant("bench"),
                    "unit": constant(f"{ds}/{k}"),
                    **code_columns(codes.ravel(), N_TOK),  # as pipeline.labeling.writer writes them
                }
            )
            uri = StoreLayout(root).label_part(LABEL_SET, ds, unit_id_for(f"{ds}/{k}"))
            commit(
                labelset.ledger(root, LABEL_SET),
                f"{ds}/{k}",
                labelset.LABELS,
                tbl,
                uri,
                "latent_label",
                use_dictionary=True,
            )
        n = len(eids)
        ep = pa.table(
            {
                "dataset_id": pa.array([ds] * n),
                "episode_id": pa.array(eids),
                "dataset_index": pa.array(np.full(n, d, np.int32)),
                "kind": pa.array(["robot"] * n),
                "source_uri": pa.array([f"mem://{ds}/{e}" for e in eids]),
                "source_key": pa.array(eids),
                "split": pa.array(["train"] * n),
                "num_steps": pa.array(np.full(n, EP_LEN + 3)),
                "control_hz": pa.array(np.full(n, 10.0)),
                "fps": pa.array(np.full(n, 10.0)),
                "language": pa.array([f"task {i % 997} of {ds}" for i in range(n)]),
                "cameras": pa.array([["image"]] * n),
                "has_state": pa.array([True] * n),
                "has_action": pa.array([True] * n),
                "state_dim": pa.array(np.full(n, 7, np.int32)),
                "action_dim": pa.array(np.full(n, 7, np.int32)),
                "is_terminal": pa.array([True] * n),
                "videos": pa.array([[]] * n, schema.load("episode").arrow.field("videos").type),
                "extra_json": pa.array(["{}"] * n),
                "ingest_unit": pa.array([f"{ds}/u"] * n),
                "ingest_version": pa.array(["bench"] * n),
            }
        )
        store = EpisodeStore(root)
        commit(store.ledger(ds), ds, "episodes", ep, store.part_uri(ds, "episodes", ds), "episode")
    # the label-set manifest (pipeline.labeling.manifest layout): the codebook fixes K = 32
    book = np.random.default_rng(1).normal(size=(N_CODES, 8)).astype(np.float32)
    storage.write_text(
        StoreLayout(root).label_manifest(LABEL_SET),
        json.dumps(
            dict(
                manifest_version=1,
                label_set=LABEL_SET,
                mode="exact",
                checkpoint=dict(path="", hash="bench"),
                n_tokens=N_TOK,
                code_dim=8,
                codebook=dict(n_codes=N_CODES, dim=8, vectors=book.tolist()),
                datasets={f"ds{d:02d}": dict(labeled=n) for d, n in enumerate(per_ds)},
            )
        ),
    )
    info = dict(
        want=want,
        generate_s=round(time.monotonic() - t0, 1),
        episodes=ep_count,
        bytes=sum(f.stat().st_size for f in Path(root).rglob("*.parquet")),
    )
    storage.write_text(marker, json.dumps(info))
    return info


# ----------------------------------------------------------------------------------------------- timing
HIST_SQL = "SELECT dataset_id, pos, code, count(*) AS n FROM label_codes GROUP BY ALL"
# the same histogram unnesting the stored list of the labels view (what label_codes was before the
# per-position columns of schema latent_label 1.1)
HIST_SQL_UNNEST = """SELECT dataset_id, pos, code, count(*) AS n
    FROM (SELECT dataset_id, unnest(range(len(codes))) AS pos, unnest(codes) AS code FROM labels) GROUP BY ALL"""


# the label_codes view before schema latent_label 1.1, on the Arrow dataset every view used to read
# (still registered on the connection as _labels_parts): the "before" of this benchmark's figures
HIST_SQL_BEFORE = """SELECT dataset_id, pos, code, count(*) AS n
    FROM (SELECT dataset_id, unnest(range(len(codes))) AS pos, unnest(codes) AS code FROM _labels_parts) GROUP BY ALL"""


def interleaved(engines: dict, repeat: int) -> dict[str, tuple[float, object, float]]:
    """``repeat`` rounds, every engine once per round (so a load spike on the shared machine hits all of
    them alike); per engine the best wall time, its result and the least CPU time (this process, all
    threads: what the engine needs of the cores, whatever else the machine runs)."""
    best: dict[str, tuple[float, object, float]] = {}
    for _ in range(repeat):
        for name, fn in engines.items():
            c, t = _cpu(), time.perf_counter()
            out = fn()
            s, cpu = time.perf_counter() - t, _cpu() - c
            if name not in best:
                best[name] = (s, out, cpu)
            else:
                best[name] = (min(s, best[name][0]), out, min(cpu, best[name][2]))
    return best


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def best_of(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def label_files(root: str, ds: str = "*") -> list[str]:
    """The label parts as a pandas / polars user finds them (a glob; the benchmark's units are all committed)."""
    return sorted(glob.glob(f"{root}/labels/{LABEL_SET}/dataset_id={ds}/part-*.parquet"))


def hist_sql(root: str):
    """What ``villax query --root ROOT HIST_SQL`` runs: connect (the views over the committed parts), the
    query, the result as Arrow. Nothing cached by the project (no code_counts)."""

    def run():
        return run_query(root, HIST_SQL).to_pylist()

    return run


def hist_sql_unnest(root: str):
    def run():
        return run_query(root, HIST_SQL_UNNEST).to_pylist()

    return run


def hist_sql_before(root: str):
    def run():
        return run_query(root, HIST_SQL_BEFORE).to_pylist()

    return run


def hist_polars(root: str):
    """polars as its users write it: scan_parquet over the files, explode the list with its positions."""
    files = label_files(root)

    def run():
        return (
            pl.scan_parquet(files)
            .select("dataset_id", "codes")
            .with_columns(pos=pl.int_ranges(0, pl.col("codes").list.len(), dtype=pl.UInt8))
            .explode("codes", "pos")
            .group_by("dataset_id", "pos", "codes")
            .len()
            .collect()
        )

    return run


def hist_polars_code_columns(root: str):
    """polars over the stored per-position columns code_0 ... (schema 1.1): one group_by per position."""
    files = label_files(root)

    def run():
        lf = pl.scan_parquet(files)
        return pl.concat(
            [
                lf.group_by("dataset_id", pl.lit(j, pl.UInt8).alias("pos"), pl.col(f"code_{j}").alias("code")).len()
                for j in range(N_TOK)
            ]
        ).collect()

    return run


def hist_stats_cold(root: str):
    return hist_stats(root, cache=False)


def hist_stats(root: str, cache: bool = True):
    def run():
        st = code_stats(root, LABEL_SET, n_codes=N_CODES, with_pairs=False, cache=cache)
        return [
            (d, p, c, int(st.counts[d][p, c]))
            for d in st.datasets
            for p in range(st.n_tok)
            for c in range(st.n_codes)
            if st.counts[d][p, c]
        ]

    return run


def hist_duckdb_counts(root: str):
    """DuckDB over the code_counts table (connect(code_counts=True)): per-part counts from the cache."""

    def run():
        con = connect(root, code_counts=True)
        return con.sql("SELECT dataset_id, pos, code, sum(n) FROM code_counts GROUP BY ALL").fetchall()

    return run


def hist_pandas(root: str):
    """pandas vectorised: pyarrow reads dataset_id (as a dictionary: a categorical) and the codes, whose flat
    values numpy reshapes to [labels, n]; a groupby per position (the fastest of the pandas forms tried
    here: value_counts per position, a long frame with groupby or value_counts over three keys, or file by
    file, took longer)."""
    files = label_files(root)

    def run():
        t = pq.read_table(files, columns=["dataset_id", "codes"], read_dictionary=["dataset_id"], partitioning=None)
        ds = t["dataset_id"].combine_chunks()
        codes = t["codes"].combine_chunks()
        df = pd.DataFrame(codes.values.to_numpy().reshape(len(codes), N_TOK), columns=[f"c{p}" for p in range(N_TOK)])
        df["dataset_id"] = pd.Categorical.from_codes(ds.indices.to_numpy(), ds.dictionary.to_pylist())
        return pd.concat(
            {p: df.groupby(["dataset_id", f"c{p}"], observed=True).size() for p in range(N_TOK)}, names=["pos"]
        )

    return run


def as_hist(res) -> dict[tuple[str, int, int], int]:
    """Any engine's histogram as {(dataset_id, pos, code): n}."""
    if isinstance(res, pl.DataFrame):  # columns dataset_id, pos, code (or codes), len
        return {(d, int(p), int(c)): int(n) for d, p, c, n in res.iter_rows()}
    if isinstance(res, pd.Series):  # index pos, dataset_id, code
        return {(d, int(p), int(c)): int(n) for (p, d, c), n in res.items()}
    if res and isinstance(res[0], dict):
        return {(r["dataset_id"], int(r["pos"]), int(r["code"])): int(r["n"]) for r in res}
    return {(d, int(p), int(c)): int(n) for d, p, c, n in res}


def join_pattern(root: str) -> tuple[str, list[int]]:
    """The most frequent full code sequence of ds03 (so the result is non-empty and selective)."""
    g = f"{root}/labels/{LABEL_SET}/dataset_id=ds03/*.parquet"
    sql = f"SELECT codes, count(*) n FROM read_parquet('{g}') GROUP BY ALL ORDER BY n DESC LIMIT 1"
    row = duckdb.connect().sql(sql).fetchall()[0]
    return "ds03", [int(c) for c in row[0]]


def join_sql(root: str, ds: str, pattern: list[int]):
    q = f"""SELECT l.episode_id, l.t, e.language FROM labels l JOIN episodes e USING (dataset_id, episode_id)
            WHERE l.dataset_id = '{ds}' AND l.codes = {pattern}::SMALLINT[]"""

    def run():
        return run_query(root, q).to_pylist()

    return run


def join_polars(root: str, ds: str, pattern: list[int]):
    files = label_files(root, ds)
    eps = sorted(glob.glob(f"{root}/episodes/{ds}/episodes/part-*.parquet"))

    def run():
        lab = pl.scan_parquet(files).filter(pl.col("codes") == pl.lit(pattern, dtype=pl.List(pl.Int16)))
        return (
            lab.join(
                pl.scan_parquet(eps).select("dataset_id", "episode_id", "language"), on=["dataset_id", "episode_id"]
            )
            .select("episode_id", "t", "language")
            .collect()
        )

    return run


def join_pandas(root: str, ds: str, pattern: list[int]):
    """pandas vectorised: the codes compared as a [labels, n] array, then a merge with the episodes."""
    files = label_files(root, ds)
    eps = f"{root}/episodes/{ds}/episodes"

    def run():
        t = pq.read_table(files, columns=["dataset_id", "episode_id", "t", "codes"], partitioning=None)
        codes = t["codes"].combine_chunks()
        hit = (codes.values.to_numpy().reshape(len(codes), N_TOK) == np.asarray(pattern, np.int16)).all(1)
        lab = t.drop_columns(["codes"]).filter(pa.array(hit)).to_pandas()
        ep = pd.read_parquet(eps, columns=["dataset_id", "episode_id", "language"])
        return lab.merge(ep, on=["dataset_id", "episode_id"])[["episode_id", "t", "language"]]

    return run


def bench_queries(root: str, sections: list[str], repeat: int, skip_pandas: bool) -> list[dict]:
    out = []
    if "hist" in sections:
        shutil.rmtree(os.path.join(root, "_cache"), ignore_errors=True)  # cold: nothing counted yet
        engines = dict(
            sql=hist_sql(root),
            sql_unnest_labels=hist_sql_unnest(root),
            sql_before=hist_sql_before(root),
            polars=hist_polars(root),
            polars_code_columns=hist_polars_code_columns(root),
            code_stats_cold=hist_stats_cold(root),
            code_stats_cached=hist_stats(root),
            duckdb_code_counts_cached=hist_duckdb_counts(root),
        )
        if not skip_pandas:
            engines["pandas"] = hist_pandas(root)
        engines["code_stats_cached"]()  # fill the per-part cache; the timed runs of the *_cached read it
        best = interleaved(engines, repeat)
        ref = as_hist(best["sql"][1])
        for name, (s, res, cpu) in best.items():
            assert as_hist(res) == ref, f"{name} histogram differs from the SQL one"
            out.append(
                dict(
                    section="hist",
                    engine=name,
                    seconds=round(s, 3),
                    cpu_seconds=round(cpu, 3),
                    groups=len(ref),
                    rows_counted=sum(ref.values()) // N_TOK,
                )
            )
    if "join" in sections:
        ds, pattern = join_pattern(root)
        engines = dict(sql=join_sql(root, ds, pattern), polars=join_polars(root, ds, pattern))
        if not skip_pandas:
            engines["pandas"] = join_pandas(root, ds, pattern)
        best = interleaved(engines, repeat)
        ref = sorted((r["episode_id"], r["t"], r["language"]) for r in best["sql"][1])
        for name, (s, res, cpu) in best.items():
            rows = (
                ref
                if name == "sql"
                else sorted(
                    res.iter_rows() if isinstance(res, pl.DataFrame) else res.itertuples(index=False, name=None)
                )
            )
            assert [tuple(r) for r in rows] == ref, f"{name} join differs from the SQL one"
            out.append(
                dict(
                    section="join",
                    engine=name,
                    seconds=round(s, 3),
                    cpu_seconds=round(cpu, 3),
                    rows=len(ref),
                    pattern=pattern,
                    dataset=ds,
                )
            )
    return out


# ----------------------------------------------------------------------------------------------- reader
def bench_reader(workdir: str, samples: int, size: int) -> list[dict]:
    """ACT reader samples/s vs decoding the same frames alone, on a small world with real MP4s.

    World: bridge (1 camera), jaco_play (primary + wrist), demo_ego (human), 4 episodes of 150 steps
    each, ``size`` x ``size`` textured frames (a rolling 1/f texture, so H.264 has real work), labels
    v1, a mixture over the three. The decode limit decodes exactly the frames the reader decodes
    (pipeline.frames.read_episode_frames: primary, and wrist where present) for the same samples.
    """
    root = os.path.join(workdir, "reader-root")
    shutil.rmtree(root, ignore_errors=True)
    n = 150
    spec = [
        F.DsSpec("bridge", [n] * 4, 3, 2, ("image",), [[(0, n)]] * 4),
        F.DsSpec("jaco_play", [n] * 4, 4, 3, ("image", "image_wrist"), [[(0, n)]] * 4),
        F.DsSpec("demo_ego", [n] * 4, 0, 0, ("ego",), [[(0, n)]] * 4),
    ]
    base = F.frames_for
    tex = _texture(np.random.default_rng(0), 2 * size, 2 * size)

    def textured(dataset_id, ep, m, wrist=False):
        f = base(dataset_id, ep, m, wrist)
        for i in range(m):
            f[i] = (0.5 * f[i] + 0.5 * np.roll(tex, (2 * i, 3 * i + 7 * ep), (0, 1))[:size, :size]).astype(np.uint8)
        return f

    old_size, F.SIZE, F.frames_for = F.SIZE, (size, size), textured
    try:
        world = F.make_world(root, spec)
    finally:
        F.SIZE, F.frames_for = old_size, base
    F.label_world(world, "v1")
    F.build_mixture(root, "mix", [dict(dataset_id=d, weight=1) for d in ("bridge", "jaco_play", "demo_ego")])
    ds = ActDataset.pretrain(root, "mix", "v1", config=ActConfig(image_size=None))
    idx = list(MixtureSampler(ds, num_samples=samples, seed=0))
    out = []
    eps = ds.index.episodes

    def decode_only():
        frames = 0
        for i in idx:
            e, t = ds.index.sample(int(i))
            read_episode_frames(eps[e], [t], camera=ds.index.camera[e])
            frames += 1
            if ds.index.wrist[e]:
                read_episode_frames(eps[e], [t], camera=ds.index.wrist[e])
                frames += 1
        return frames

    s, frames = best_of(decode_only, 2)
    out.append(
        dict(
            section="reader",
            what=f"decode limit: read_episode_frames only ({frames} frames)",
            samples_per_s=round(samples / s, 1),
            frames_per_s=round(frames / s, 1),
        )
    )
    s, _ = best_of(lambda: [ds[int(i)] for i in idx], 2)
    out.append(dict(section="reader", what="ActDataset, same samples, 1 process", samples_per_s=round(samples / s, 1)))
    for workers in (2,):
        dl = torch.utils.data.DataLoader(
            ds,
            batch_size=16,
            num_workers=workers,
            multiprocessing_context="forkserver",
            sampler=MixtureSampler(ds, num_samples=samples + 64, seed=1),
        )
        it = iter(dl)
        next(it)  # worker start-up (forkserver, imports) is not counted
        t = time.perf_counter()
        got = sum(len(b["t"]) for b in it)
        s = time.perf_counter() - t
        out.append(
            dict(
                section="reader",
                what=f"DataLoader, MixtureSampler, {workers} workers, batch 16 (after start-up)",
                samples_per_s=round(got / s, 1),
            )
        )
    return out


GOALS = {"hist_sql_cold_s": 2.0}  # issue 14: the SQL histogram over 50M labels, cold, at most 2 s
AT_MOST = ["hist_sql_cold_s"]


def ratios(results: list[dict]) -> tuple[dict[str, float | None], dict[str, str]]:
    """The figures written with --json: seconds of the SQL histogram, and each baseline's time over the
    project's (x times faster), the ACT reader's rate over its decode limit."""
    sec = {(x["section"], x["engine"]): x["seconds"] for x in results if "seconds" in x}
    out: dict[str, float | None] = {}
    pending: dict[str, str] = {}

    def over(key: str, section: str, base: str, ours: str) -> None:
        if (section, base) in sec and sec.get((section, ours)):
            out[key] = sec[(section, base)] / sec[(section, ours)]

    out["hist_sql_cold_s"] = sec.get(("hist", "sql"))
    cpu = {x["engine"]: x["cpu_seconds"] for x in results if x["section"] == "hist"}
    if "sql" in cpu:  # informative: the CPU the query needs, less dependent on what else the machine runs
        out["hist_sql_cold_cpu_s"] = cpu["sql"]
    if out["hist_sql_cold_s"] is None:
        pending["hist_sql_cold_s"] = "section hist not run (--sections)"
    else:
        out["hist_code_stats_cold_s"] = sec[("hist", "code_stats_cold")]
    for base in ("pandas", "polars", "sql_unnest_labels", "sql_before"):
        over(f"hist_sql_over_{base}", "hist", base, "sql")
    over("hist_code_stats_cold_over_pandas", "hist", "pandas", "code_stats_cold")
    for base in ("pandas", "polars"):
        over(f"join_sql_over_{base}", "join", base, "sql")
    rd = {x["what"]: x["samples_per_s"] for x in results if x["section"] == "reader"}
    limit = next((v for k, v in rd.items() if k.startswith("decode limit")), None)
    one = next((v for k, v in rd.items() if k.startswith("ActDataset")), None)
    if limit and one:
        out["reader_over_decode_limit"] = one / limit
    return out, pending


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=float, default=50e6)
    ap.add_argument("--datasets", type=int, default=10)
    ap.add_argument("--workdir", default=os.path.join(tempfile.gettempdir(), "villax-bench-query"))
    ap.add_argument("--sections", default="hist,join,reader")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-pandas", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the generated root (reused by the next run)")
    ap.add_argument("--reader-samples", type=int, default=300)
    ap.add_argument("--reader-size", type=int, default=128, help="frame side of the reader world (px)")
    ap.add_argument("--json", default=None, help="write the figures here (benchmarks/report.py's shape)")
    args = ap.parse_args()
    sections = args.sections.split(",")
    os.makedirs(args.workdir, exist_ok=True)
    root = os.path.join(args.workdir, "label-root")
    details: dict = dict(load_avg_before=[round(x, 2) for x in os.getloadavg()], repeat=args.repeat)
    results = []
    if {"hist", "join"} & set(sections):
        info = generate(root, int(args.rows), args.datasets)
        details.update(rows=int(args.rows), datasets=args.datasets, generated=info)
        results += bench_queries(root, sections, args.repeat, args.skip_pandas)
    if "reader" in sections:
        results += bench_reader(args.workdir, args.reader_samples, args.reader_size)
    details["load_avg_after"] = [round(x, 2) for x in os.getloadavg()]
    details["results"] = results
    for x in results:
        print("  ".join(f"{k}={v}" for k, v in x.items()))
    got, pending = ratios(results)
    rep = write_json(
        args.json,
        "query",
        got,
        {k: v for k, v in GOALS.items() if k in got},
        at_most=AT_MOST,
        pending=pending,
        details=details,
    )
    print(json.dumps({k: rep[k] for k in ("ratios", "goals", "pending", "machine")}, indent=1))
    if not args.keep and {"hist", "join"} & set(sections):
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
