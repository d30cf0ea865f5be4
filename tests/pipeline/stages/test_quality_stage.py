"""The quality stage end to end on a tiny store with known answers (tests/pipeline/quality/helpers.py), under Ray;
the same store with its root on an object store (the loopback S3 server): the same scores and segments; an
outage fails the stage loudly instead of dropping episodes, and a rerun after it equals an uninterrupted run."""

from __future__ import annotations

import json
import threading
import time
import uuid

import pyarrow.compute as pc
import pytest
from typer.testing import CliRunner

from pipeline import storage
from pipeline.cli.quality import app as quality_app
from pipeline.engine import RunContext, UnitFailed
from pipeline.errors import ConfigError, VillaxError
from pipeline.layout import StoreLayout
from pipeline.quality import done_record, kept_segments, quality_table, results
from pipeline.quality.report import render_report
from pipeline.quality.scan import read_measure
from pipeline.stages import STAGES
from pipeline.stages.quality import QualityStageConfig
from tests.pipeline.quality.helpers import CUT, N_HUMAN, N_ROBOT, STATIC, build_store

DATASETS = ("q_human", "q_robot")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("quality_stage"))


@pytest.fixture(scope="module")
def s3_store(s3_server, tmp_path_factory):
    """The same store with its root in the loopback bucket (ingest's writer copies the source videos there)."""
    return build_store(tmp_path_factory.mktemp("quality_s3"), root=f"s3://villax-test/{uuid.uuid4().hex[:12]}")


def _run(store, **kw):
    ctx = RunContext(workdir=store["root"], registry_files=(store["registry"],), quiet=True)
    ctx.ensure_ray()
    return STAGES["quality"]().run(QualityStageConfig(root=store["root"], **kw), ctx)


def _rows(store, ds):
    ids = {v: k for k, v in store["ids"].items()}
    return {ids[r["episode_id"]]: r for r in quality_table(store["root"], ds).to_pylist()}


def _segs(store, ds):
    ids = {v: k for k, v in store["ids"].items()}
    out = {}
    for s in kept_segments(store["root"], ds).to_pylist():
        out.setdefault(ids[s["episode_id"]], []).append((s["start_step"], s["end_step"], s["reason"]))
    return out


def test_decisions_reasons_and_segments(ray_cluster, store):
    res = _run(store)
    assert ray_cluster.is_initialized()
    assert (res.count_in, res.count_out, res.count_dropped) == (12, 5, 7)
    assert res.details["decisions"] == {"keep": 3, "trim": 1, "split": 1, "drop": 7}

    robot, rseg = _rows(store, "q_robot"), _segs(store, "q_robot")
    assert robot["clean"]["decision"] == "keep" and robot["clean"]["reason"] == ""
    assert rseg["clean"] == [(0, N_ROBOT, "whole")]
    s, e = STATIC  # frozen + zero action exactly there
    assert robot["static"]["decision"] == "trim" and robot["static"]["reason"] == "static"
    assert rseg["static"] == [(0, s, "trimmed"), (e, N_ROBOT, "trimmed")]
    assert robot["blurred"]["decision"] == "drop" and "blur" in robot["blurred"]["reason"].split(",")
    assert robot["blurred"]["blur"] < 0.25 * robot["clean"]["blur"]
    assert robot["nan_state"]["reason"] == "nonfinite_lowdim" and robot["nan_state"]["nonfinite_count"] == 1
    assert robot["no_lang"]["reason"] == "missing_language"
    assert set(rseg) == {"clean", "static"}

    human, hseg = _rows(store, "q_human"), _segs(store, "q_human")
    assert human["pan"]["decision"] == "keep" and hseg["pan"] == [(0, N_HUMAN, "whole")]
    assert human["cut"]["decision"] == "split" and human["cut"]["reason"] == "scene_cut"
    assert hseg["cut"] == [(0, CUT, "split"), (CUT, N_HUMAN, "split")]
    trio = {k: human[k] for k in ("orig", "exact", "reenc")}
    kept = [k for k, r in trio.items() if r["decision"] != "drop"]
    assert len(kept) == 1 and kept[0] in ("orig", "exact")  # the sharp copy survives
    for k, r in trio.items():
        if k != kept[0]:
            assert r["duplicate_of"] == store["ids"][kept[0]] and "duplicate" in r["reason"]
    assert human["dark"]["decision"] == "drop" and human["dark"]["reason"].startswith("dark")
    assert human["shaky"]["decision"] == "drop" and human["shaky"]["reason"] == "shake"

    # layout and the completion record
    rec = done_record(store["root"], "q_robot")
    assert rec["episodes"] == 5 and rec["decisions"] == {"keep": 1, "trim": 1, "drop": 3}
    assert rec["reasons"]["static"] == 1 and rec["fingerprint"]
    parts = results.files(store["root"], "q_robot", "scores")
    assert len(parts) == 2 and all(storage.basename(p).startswith("part-") for p in parts)
    assert parts == storage.list_files(StoreLayout(store["root"]).quality_table_dir("scores", "q_robot"), ".parquet")
    t = kept_segments(store["root"], "q_human")
    assert t.column_names == ["dataset_id", "episode_id", "segment_index", "start_step", "end_step", "reason"]
    assert t.to_pylist() == sorted(t.to_pylist(), key=lambda r: (r["episode_id"], r["segment_index"]))


def test_rerun_skips_and_threshold_change_redecides_without_decoding(ray_cluster, store, tmp_path):
    _run(store)
    before = quality_table(store["root"], "q_robot")
    res = _run(store)
    for ds in ("q_robot", "q_human"):
        assert res.details["datasets"][ds]["skipped"] is True
    assert quality_table(store["root"], "q_robot").equals(before)

    cfg = tmp_path / "q.yaml"
    cfg.write_text("datasets: {q_robot: {thresholds: {static_min_s: 5.0}}}\n")
    res = _run(store, config=str(cfg))
    d = res.details["datasets"]["q_robot"]
    assert d["skipped"] is False and d["units_measured"] == 0 and d["units_decided"] == 2
    assert res.details["datasets"]["q_human"]["skipped"] is True  # its settings did not change
    assert _rows(store, "q_robot")["static"]["decision"] == "keep"
    _run(store)  # back to the defaults
    assert _rows(store, "q_robot")["static"]["decision"] == "trim"


def test_killed_run_resumes_to_the_same_result(ray_cluster, store):
    _run(store)
    root = store["root"]
    scores = {ds: quality_table(root, ds).to_pylist() for ds in ("q_robot", "q_human")}
    segs = {ds: kept_segments(root, ds).to_pylist() for ds in ("q_robot", "q_human")}
    # a run killed mid-way: no completion record, one unit without its decisions, one without its
    # measurements, plus a part of a unit that no longer exists (no marker owns it)
    layout = StoreLayout(root)
    storage.delete(layout.quality_done("q_robot"))
    decide, measure = results.decide_ledger(root, "q_robot"), results.measure_ledger(root, "q_robot")
    robot_units = sorted(decide.markers())
    storage.delete(decide.marker_uri(robot_units[0]))
    storage.delete(layout.quality_part("scores", "q_robot", robot_units[0]))
    storage.delete(measure.marker_uri(robot_units[1]))
    stale = layout.quality_part("segments", "q_robot", "0123456789abcdef")
    storage.write_bytes(stale, storage.read_bytes(layout.quality_part("segments", "q_robot", robot_units[1])))
    with pytest.raises(VillaxError, match="no completed quality run"):
        kept_segments(root, "q_robot")
    res = _run(store)
    d = res.details["datasets"]["q_robot"]
    # unit 1 is measured again, to the same bytes: its decisions (marker intact, same fingerprint) stand
    assert (d["units_measured"], d["units_decided"], d["stale_parts_removed"]) == (1, 1, 1)
    assert not storage.exists(stale)
    for ds in ("q_robot", "q_human"):
        assert quality_table(root, ds).to_pylist() == scores[ds]
        assert kept_segments(root, ds).to_pylist() == segs[ds]
    t = quality_table(root, "q_robot")
    assert len(pc.unique(t["episode_id"])) == len(t) == 5


def test_config_errors(ray_cluster, store, tmp_path):
    cfg = tmp_path / "q.yaml"
    cfg.write_text("datasets: {q_robott: {thresholds: {blur_min: 3}}}\n")
    with pytest.raises(ConfigError) as ei:
        _run(store, config=str(cfg))
    assert ei.value.field == "datasets.q_robott" and str(cfg) in str(ei.value)
    with pytest.raises(ConfigError, match="no dataset 'nope'"):
        _run(store, datasets=["nope"])
    with pytest.raises(Exception, match="episodes_per_unit"):
        QualityStageConfig(root="r", episodes_per_unit=0)


def test_cli_run(ray_cluster, store):
    r = CliRunner().invoke(
        quality_app, ["--root", store["root"], "--registry", store["registry"], "--datasets", "q_robot", "--quiet"]
    )
    assert r.exit_code == 0, r.output
    out = json.loads(r.output[r.output.index("{") :])
    assert out["count_in"] == 5 and out["details"]["datasets"]["q_robot"]["skipped"] is True


# ---- the root on an object store ---------------------------------------------------------------------
def _outputs(root):
    return {ds: (quality_table(root, ds).to_pylist(), kept_segments(root, ds).to_pylist()) for ds in DATASETS}


def test_s3_root_under_ray_equals_local_root(ray_cluster, s3_server, s3_store, store, tmp_path):
    _run(store)
    local = _outputs(store["root"])
    root = s3_store["root"]
    before = len(s3_server.requests())
    res = _run(s3_store, episodes_per_unit=2)
    requests = s3_server.requests()[before:]
    assert res.details["reasons"].get("undecodable") is None
    assert _outputs(root) == local
    units = sum(d["units"] for d in res.details["datasets"].values())
    assert units == 7  # 7 human clips by 2; robot ingest units of 4 and 1 by 2
    # requests per unit are bounded by a constant (both passes, plan and record): none per frame or step
    assert len(requests) <= 50 * units, len(requests)
    assert all(status < 500 for _, _, status in requests)

    # the HTML report reads the same root: example frames decoded from the object store (one dataset:
    # the full report is tests/pipeline/quality/test_report.py)
    summary = render_report(root, str(tmp_path / "report.html"), datasets=["q_human"], examples=1)
    assert summary["images"] >= 2 + 4  # reasons, histograms; scene_cut, duplicate, dark, shake, ...
    page = (tmp_path / "report.html").read_text()
    assert "cannot decode" not in page and "<h4>duplicate " in page


def _pause_at_first_video_get(s3, since: int, paused: threading.Event, stop: threading.Event) -> None:
    while not stop.is_set():
        if any(m == "GET" and ".mp4" in path for m, path, _ in s3.requests()[since:]):
            s3.pause()
            paused.set()
            return
        time.sleep(0.01)


def _timeouts(monkeypatch, retries: str, timeout_s: str) -> None:
    monkeypatch.setenv("VILLAX_STORAGE_RETRIES", retries)
    monkeypatch.setenv("VILLAX_STORAGE_BACKOFF_S", "0.05")
    monkeypatch.setenv("VILLAX_S3_REQUEST_TIMEOUT_S", timeout_s)
    monkeypatch.setenv("VILLAX_S3_CONNECT_TIMEOUT_S", timeout_s)  # part of the S3 client's cache key: a fresh client


def test_outage_fails_the_stage_loudly_and_a_rerun_equals_an_uninterrupted_run(
    ray_cluster, s3_server, s3_store, store, tmp_path, monkeypatch
):
    _run(store)
    local = _outputs(store["root"])
    root = s3_store["root"]
    _timeouts(monkeypatch, "2", "0.5")
    monkeypatch.setenv("VILLAX_CACHE_DIR", str(tmp_path / "cache"))  # the videos are fetched again
    paused, stop = threading.Event(), threading.Event()
    watcher = threading.Thread(
        target=_pause_at_first_video_get, args=(s3_server, len(s3_server.requests()), paused, stop), daemon=True
    )
    watcher.start()
    try:
        with pytest.raises(UnitFailed) as ei:
            _run(s3_store, local=True, remeasure=True)
    finally:
        stop.set()
        watcher.join()
        s3_server.resume()
    assert paused.is_set()
    msg = str(ei.value)
    assert "storage error" in msg and "after 2 attempts" in msg, msg  # retried, then failed loudly ...
    assert root in msg, msg  # ... naming the object
    assert results.done_record(root, "q_human") is None  # no result claims to be complete
    for ds in DATASETS:  # no measurement that was committed records a failure
        for uri in results.measure_ledger(root, ds).files("measure"):
            errors = read_measure(uri, ["error"])["error"]
            assert errors.null_count == len(errors)
    _timeouts(monkeypatch, "5", "30")
    res = _run(s3_store, local=True)
    assert res.details["reasons"].get("undecodable") is None
    assert _outputs(root) == local
