"""experiments/lam_seeds.py: the over-seeds table and claim tally from lam_science.py's --json files."""

from __future__ import annotations

import copy
import json
import os

import pytest

from experiments import lam_seeds

RESULTS = os.path.join(os.path.dirname(__file__), "..", "..", "experiments", "results")
DEFAULT0 = os.path.join(RESULTS, "lam_default_seed0.json")
DISTRACTORS0 = os.path.join(RESULTS, "lam_distractors_seed0.json")


def _seed_one(tmp_path, flip: str) -> str:
    """seed 0's run relabelled as seed 1, its full LAM's seen pre-VQ probe moved to 0.7 and ``flip`` failed."""
    doc = json.load(open(DEFAULT0))
    other = copy.deepcopy(doc)
    other["config"]["seed"] = 1
    other["results"]["full"]["probe_seen_pre_vq"] = 0.7
    for c in other["claims"]:
        if c["claim"].startswith(flip):
            c["holds"] = False
    path = tmp_path / "seed1.json"
    path.write_text(json.dumps(other))
    return str(path)


def test_table_means_and_claims_over_seeds(tmp_path, capsys):
    seed0 = json.load(open(DEFAULT0))
    text = lam_seeds.main([_seed_one(tmp_path, "probe (full LAM, pre-VQ, seen)"), DEFAULT0])
    assert text == capsys.readouterr().out.rstrip("\n")
    full0 = seed0["results"]["full"]["probe_seen_pre_vq"]
    seen = text.split("\n\n")[0]
    assert "| probe L1 seen (pre-VQ) | seed 0 | seed 1 | mean |" in seen  # ordered by seed
    assert f"| full | {full0:.4f} | 0.7000 | {(full0 + 0.7) / 2:.4f} |" in seen
    pixels = seed0["results"]["raw_pixels"]["probe_seen_pre_vq"]
    assert f"| raw pixels: frame t + difference (control) | {pixels:.4f} | {pixels:.4f} | {pixels:.4f} |" in seen
    lines = [line for line in text.splitlines() if line.startswith("- ")]
    assert len(lines) == len(seed0["claims"])
    assert lines[0].startswith("- does NOT hold: probe (full LAM, pre-VQ, seen)") and "(1/2 seeds;" in lines[0]
    assert all(line.startswith("- HOLDS") and "(2/2 seeds;" in line for line in lines[1:] if "post-VQ, seen" in line)
    assert "| probe L1 seen (post-VQ) |" in text and "| probe L1 unseen C (pre-VQ) |" in text
    assert "hardware: AMD EPYC" in text


def test_runs_of_different_worlds_or_the_same_seed_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"settings differ .* in \['distractors'\]"):
        lam_seeds.main([DEFAULT0, DISTRACTORS0])
    with pytest.raises(ValueError, match="two runs of the same seed"):
        lam_seeds.main([DEFAULT0, DEFAULT0])
