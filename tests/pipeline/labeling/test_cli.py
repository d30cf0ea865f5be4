"""``villax label`` command-line behaviour that needs no Ray: options generated from LabelConfig, their
parsing, and the bad-checkpoint error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli import app as villax
from pipeline.cli.options import build_config
from pipeline.errors import ConfigError
from pipeline.stages.label import LabelConfig

REPO = Path(__file__).resolve().parents[3]


def _label_config(**options) -> LabelConfig:
    return build_config(LabelConfig, dict(checkpoint="c", root="r", label_set="s", **options), "villax label")


def test_every_field_is_an_option_and_phases_parse():
    help_text = CliRunner().invoke(villax, ["label", "--help"], terminal_width=200).output
    for name in LabelConfig.model_fields:
        assert "--" + name.replace("_", "-") in help_text, name
    assert _label_config().phases is None
    assert _label_config(phases=["0,2", "1"]).phases == [0, 2, 1]  # the plan sorts and de-duplicates
    assert _label_config(phases=["2"]).phases == [2]
    assert _label_config(phases=["all"]).phases == "all"
    assert _label_config(datasets=["a,b", "c"]).datasets == ["a", "b", "c"]
    with pytest.raises(ConfigError, match="villax label: field '--phases'"):
        _label_config(phases=["one"])
    with pytest.raises(ConfigError, match="villax label: field '--mode'"):
        _label_config(mode="slow")


def test_checkpoint_that_does_not_load_is_one_error_line(tmp_path):
    bad = tmp_path / "ckpt"
    bad.mkdir()
    (bad / "model_config.json").write_text(json.dumps({"architecture": "IgorModel", "config": {}}))
    (bad / "model.safetensors").write_bytes(b"PK\x03\x04 a torch.save zip, not safetensors")
    root = tmp_path / "root"
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "label",
            "--checkpoint",
            str(bad),
            "--root",
            str(root),
            "--label-set",
            "x",
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: checkpoint ") and "does not load" in lines[0], p.stderr
    assert "model.safetensors" in lines[0] and not root.exists()
