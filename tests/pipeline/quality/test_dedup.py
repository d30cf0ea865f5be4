"""Near-duplicate search over per-frame hashes."""

from __future__ import annotations

import numpy as np

from pipeline.quality.dedup import HashRecord, find_duplicates


def _flip(h: np.ndarray, bits: int, rng) -> np.ndarray:
    out = h.copy().view(np.uint64)
    for i in range(len(out)):
        for b in rng.choice(64, bits, replace=False):
            out[i] ^= np.uint64(1) << np.uint64(int(b))
    return out.view(np.int64)


def test_exact_and_perturbed_copies_found_others_not():
    rng = np.random.default_rng(0)
    base = [rng.integers(-(2**62), 2**62, 16, dtype=np.int64) for _ in range(30)]
    recs = [HashRecord(f"e{i:02d}", 100, h, blur=100.0) for i, h in enumerate(base)]
    recs.append(HashRecord("copy", 100, base[3].copy(), blur=100.0))
    recs.append(HashRecord("reenc", 104, _flip(base[7], 2, rng), blur=50.0))
    recs.append(HashRecord("far", 100, _flip(base[9], 20, rng), blur=50.0))
    recs.append(HashRecord("longer", 200, base[11].copy(), blur=50.0))  # length differs by 50%
    dups = find_duplicates(recs, 6.0, 0.1)
    assert dups["e03"] == ("copy", 0.0)  # equally sharp: the smaller episode_id is kept
    assert dups["reenc"] == ("e07", 2.0)  # the sharper copy is kept
    assert "far" not in dups and "longer" not in dups and "e09" not in dups
    assert len(dups) == 2


def test_states_must_match_for_robot_duplicates():
    h = np.arange(16, dtype=np.int64) * 7919
    s1 = np.zeros((4, 3))
    s2 = np.ones((4, 3))
    recs = [HashRecord("a", 50, h, s1, 10.0), HashRecord("b", 50, h.copy(), s2, 5.0)]
    assert find_duplicates(recs, 6.0, 0.1, state_scale=np.ones(3), state_rel=0.05) == {}
    recs[1].state_sig = s1 + 0.001
    assert find_duplicates(recs, 6.0, 0.1, state_scale=np.ones(3), state_rel=0.05) == {"b": ("a", 0.0)}


def test_constant_state_dims_do_not_dilute_the_state_check():
    h = np.arange(16, dtype=np.int64) * 7919
    s1 = np.zeros((4, 7))
    s2 = s1.copy()
    s2[:, 0] = 0.2  # the one varying dimension differs by 0.2 spreads
    recs = [HashRecord("a", 50, h, s1, 10.0), HashRecord("b", 50, h.copy(), s2, 5.0)]
    scale = np.array([1.0] + [np.nan] * 6)  # dims 1..6 constant in the dataset
    assert find_duplicates(recs, 6.0, 0.1, state_scale=scale, state_rel=0.05) == {}
    assert find_duplicates(recs, 6.0, 0.1, state_scale=np.ones(7), state_rel=0.05) != {}  # diluted: 0.2/7
