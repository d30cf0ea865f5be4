"""The label QA report renders, and its numbers are the ones computed by hand from the written rows."""

from __future__ import annotations

import base64
import math
import re

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli.labels import app as labels_app
from pipeline.query.report import build_report
from pipeline.query.report_page import episode_frames as _frames
from tests.pipeline.query import factory as F
from villax_models.lam import LatentActionModel


def _ppl(values: list[int]) -> float:
    n = len(values)
    ps = [values.count(v) / n for v in set(values)]
    return math.exp(-sum(p * math.log(p) for p in ps))


@pytest.fixture(scope="module")
def report(world, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("rep") / "report.html")
    return build_report(world["root"], "v1", out, pairs=4, fdm_samples=3), out


def test_report_renders_self_contained(report):
    res, out = report
    html = open(out, encoding="utf-8").read()
    assert html == res.html and html.startswith("<!doctype html>") and html.rstrip().endswith("</html>")
    for h in (
        "1. Label set",
        "2. Coverage and code usage",
        "3. Code histograms and dead codes",
        "4. Code co-occurrence",
        "5. Frame pairs sharing a latent action",
        "6. FDM reconstructions",
    ):
        assert h in html
    imgs = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(imgs) == 6
    for b in imgs:  # every image is a real PNG
        assert base64.b64decode(b)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "http://" not in html and "https://" not in html and "<script" not in html  # nothing external


def test_report_numbers_match_the_rows(world, report):
    res, _ = report
    s, rows = res.summary, world["rows"]
    assert s["labels"] == sum(len(r) for r in rows.values()) and s["n_codes"] == 16 and s["n_tok"] == 2
    for ds, r in rows.items():
        d = s["datasets"][ds]
        assert d["labels"] == len(r)
        for p in range(2):
            assert d["perplexity"][p] == pytest.approx(_ppl([x["codes"][p] for x in r]))
            assert d["usage"][p] == pytest.approx(len({x["codes"][p] for x in r}) / 16)
        used = {c for x in r for c in x["codes"]}
        assert d["dead_codes"] == sorted(set(range(16)) - used)
    bridge = s["datasets"]["bridge"]
    assert bridge["kept_frames"] == 29 and bridge["coverage"] == pytest.approx(21 / 29)
    all_used = {c for r in rows.values() for x in r for c in x["codes"]}
    assert s["dead_codes"] == sorted(set(range(16)) - all_used)


def test_shared_latent_examples_are_real_labels_across_embodiments(world, report):
    res, _ = report
    ex = res.summary["shared_examples"]
    assert res.summary["shared_pairs"] >= 1 and len(ex) >= 2
    by_key = {(r["dataset_id"], r["episode_id"], r["t"]): r for rs in world["rows"].values() for r in rs}
    groups: dict = {}
    for e in ex:
        r = by_key[(e["dataset_id"], e["episode_id"], e["t"])]
        assert r["codes"] == e["codes"] and r["t_next"] == e["t_next"]
        groups.setdefault(tuple(e["codes"]), set()).add(e["dataset_id"])
    emb = {"bridge": "widowx", "jaco_play": "jaco_2", "demo_ego": "human"}
    assert all(len({emb[d] for d in ds}) >= 2 for ds in groups.values())
    # the frames shown are the episode's frames t and t_next (red channel encodes the step)
    e = ex[0]
    a, b = _frames(world["root"], e["dataset_id"], e["episode_id"], [e["t"], e["t_next"]], {})
    assert abs(float(a[..., 0].mean()) - F.step_value(e["t"])) < 6
    assert abs(float(b[..., 0].mean()) - F.step_value(e["t_next"])) < 6


def test_fdm_section_uses_the_manifest_checkpoint(world, report):
    fdm = report[0].summary["fdm"]
    assert fdm["status"] == "ok" and len(fdm["samples"]) == 3 and fdm["notes"] == []
    # one reconstruction recomputed by hand: the stored code_vectors through apply_latent_action
    s = fdm["samples"][0]
    row = next(r for r in world["rows"][s["dataset_id"]] if r["episode_id"] == s["episode_id"] and r["t"] == s["t"])
    model = LatentActionModel.from_pretrained(world["checkpoint"])
    a, b = _frames(world["root"], s["dataset_id"], s["episode_id"], [row["t"], row["t_next"]], {})
    pred = model.apply_latent_action(a, torch.tensor(row["code_vectors"]).reshape(1, -1)).permute(1, 2, 0).numpy()
    b_r = cv2.resize(b, (32, 32), interpolation=cv2.INTER_AREA)
    assert s["mse"] == pytest.approx(float(((pred.astype(np.float64) - b_r) ** 2).mean()))


def test_report_without_checkpoint_and_cli(world, tmp_path):
    out = tmp_path / "r.html"
    res = CliRunner().invoke(labels_app, ["report", "--root", world["root"], "--label-set", "tiny", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and "FDM: no_checkpoint" in res.output
    html = out.read_text()
    assert "No checkpoint named in the label manifest" in html
    res = CliRunner().invoke(labels_app, ["report", "--root", world["root"], "--label-set", "nope", "--out", str(out)])
    assert res.exit_code != 0
