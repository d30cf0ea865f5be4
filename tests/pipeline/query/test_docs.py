"""Every SQL, Python and shell example of docs/query.md runs as written against a generated root
(``/data/store`` replaced by it); every SQL example returns rows, and the same rows with the root on the
loopback S3 server, where a query downloads nothing (no DuckDB extension) and sees only committed units."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline import storage
from pipeline.cli import app as villax
from pipeline.engine import WorkUnit
from pipeline.labeling import labelset
from pipeline.layout import StoreLayout
from pipeline.query import connect, open_labels, run_query
from pipeline.query.label_probe import load_probe_data
from pipeline.query.stats import code_stats
from pipeline.query.views import run_sql
from pipeline.storage import StorageError
from pipeline.store import unit_id_for
from tests.pipeline.query import factory as F

REPO = Path(__file__).resolve().parents[3]
DOC = REPO / "docs" / "query.md"
FENCE = re.compile(r"```(sql|python|bash)\n(.*?)```", re.S)


def blocks(kind: str) -> list[str]:
    return [body for k, body in FENCE.findall(DOC.read_text()) if k == kind]


@pytest.fixture(scope="module")
def doc_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("docroot"))
    F.make_doc_world(root)
    return root


@pytest.fixture(scope="module")
def doc_root_s3(s3_server):
    root = f"s3://villax-test/{uuid.uuid4().hex[:12]}"
    F.make_doc_world(root)
    return root


def test_doc_has_the_worked_examples():
    assert len(blocks("sql")) >= 8 and len(blocks("python")) >= 7 and len(blocks("bash")) >= 3
    text = DOC.read_text()
    for title in (
        "Code histogram per dataset and token position",
        "Coverage: frames labeled vs kept",
        "Clips whose code sequence matches a pattern",
    ):
        assert title in text


@pytest.mark.parametrize("i", range(len(blocks("sql"))))
def test_sql_examples(doc_root, doc_root_s3, i):
    local = run_query(doc_root, blocks("sql")[i])
    assert local.num_rows >= 1, blocks("sql")[i]
    remote = run_query(doc_root_s3, blocks("sql")[i])
    assert remote.schema == local.schema and remote.to_pylist() == local.to_pylist()


def test_s3_query_downloads_nothing(doc_root, doc_root_s3, tmp_path):
    """`villax query` on an s3 root in a process with an empty home (no DuckDB extension installed) and no
    route to the internet (every proxy variable points at a closed port): the answer, nothing loaded."""
    sql = "SELECT dataset_id, count(*) AS n FROM label_codes WHERE label_set = 'lam-v3' GROUP BY ALL ORDER BY 1"
    dead = "http://127.0.0.1:9"
    env = {
        **os.environ,
        "HOME": str(tmp_path),
        "NO_PROXY": "127.0.0.1,localhost",
        "no_proxy": "127.0.0.1,localhost",
        **{k: dead for k in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy")},
    }
    res = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "query", "--root", doc_root_s3, "--format", "json", sql],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == run_query(doc_root, sql).to_pylist()
    con = connect(doc_root_s3)
    con.sql(sql).fetchall()
    assert (
        con.sql(
            "SELECT extension_name FROM duckdb_extensions() WHERE loaded AND extension_name LIKE '%http%'"
        ).fetchall()
        == []
    )
    assert con.sql(
        "SELECT current_setting('autoinstall_known_extensions'), current_setting('autoload_known_extensions')"
    ).fetchall() == [(False, False)]
    assert not (tmp_path / ".duckdb").exists()


def test_s3_outage_during_a_query_is_a_storage_error(s3_server, monkeypatch):
    """The server stops answering after the views were made: the query raises StorageError (after the
    storage retries), not a query error and not a short answer."""
    root = f"s3://villax-test/{uuid.uuid4().hex[:12]}"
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
    F.write_labels(root, "s", "bridge", [row])
    for k in ("VILLAX_S3_CONNECT_TIMEOUT_S", "VILLAX_S3_REQUEST_TIMEOUT_S", "VILLAX_STORAGE_RETRIES"):
        monkeypatch.setenv(k, "1")  # a new S3 client with 1 s timeouts; one attempt
    con = connect(root)
    s3_server.pause()
    try:
        with pytest.raises(StorageError, match="during query.*(Timeout|NETWORK)"):
            run_sql(con, "SELECT count(*) FROM labels", root)
    finally:
        s3_server.resume()
    assert run_sql(con, "SELECT count(*) FROM labels", root).to_pylist() == [{"count_star()": 1}]


@pytest.mark.parametrize("where", ["local", "s3"])
def test_uncommitted_units_are_not_seen(where, tmp_path, request):
    """A part without its unit's marker (killed before the marker, or being redone) is read by nobody."""
    root = str(tmp_path) if where == "local" else f"s3://villax-test/{uuid.uuid4().hex[:12]}"
    if where == "s3":
        request.getfixturevalue("s3_server")

    def rows(ds, n):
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
                codes=[1, i % 3],
                checkpoint_hash="h",
                unit="u",
            )
            for i in range(n)
        ]

    F.write_labels(root, "s", "bridge", rows("bridge", 3))
    F.write_labels(root, "s", "jaco_play", rows("jaco_play", 4), commit=False)
    F.write_label_manifest(root, "s", F.make_codebook(k=4), {"bridge": 3})

    def seen():
        n_sql = connect(root).sql("SELECT dataset_id, count(*) FROM labels GROUP BY ALL").fetchall()
        n_pl = open_labels(root, "s").collect().height
        st = code_stats(root, "s", cache=False)
        return n_sql, n_pl, st.labels

    assert seen() == ([("bridge", 3)], 3, {"bridge": 3})
    # a unit being redone: its marker goes first, so its old rows are gone until the new marker is there
    labelset.ledger(root, "s").begin(WorkUnit(unit_id_for("bridge/0"), "bridge/0", ""))
    assert seen() == ([], 0, {})


def test_python_examples(doc_root, tmp_path, capsys):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for body in blocks("python"):
            exec(compile(body.replace("/data/store", doc_root), str(DOC), "exec"), {"__name__": "__doc_example__"})
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    assert "bridge" in out and "mean baseline" in out
    assert (tmp_path / "report.html").exists()


def test_code_stats_and_its_cache_on_s3(doc_root, doc_root_s3):
    """The per-part counts are cached on the object store too (StoreLayout.query_cache) and read back."""
    want = code_stats(doc_root, "lam-v2", cache=False)
    cold = code_stats(doc_root_s3, "lam-v2")
    cache_dir = storage.parent(storage.parent(StoreLayout(doc_root_s3).query_cache("lam-v2", "x", "y")))
    cached = storage.list_files(cache_dir, ".npz", recursive=True)
    assert len(cached) == 3  # one part per dataset
    warm = code_stats(doc_root_s3, "lam-v2")
    for st in (cold, warm):
        assert st.labels == want.labels and st.n_codes == want.n_codes
        assert all((st.counts[d] == want.counts[d]).all() and (st.pairs[d] == want.pairs[d]).all() for d in want.counts)


def test_probe_data_same_on_s3(doc_root, doc_root_s3):
    """What the probe trains on (labels joined with the robot actions) read from the S3 root equals the
    local root's: training is the same code on the same arrays, so it is run on the local root only."""
    a, b = (load_probe_data(r, "lam-v3", "bridge") for r in (doc_root, doc_root_s3))
    assert a.feature_kind == b.feature_kind == "vectors" and a.skipped == b.skipped
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y, b.y)
    assert a.episode_id.tolist() == b.episode_id.tolist()


@pytest.mark.parametrize("where", ["local", "s3"])
def test_shell_examples(where, tmp_path, request):
    """The shell examples; on the S3 root all but the probe's training (see test_probe_data_same_on_s3)."""
    root = request.getfixturevalue("doc_root" if where == "local" else "doc_root_s3")
    runner = CliRunner()
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for body in blocks("bash"):
            for line in body.strip().splitlines():
                argv = shlex.split(line.replace("/data/store", root))
                assert argv[0] == "villax", line
                if where == "s3" and argv[1:3] == ["labels", "probe"]:
                    continue
                res = runner.invoke(villax, argv[1:])
                assert res.exit_code == 0, f"{line}\n{res.output}\n{res.exception!r}"
                if argv[1:3] == ["labels", "probe"]:  # the comparison prints side by side
                    assert "lam-v3 (vectors)" in res.output and "lam-v2 (vectors)" in res.output
                    assert "mean baseline" in res.output and "validation L1 per action dimension" in res.output
                if argv[1:3] == ["labels", "report"]:  # FDM from the checkpoint the manifest names
                    assert "FDM: ok" in res.output, res.output
    finally:
        os.chdir(cwd)
    assert (tmp_path / "report.html").exists()
