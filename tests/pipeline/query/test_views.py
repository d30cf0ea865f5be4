"""Views and the polars API against hand-computed answers; the `villax query` command."""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import uuid

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline import schema, storage
from pipeline.cli import app as villax
from pipeline.engine import Counts, UnitOutcome, WorkUnit, commit_unit
from pipeline.errors import VillaxError
from pipeline.labeling import labelset
from pipeline.labeling.writer import CODE_COLUMNS, code_columns
from pipeline.layout import StoreLayout
from pipeline.query import (
    connect,
    list_label_sets,
    open_episodes,
    open_label_codes,
    open_labels,
    open_quality,
    open_segments,
    open_steps,
    run_query,
    sql,
)
from pipeline.query.stats import code_stats, perplexity, usage
from pipeline.store import unit_id_for
from tests.pipeline.query import factory as F

# The tiny set by hand: bridge pos0 {1: 2, 4: 1}, pos1 {2: 2, 3: 1}; demo_ego pos0 {1: 1, 0: 1}, pos1 {2: 1, 0: 1}
TINY_HIST = {
    ("bridge", 0, 1): 2,
    ("bridge", 0, 4): 1,
    ("bridge", 1, 2): 2,
    ("bridge", 1, 3): 1,
    ("demo_ego", 0, 1): 1,
    ("demo_ego", 0, 0): 1,
    ("demo_ego", 1, 2): 1,
    ("demo_ego", 1, 0): 1,
}


def test_histogram_sql_polars_and_stats_match_hand_counts(world):
    root = world["root"]
    con = connect(root)
    got = {
        (d, p, c): n
        for d, p, c, n in con.sql(
            "SELECT dataset_id, pos, code, count(*) FROM label_codes WHERE label_set = 'tiny' GROUP BY ALL"
        ).fetchall()
    }
    assert got == TINY_HIST
    lf = open_label_codes(root, "tiny").group_by("dataset_id", "pos", "code").len()
    assert {(d, p, c): n for d, p, c, n in lf.collect().iter_rows()} == TINY_HIST
    st = code_stats(root, "tiny")
    assert st.n_codes == 5 and st.n_tok == 2 and st.labels == {"bridge": 3, "demo_ego": 2}
    assert st.counts["bridge"].tolist() == [[0, 2, 0, 0, 1], [0, 0, 2, 1, 0]]
    assert st.counts["demo_ego"].tolist() == [[1, 1, 0, 0, 0], [1, 0, 1, 0, 0]]
    assert st.dead_codes() == [] and st.dead_codes("demo_ego") == [3, 4]
    # co-occurrence (pos0 code, pos1 code): bridge (1,2) (1,3) (4,2), demo_ego (1,2) (0,0)
    co = st.cooccurrence()
    assert co[1, 2] == 2 and co[1, 3] == 1 and co[4, 2] == 1 and co[0, 0] == 1 and co.sum() == 5
    h = -(2 / 3 * math.log(2 / 3) + 1 / 3 * math.log(1 / 3))
    assert perplexity(st.counts["bridge"][0]) == pytest.approx(math.exp(h))
    assert perplexity([5, 0, 0]) == pytest.approx(1.0) and perplexity([1, 1, 1, 1]) == pytest.approx(4.0)
    assert usage(st.counts["bridge"][0]) == pytest.approx(2 / 5)


def test_code_stats_equal_sql_on_generated_set(world):
    root = world["root"]
    st = code_stats(root, "v1")
    want: dict = {}
    for ds, rows in world["rows"].items():  # from the Python rows that were written
        for r in rows:
            for p, c in enumerate(r["codes"]):
                want[(ds, p, c)] = want.get((ds, p, c), 0) + 1
    got = {
        (d, p, c): int(st.counts[d][p, c])
        for d in st.counts
        for p in range(st.n_tok)
        for c in range(st.n_codes)
        if st.counts[d][p, c]
    }
    assert got == want
    q = sql(root, "SELECT dataset_id, pos, code, count(*) n FROM label_codes WHERE label_set = 'v1' GROUP BY ALL")
    assert {(r["dataset_id"], r["pos"], r["code"]): r["n"] for r in q.to_pylist()} == want


def test_coverage_labeled_vs_kept(world):
    """Kept frames from the segments (bridge: 12 + 4 + 5 + 8 = 29, ep 3 dropped; demo_ego 12 + 10 = 22);
    v1 labels every kept t with t + K inside the segment: bridge 10 + 2 + 3 + 6 = 21, demo_ego 9 + 7 = 16."""
    con = connect(world["root"])
    rows = con.sql("""
        WITH kept AS (SELECT dataset_id, sum(end_step - start_step) AS kept FROM segments GROUP BY ALL),
             lab AS (SELECT dataset_id, count(*) AS labeled FROM labels WHERE label_set = 'v1' GROUP BY ALL)
        SELECT dataset_id, labeled, kept FROM kept LEFT JOIN lab USING (dataset_id) ORDER BY dataset_id""").fetchall()
    want = [("bridge", 21, 29), ("demo_ego", 16, 22), ("jaco_play", 19, 25)]
    assert [(d, int(a), int(b)) for d, a, b in rows] == want
    # polars: the same through the LazyFrame API
    length = (pl.col("end_step") - pl.col("start_step")).sum().alias("kept")
    kept = open_segments(world["root"]).group_by("dataset_id").agg(length)
    lab = open_labels(world["root"], "v1").group_by("dataset_id").len("labeled")
    got = kept.join(lab, on="dataset_id").sort("dataset_id").collect()
    assert got.rows() == [("bridge", 29, 21), ("demo_ego", 22, 16), ("jaco_play", 25, 19)]


def test_pattern_join_language(world):
    """Clips whose code sequence starts with code 1, with their instruction (tiny: bridge ep0 t=0,1; demo ep0 t=0)."""
    w = world["world"]
    rows = (
        connect(world["root"])
        .sql("""
        SELECT l.dataset_id, l.t, e.language FROM labels l JOIN episodes e USING (dataset_id, episode_id)
        WHERE l.label_set = 'tiny' AND l.codes[1] = 1 ORDER BY l.dataset_id, l.t""")
        .fetchall()
    )
    assert rows == [
        ("bridge", 0, "task 0 of bridge"),
        ("bridge", 1, "task 0 of bridge"),
        ("demo_ego", 0, "task 0 of demo_ego"),
    ]
    exact = (
        connect(world["root"])
        .sql("SELECT episode_id, t FROM labels WHERE label_set = 'tiny' AND codes = [4, 2]")
        .fetchall()
    )
    assert exact == [(w.ids["bridge"][1], 5)]


def test_other_views(world):
    root = world["root"]
    con = connect(root)
    assert con.sql("SELECT count(*) FROM episodes").fetchall() == [(8,)]
    assert con.sql("SELECT count(*) FROM steps").fetchall() == [(12 + 10 + 9 + 8 + 14 + 11,)]  # robot only
    assert con.sql(
        "SELECT decision, count(*) FROM quality WHERE dataset_id = 'bridge' GROUP BY ALL ORDER BY 1"
    ).fetchall() == [("drop", 1), ("keep", 1), ("split", 1), ("trim", 1)]
    assert sorted(r[0] for r in con.sql("SELECT label_set FROM label_sets").fetchall()) == ["tiny", "v1"]
    assert con.sql("SELECT count(*), max(len(vector)) FROM codebook WHERE label_set = 'v1'").fetchall() == [(16, 16)]
    assert con.sql("SELECT count(*) FROM mixtures").fetchall() == [(0,)]  # no mixture built here
    assert list_label_sets(root) == ["tiny", "v1"]
    assert open_episodes(root, "jaco_play").select(pl.len()).collect().item() == 2
    assert open_steps(root, "demo_ego").collect().height == 0
    assert open_quality(root).filter(pl.col("decision") == "drop").collect().height == 1
    assert open_labels(root, "v1", "bridge").collect().height == 21


def test_empty_root_has_typed_empty_views(tmp_path):
    con = connect(str(tmp_path))
    for view in ("labels", "label_codes", "episodes", "steps", "quality", "segments", "mixtures", "label_sets"):
        assert con.sql(f"SELECT count(*) FROM {view}").fetchall() == [(0,)]
    assert dict(con.sql("DESCRIBE labels").fetchall()[i][:2] for i in range(3)) == {
        "label_set": "VARCHAR",
        "dataset_id": "VARCHAR",
        "episode_id": "VARCHAR",
    }
    assert open_labels(str(tmp_path), "nope").collect().height == 0


def test_mixture_views(world, tmp_path):
    root = str(tmp_path / "r")
    w = F.make_world(root, [F.WORLD[0], F.WORLD[2]])
    F.build_mixture(root, "mix", [dict(dataset_id="bridge", weight=3), dict(dataset_id="demo_ego", weight=1)])
    con = connect(root)
    rows = con.sql("SELECT mixture, dataset_id, weight, share FROM mixtures ORDER BY dataset_id").fetchall()
    assert rows == [("mix", "bridge", 3.0, 0.75), ("mix", "demo_ego", 1.0, 0.25)]
    st = con.sql("SELECT dataset_id, key, dim, count FROM mixture_stats ORDER BY 1, 2").fetchall()
    assert st == [("bridge", "action", 2, 29), ("bridge", "state", 3, 29)]
    assert con.sql("SELECT sum(num_samples) > 0 FROM mixture_shards").fetchall() == [(True,)]
    assert len(w.ids["bridge"]) == 4


def test_query_cli_formats(world):
    runner = CliRunner()
    q = (
        "SELECT dataset_id, count(*) AS n, list(t ORDER BY t) AS ts FROM labels WHERE label_set = 'tiny' "
        "GROUP BY ALL ORDER BY 1"
    )
    res = runner.invoke(villax, ["query", "--root", world["root"], "--format", "json", q])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == [
        {"dataset_id": "bridge", "n": 3, "ts": [0, 1, 5]},
        {"dataset_id": "demo_ego", "n": 2, "ts": [0, 4]},
    ]
    res = runner.invoke(villax, ["query", "--root", world["root"], "--format", "csv", q])
    assert list(csv.reader(io.StringIO(res.output))) == [
        ["dataset_id", "n", "ts"],
        ["bridge", "3", "[0, 1, 5]"],
        ["demo_ego", "2", "[0, 4]"],
    ]
    res = runner.invoke(villax, ["query", "--root", world["root"], q])
    assert res.exit_code == 0 and "bridge" in res.output and "2 row(s)" in res.output
    with pytest.raises(VillaxError, match="query failed.*views over"):
        run_query(world["root"], "SELECT * FROM no_such_view")
    res = runner.invoke(villax, ["query", "--root", world["root"], "--format", "xml", q])
    assert res.exit_code != 0


def test_older_minor_schema_files_read_with_nulls(world, tmp_path):
    """A part written without the optional columns still reads (code_vectors/tokens NULL)."""
    root = str(tmp_path)
    t = pa.table(
        {
            "label_set": ["s"],
            "dataset_id": ["bridge"],
            "episode_id": ["e"],
            "segment_index": pa.array([0], pa.int32()),
            "t": [3],
            "t_next": [5],
            "stride": pa.array([2], pa.int32()),
            "phase": pa.array([1], pa.int32()),
            "codes": pa.array([[1, 2]], pa.list_(pa.int16())),
            "checkpoint_hash": ["h"],
            "unit": ["u"],
        }
    )
    t = t.replace_schema_metadata({b"villax.schema": b"latent_label", b"villax.schema_version": b"1.0"})
    path = tmp_path / "labels" / "s" / "dataset_id=bridge"
    path.mkdir(parents=True)

    def work(_):
        pq.write_table(t, path / "part-x.parquet")
        return UnitOutcome(files={labelset.LABELS: [str(path / "part-x.parquet")]}, counts=Counts(1, 1))

    commit_unit(labelset.ledger(root, "s"), work, WorkUnit("x", "x", "old"))
    assert connect(root).sql("SELECT t, code_vectors IS NULL FROM labels").fetchall() == [(3, True)]
    df = open_labels(root, "s").collect()
    assert df["t"].to_list() == [3] and df["tokens"].to_list() == [None]
    assert np.asarray(df["codes"].to_list()).tolist() == [[1, 2]]


def test_code_counts_cache_and_view(world, tmp_path):
    """connect(code_counts=True): the histogram from per-part cached counts; a relabelled unit is recounted."""
    root = str(tmp_path / "r")
    shutil.copytree(world["root"], root, ignore=shutil.ignore_patterns("_cache", "videos"))
    con = connect(root, code_counts=True)
    got = {
        (d, p, c): n
        for d, p, c, n in con.sql(
            "SELECT dataset_id, pos, code, n FROM code_counts WHERE label_set = 'tiny'"
        ).fetchall()
    }
    assert got == TINY_HIST
    assert (tmp_path / "r" / "_cache" / "query" / "tiny" / "bridge").is_dir()
    # relabel bridge's tiny unit with one label less: the cache notices (the unit's new marker) and recounts
    w = world["world"]
    rows = [
        dict(
            label_set="tiny",
            dataset_id="bridge",
            episode_id=w.ids["bridge"][0],
            segment_index=0,
            t=0,
            t_next=2,
            stride=2,
            phase=0,
            codes=[1, 2],
            checkpoint_hash="h",
            unit="u",
        )
    ]
    F.write_labels(root, "tiny", "bridge", rows)
    st = code_stats(root, "tiny")
    assert st.labels["bridge"] == 1 and st.counts["bridge"].tolist() == [[0, 1, 0, 0, 0], [0, 0, 1, 0, 0]]
    assert code_stats(root, "tiny", cache=False).counts["bridge"].tolist() == st.counts["bridge"].tolist()


@pytest.mark.parametrize("where", ["local", "s3"])
def test_label_codes_over_every_part_layout(where, tmp_path, request):
    """label_codes gives every (label, position) once whatever the part holds: the per-position columns
    (schema 1.1, as the writer fills them), only ``codes`` (a 1.1 part with them NULL, as for n > 8), or
    a 1.0 part without them; ``labels`` and open_labels show the same columns as before them."""
    root = str(tmp_path) if where == "local" else f"s3://villax-test/{uuid.uuid4().hex[:12]}"
    if where == "s3":
        request.getfixturevalue("s3_server")

    def rows(ds, codes):
        return [
            dict(
                label_set="s",
                dataset_id=ds,
                episode_id=f"e{i}",
                segment_index=0,
                t=i,
                t_next=i + 2,
                stride=2,
                phase=0,
                codes=c,
                checkpoint_hash="h",
                unit="u",
            )
            for i, c in enumerate(codes)
        ]

    flat = [[1, 2, 3], [1, 0, 3]]
    nine = [list(range(9)), [8] * 9]
    F.write_labels(root, "s", "bridge", rows("bridge", flat))
    uri = StoreLayout(root).label_part("s", "jaco_play", unit_id_for("nine"))
    listed = schema.table_from_rows(rows("jaco_play", nine), "latent_label", uri)  # code_* all NULL
    assert listed["code_0"].null_count == 2

    def work(_, tbl=listed, uri=uri):
        schema.write(tbl, uri, "latent_label")
        return UnitOutcome(files={labelset.LABELS: [uri]}, counts=Counts(2, 2))

    commit_unit(labelset.ledger(root, "s"), work, WorkUnit(unit_id_for("nine"), "nine", "t"))
    old_uri = StoreLayout(root).label_part("s", "demo_ego", unit_id_for("old"))
    old = schema.table_from_rows(rows("demo_ego", [[4, 4], [5, 6]]), "latent_label", old_uri)
    old = old.drop_columns(list(CODE_COLUMNS)).replace_schema_metadata(
        {b"villax.schema": b"latent_label", b"villax.schema_version": b"1.0"}
    )

    def work_old(_, uri=old_uri):
        storage.write_with(uri, lambda fs, path: pq.write_table(old, path, filesystem=fs))
        return UnitOutcome(files={labelset.LABELS: [uri]}, counts=Counts(2, 2))

    commit_unit(labelset.ledger(root, "s"), work_old, WorkUnit(unit_id_for("old"), "old", "t"))
    want: dict = {}
    for ds, codes in (("bridge", flat), ("jaco_play", nine), ("demo_ego", [[4, 4], [5, 6]])):
        for c in codes:
            for p, k in enumerate(c):
                want[(ds, p, k)] = want.get((ds, p, k), 0) + 1
    con = connect(root)
    q = "SELECT dataset_id, pos, code, count(*) AS n FROM label_codes GROUP BY ALL"
    assert {(d, p, c): n for d, p, c, n in con.sql(q).fetchall()} == want
    plan = con.sql("EXPLAIN " + q).fetchall()[0][1]  # local: DuckDB's own reader; s3: the Arrow dataset
    assert ("READ_PARQUET" in plan) == (where == "local") and ("ARROW" in plan) == (where == "s3")
    assert con.sql("SELECT typeof(pos), typeof(code) FROM label_codes LIMIT 1").fetchall() == [("BIGINT", "SMALLINT")]
    one = con.sql("SELECT t, pos, code FROM label_codes WHERE dataset_id = 'bridge' AND t = 1 ORDER BY pos")
    assert one.fetchall() == [(1, 0, 1), (1, 1, 0), (1, 2, 3)]
    names = [r[0] for r in con.sql("DESCRIBE labels").fetchall()]
    assert names == [n for n in schema.load("latent_label").arrow.names if n not in CODE_COLUMNS]
    assert open_labels(root, "s").collect_schema().names() == names
    got = {
        (d, p, c): n
        for d, p, c, n in open_label_codes(root, "s").group_by("dataset_id", "pos", "code").len().collect().iter_rows()
    }
    assert got == want


def test_code_columns_as_the_writer_fills_them():
    cols = code_columns(np.array([1, 2, 3, 4], np.int16), 2)
    assert list(cols) == list(CODE_COLUMNS) and len(CODE_COLUMNS) == 8
    assert cols["code_0"].to_pylist() == [1, 3] and cols["code_1"].to_pylist() == [2, 4]
    assert all(cols[c].null_count == 2 for c in CODE_COLUMNS[2:])
    wide = code_columns(np.arange(18, dtype=np.int16), 9)  # more tokens than columns: all NULL, codes only
    assert all(wide[c].null_count == 2 and wide[c].type == pa.int16() for c in CODE_COLUMNS)


def test_a_damaged_label_part_fails_the_query_not_the_connection(tmp_path):
    """A committed part whose footer cannot be read: connect still works (the labels fall back to the Arrow
    dataset) and the query over the labels fails with the file's error, as before DuckDB read them."""
    row = dict(
        label_set="s",
        dataset_id="bridge",
        episode_id="e",
        segment_index=0,
        t=0,
        t_next=2,
        stride=2,
        phase=0,
        codes=[1, 2],
        checkpoint_hash="h",
        unit="u",
    )
    (uri,) = F.write_labels(str(tmp_path), "s", "bridge", [row])
    assert run_query(str(tmp_path), "SELECT count(*) AS n FROM label_codes").to_pylist() == [{"n": 2}]
    with open(uri, "r+b") as f:
        f.seek(-12, 2)
        f.write(b"garbage-tail")
    con = connect(str(tmp_path))
    assert con.sql("SELECT count(*) FROM episodes").fetchall() == [(0,)]
    with pytest.raises(VillaxError, match="query failed"):
        run_query(str(tmp_path), "SELECT count(*) FROM labels")
