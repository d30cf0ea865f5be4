"""The store layout: the one place paths are built, and docs/store.md drawing exactly that."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pipeline.layout import MixtureLayout, RunLayout, StoreLayout, render

DOCS = Path(__file__).parents[2] / "docs" / "store.md"


def test_docs_store_md_draws_exactly_the_layout():
    text = DOCS.read_text()
    m = re.search(r"<!-- layout:begin -->\n```\n(.*?)\n```\n<!-- layout:end -->", text, re.S)
    assert m, "docs/store.md lost its layout block"
    assert m.group(1) == render(), "docs/store.md is out of date: paste `python -m pipeline.layout` into it"


def test_paths_for_local_and_remote_roots():
    for root in ("/data/store", "s3://bucket/store"):
        L = StoreLayout(root)
        assert L.episode_part("steps", "bridge", "abc") == f"{root}/episodes/bridge/steps/part-abc.parquet"
        assert L.label_part("v1", "bridge", "u1") == f"{root}/labels/v1/dataset_id=bridge/part-u1.parquet"
        assert L.quality_units("bridge") == f"{root}/quality/bridge/_units"
        mix = MixtureLayout(L.mixture_dir("q"))
        assert mix.shard("train-000000") == f"{root}/mixtures/q/shards/train-000000.tar"
        assert mix.rel(mix.shard("train-000000")) == "shards/train-000000.tar"
        assert mix.resolve("shards/x.tar") == f"{root}/mixtures/q/shards/x.tar"
    assert RunLayout("/w").node_units("quickstart") == "/w/.villax/dags/quickstart/_units"


@pytest.mark.parametrize("bad", ["..", "a/b", "", ".", "x\x00y"])
def test_names_cannot_climb_out_of_their_folder(bad):
    with pytest.raises(ValueError, match="not a safe path component"):
        StoreLayout("/data/store").dataset_dir(bad)


def test_media_keeps_a_relative_source_path_but_refuses_escapes():
    L = StoreLayout("s3://b/s")
    assert L.media("ego", "videos/day 1/a.mp4") == "s3://b/s/episodes/ego/media/videos/day 1/a.mp4"
    with pytest.raises(ValueError):
        L.media("ego", "videos/../../x.mp4")


def test_no_other_module_spells_a_store_path():
    """Paths under a root come from pipeline/layout.py only: no other module names the store's folders."""
    spelled = re.compile(
        r"""["'](_units|_done\.json|shard_markers|_quarantine|_work)["']|"""
        r"""storage\.join\([\w.]+,\s*["'](episodes|quality|mixtures|labels|lam|_cache)["']"""
    )
    pkg = Path(__file__).parents[2]
    sources = [p for base in ("pipeline", "villax_models") for p in (pkg / base).rglob("*.py") if p.name != "layout.py"]
    offenders = [
        f"{p.relative_to(pkg)}:{i}"
        for p in sources
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if spelled.search(line)
    ]
    assert offenders == []
