"""Query benchmark: a synthetic label table (default 50M rows, n=4 int16 codes) under a real root layout.

    .venv/bin/python benchmarks/query.py                         # 50M rows, 10 datasets, all sections
    .venv/bin/python benchmarks/query.py --rows 5e6 --keep       # smaller; keep the generated root
    .venv/bin/python benchmarks/query.py --sections reader       # only the ACT reader vs decode limit

Sections (each engine reads the Parquet files itself, end to end; the OS page cache is warm after the
first run of each, the figures are the best of ``--repeat`` runs):

    hist     code histogram per dataset and token position (dataset_id, pos, code, n):
             DuckDB over the ``label_codes`` view of pipeline.query, polars over ``open_labels``
             (explode + group_by), pipeline.query.stats.code_stats (pyarrow + numpy bincount per part,
             threads; cold = no cache, cached = per-part counts from <root>/_cache/query, warmed by
             the runs before it), DuckDB over connect(code_counts=True) (that cache), pandas
             (read_parquet + explode + groupby, one file at a time, else the Python lists of 50M rows
             do not fit in memory); every result is checked equal to DuckDB's
    join     a selective filter-join: the labels of one dataset whose code sequence equals a pattern,
             joined with their episode's language instruction
    reader   pipeline.act.ActDataset samples/s on a small world with frames, vs the decode limit
             (pipeline.frames.read_episode_frames of the same single frames, nothing else)

Disk: ~6 bytes/row (int16 codes compress well, strings are dictionary-encoded): ~0.3 GB for 50M.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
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
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from a checkout

from pipeline import schema, storage
from pipeline.act import ActConfig, ActDataset, MixtureSampler
from pipeline.engine import Counts, UnitOutcome, WorkUnit, commit_unit
from pipeline.fixtures.video import _texture
from pipeline.frames import read_episode_frames
from pipeline.labeling import labelset
from pipeline.layout import StoreLayout
from pipeline.query import connect, open_episodes, open_labels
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
    want = dict(rows=rows, datasets=datasets, chunk=chunk, seed=seed, n=N_TOK, K=N_CODES, ep_len=EP_LEN, v=4)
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
def best_of(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def hist_duckdb(root: str):
    con = connect(root)

    def run():
        return con.sql("SELECT dataset_id, pos, code, count(*) AS n FROM label_codes GROUP BY ALL").fetchall()

    return run


def hist_polars(root: str):
    def run():
        lf = open_labels(root, LABEL_SET).select("dataset_id", "codes")
        return (
            lf.with_columns(pos=pl.int_ranges(0, pl.col("codes").list.len(), dtype=pl.UInt8))
            .explode("codes", "pos")
            .group_by("dataset_id", "pos", "codes")
            .len()
            .collect()
        )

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
    files = sorted(glob.glob(f"{root}/labels/{LABEL_SET}/dataset_id=*/part-*.parquet"))

    def run():
        parts = []
        for f in files:
            df = pd.read_parquet(f, columns=["dataset_id", "codes"])
            df["pos"] = [list(range(N_TOK))] * len(df)  # every label has n codes
            long = df.explode(["codes", "pos"])
            parts.append(long.groupby(["dataset_id", "pos", "codes"]).size())
        return pd.concat(parts).groupby(level=[0, 1, 2]).sum()

    return run


def join_pattern(root: str) -> tuple[str, list[int]]:
    """The most frequent full code sequence of ds03 (so the result is non-empty and selective)."""
    g = f"{root}/labels/{LABEL_SET}/dataset_id=ds03/*.parquet"
    sql = f"SELECT codes, count(*) n FROM read_parquet('{g}') GROUP BY ALL ORDER BY n DESC LIMIT 1"
    row = duckdb.connect().sql(sql).fetchall()[0]
    return "ds03", [int(c) for c in row[0]]


def join_duckdb(root: str, ds: str, pattern: list[int]):
    con = connect(root)
    q = f"""SELECT l.episode_id, l.t, e.language FROM labels l JOIN episodes e USING (dataset_id, episode_id)
            WHERE l.dataset_id = '{ds}' AND l.codes = {pattern}::SMALLINT[]"""

    def run():
        return con.sql(q).fetchall()

    return run


def join_polars(root: str, ds: str, pattern: list[int]):
    def run():
        lab = open_labels(root, LABEL_SET, ds).filter(pl.col("codes") == pl.lit(pattern, dtype=pl.List(pl.Int16)))
        return (
            lab.join(
                open_episodes(root, ds).select("dataset_id", "episode_id", "language"), on=["dataset_id", "episode_id"]
            )
            .select("episode_id", "t", "language")
            .collect()
        )

    return run


def join_pandas(root: str, ds: str, pattern: list[int]):
    files = sorted(glob.glob(f"{root}/labels/{LABEL_SET}/dataset_id={ds}/part-*.parquet"))
    eps = f"{root}/episodes/{ds}/episodes"

    def run():
        lab = pd.concat([pd.read_parquet(f, columns=["dataset_id", "episode_id", "t", "codes"]) for f in files])
        pat = tuple(pattern)
        lab = lab[[tuple(c) == pat for c in lab["codes"]]]
        ep = pd.read_parquet(eps, columns=["dataset_id", "episode_id", "language"])
        return lab.merge(ep, on=["dataset_id", "episode_id"])[["episode_id", "t", "language"]]

    return run


def bench_queries(root: str, sections: list[str], repeat: int, skip_pandas: bool) -> list[dict]:
    out = []
    if "hist" in sections:
        ref = None

        shutil.rmtree(os.path.join(root, "_cache"), ignore_errors=True)  # cold: count every part
        for name, mk in (
            ("duckdb", hist_duckdb),
            ("polars", hist_polars),
            ("code_stats_cold", hist_stats_cold),
            ("code_stats_cached", hist_stats),
            ("duckdb_code_counts_cached", hist_duckdb_counts),
            ("pandas", hist_pandas),
        ):
            if name == "pandas" and skip_pandas:
                continue
            fn = mk(root)
            if name.endswith("_cached"):
                fn()  # fill the per-part cache first; the timed runs read it
            s, res = best_of(fn, 1 if name == "pandas" else repeat)
            if name == "duckdb":
                ref = {(d, int(p), int(c)): int(n) for d, p, c, n in res}
            else:
                got = (
                    {(d, int(p), int(c)): int(n) for d, p, c, n in res.iter_rows()}
                    if name == "polars"
                    else {(d, int(p), int(c)): int(n) for d, p, c, n in res}
                    if name != "pandas"
                    else {(d, int(p), int(c)): int(n) for (d, p, c), n in res.items()}
                )
                assert got == ref, f"{name} histogram differs from DuckDB's"
            out.append(
                dict(
                    section="hist",
                    engine=name,
                    seconds=round(s, 3),
                    groups=len(ref or []),
                    rows_counted=sum((ref or {}).values()) // N_TOK,
                )
            )
    if "join" in sections:
        ds, pattern = join_pattern(root)
        ref = None
        for name, mk in (("duckdb", join_duckdb), ("polars", join_polars), ("pandas", join_pandas)):
            if name == "pandas" and skip_pandas:
                continue
            s, res = best_of(mk(root, ds, pattern), 1 if name == "pandas" else repeat)
            n = len(res)
            ref = n if ref is None else ref
            assert n == ref, f"{name} join returned {n} rows, DuckDB {ref}"
            out.append(dict(section="join", engine=name, seconds=round(s, 3), rows=n, pattern=pattern, dataset=ds))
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
    args = ap.parse_args()
    sections = args.sections.split(",")
    os.makedirs(args.workdir, exist_ok=True)
    root = os.path.join(args.workdir, "label-root")
    report: dict = dict(
        cpus=os.cpu_count(),
        load_avg_before=[round(x, 2) for x in os.getloadavg()],
        command=" ".join([os.path.basename(sys.executable)] + sys.argv),
    )
    results = []
    if {"hist", "join"} & set(sections):
        info = generate(root, int(args.rows), args.datasets)
        report.update(rows=int(args.rows), datasets=args.datasets, generated=info)
        results += bench_queries(root, sections, args.repeat, args.skip_pandas)
    if "reader" in sections:
        results += bench_reader(args.workdir, args.reader_samples, args.reader_size)
    report["load_avg_after"] = [round(x, 2) for x in os.getloadavg()]
    for sec in ("hist", "join"):
        r = {x["engine"]: x["seconds"] for x in results if x["section"] == sec}
        if "pandas" in r:
            for eng in ("duckdb", "polars", "code_stats_cold", "code_stats_cached", "duckdb_code_counts_cached"):
                if eng in r and r[eng]:
                    report[f"{sec}_speedup_{eng}_vs_pandas"] = round(r["pandas"] / r[eng], 1)
    report["results"] = results
    for x in results:
        print("  ".join(f"{k}={v}" for k, v in x.items()))
    print(json.dumps(report, indent=1))
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
