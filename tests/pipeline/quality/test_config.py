"""Quality YAML: defaults per kind, overrides per dataset, errors that name the file and the field."""

from __future__ import annotations

import pytest

from pipeline.errors import ConfigError
from pipeline.quality.config import load_config
from pipeline.quality.plan import settings_fingerprint


def _write(tmp_path, text):
    p = tmp_path / "quality.yaml"
    p.write_text(text)
    return p


def test_packaged_defaults_differ_per_kind():
    c = load_config()
    r, h = c.resolve("x", "robot"), c.resolve("y", "human")
    assert r.analysis.detect_cuts is False and h.analysis.detect_cuts is True
    assert r.thresholds.split_at_cuts is False and h.thresholds.split_at_cuts is True
    assert settings_fingerprint(r) != settings_fingerprint(h)


def test_user_file_wins_and_dataset_beats_kind(tmp_path):
    p = _write(
        tmp_path,
        """
defaults: {thresholds: {blur_min: 40}}
kinds: {human: {thresholds: {shake_max: 9}}}
datasets: {ego4d: {thresholds: {blur_min: 3}, analysis: {short_side: 96}}}
""",
    )
    c = load_config(p)
    assert c.resolve("bridge", "robot").thresholds.blur_min == 40
    e = c.resolve("ego4d", "human")
    assert (e.thresholds.blur_min, e.thresholds.shake_max, e.analysis.short_side) == (3, 9, 96)
    assert e.analysis_fingerprint() != c.resolve("other", "human").analysis_fingerprint()
    # thresholds-only changes keep the measurement fingerprint
    assert c.resolve("a", "human").analysis_fingerprint() == load_config().resolve("a", "human").analysis_fingerprint()


@pytest.mark.parametrize(
    "text, field",
    [
        ("datasets: {bridge: {thresholds: {blur_mn: 3}}}", "datasets.bridge.thresholds.blur_mn"),
        ("kinds: {human: {thresholds: {shake_max: -1}}}", "kinds.human.thresholds.shake_max"),
        ("defaults: {analysis: {cut_detector: magic}}", "defaults.analysis.cut_detector"),
        ("kinds: {alien: {}}", "kinds.alien"),
        ("defaults: {thresholds: {}, colour: red}", "defaults.colour"),
        ("version: 2", "version"),
        ("datasets: [a, b]", "datasets"),
        ("defaults: {thresholds: {blur_min: [1,", "<yaml>"),
    ],
)
def test_errors_name_file_and_field(tmp_path, text, field):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.path == str(p)
    assert ei.value.field == field, str(ei.value)
    assert str(p) in str(ei.value) and field in str(ei.value)


def test_cross_field_error_names_where_it_was_set(tmp_path):
    p = _write(tmp_path, "datasets: {ego4d: {thresholds: {aspect_min: 4.0}}}")
    c = load_config(p)
    with pytest.raises(ConfigError) as ei:
        c.resolve("ego4d", "human")
    assert ei.value.path == str(p) and "aspect_min" in str(ei.value) and "ego4d" in str(ei.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
