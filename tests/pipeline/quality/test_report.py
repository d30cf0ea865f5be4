"""The HTML report renders, self-contained, with its plots (run without Ray: local executor)."""

from __future__ import annotations

import base64
import io
import re

from PIL import Image

from pipeline.engine import RunContext
from pipeline.quality.report import render_report
from pipeline.stages.quality import QualityStage, QualityStageConfig
from tests.pipeline.quality.helpers import build_store


def test_report_renders_with_plots(tmp_path):
    store = build_store(tmp_path)
    ctx = RunContext(workdir=str(tmp_path), registry_files=(store["registry"],), quiet=True)
    res = QualityStage().run(QualityStageConfig(root=store["root"], local=True), ctx)
    assert res.count_in == 12
    out, pngs = tmp_path / "report.html", tmp_path / "png"
    summary = render_report(store["root"], str(out), examples=1, png_dir=str(pngs))
    page = out.read_text()
    assert summary["datasets"] == ["q_human", "q_robot"]
    imgs = re.findall(r"src=['\"]data:image/png;base64,([A-Za-z0-9+/=]+)['\"]", page)
    assert len(imgs) == summary["images"] >= 2 * 2 + 8  # per dataset: reasons + histograms, + examples
    for b in imgs:
        im = Image.open(io.BytesIO(base64.b64decode(b)))
        assert im.format == "PNG" and im.size[0] > 200 and im.size[1] > 100
    hist = Image.open(pngs / "q_robot_metrics.png")
    assert hist.size[0] > 1000 and hist.size[1] > 800
    for reason in ("blur", "static", "nonfinite_lowdim", "missing_language", "scene_cut", "duplicate", "dark", "shake"):
        assert f"<h4>{reason} " in page
    assert "http://" not in page and "https://" not in page and "<script" not in page  # self-contained
    assert "blur_min" in page and "thresholds in force" in page
