"""Near-duplicate episodes / clips of one dataset from their per-frame perceptual hashes (cross-episode pass).

Each episode carries ``imagehash.phash`` values of up to K evenly spaced frames (same relative positions
for every episode). Two episodes are near-duplicates when they have the same number of hashed frames,
lengths within ``length_tol``, a mean aligned Hamming distance <= ``max_hamming`` (of 64 bits) and - when
both have states - states at aligned positions within ``state_rel`` x the dataset's state spread (mean
over the dimensions that vary in the dataset).

Candidates come from locality-sensitive keys (bit sampling across all hashed frames, see :func:`_keys`),
not all pairs, so the cost grows with the number of similar-looking episodes rather than with n^2;
each bucket is verified vectorised. Recall is probabilistic near the threshold (see :func:`_keys`);
exact copies are always found. Of each group of duplicates the
sharpest copy (highest median blur; ties: smallest episode_id) is kept; the others point to it.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from pipeline.quality.metrics import hamming


@dataclass
class HashRecord:
    episode_id: str
    num_steps: int
    hashes: np.ndarray  # int64 [K]
    state_sig: np.ndarray | None = None  # float [P, Ds] states at evenly spaced positions
    blur: float | None = None


def _keys(h: np.ndarray) -> list[tuple]:
    """Bit-sampling LSH keys of an episode signature: key p holds bits [p*b, (p+1)*b) of *every* hashed
    frame (b = max(2, ceil(32 / K)) so each key spans >= 32 bits), so a key is shared by two episodes
    only if they agree on those bits at all K positions. A copy whose frames differ by d bits each keeps
    a given key with probability ~(1 - d/64)^(bK); with 64/b keys, d = 4 is found ~98% of the time,
    d = 6 ~75%, while different episodes of one scene rarely share a key."""
    k = len(h)
    if k == 0:
        return []
    b = max(2, -(-32 // k))
    b = min(b, 64)
    u = np.asarray(h, np.int64).view(np.uint64)
    out = []
    for p in range(64 // b):
        vals = (u >> np.uint64(p * b)) & np.uint64((1 << b) - 1 if b < 64 else 0xFFFFFFFFFFFFFFFF)
        out.append((k, p, vals.tobytes()))
    return out


def find_duplicates(
    records: list[HashRecord],
    max_hamming: float,
    length_tol: float = 0.1,
    state_scale: np.ndarray | None = None,
    state_rel: float = 0.05,
) -> dict[str, tuple[str, float]]:
    """episode_id -> (kept twin's episode_id, mean Hamming distance) for every near-duplicate."""
    recs = [r for r in records if r.hashes is not None and len(r.hashes)]
    if len(recs) < 2:
        return {}
    buckets: dict[tuple, list[int]] = defaultdict(list)
    for i, r in enumerate(recs):
        for key in _keys(np.asarray(r.hashes, np.int64)):
            buckets[key].append(i)
    parent = list(range(len(recs)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    dist: dict[int, float] = {}
    checked: set[tuple[int, int]] = set()
    for members in buckets.values():
        if len(members) < 2:
            continue
        idx = np.asarray(sorted(set(members)))
        H = np.stack([np.asarray(recs[i].hashes, np.int64) for i in idx])
        lens = np.asarray([recs[i].num_steps for i in idx], np.float64)
        for a in range(len(idx) - 1):
            d = hamming(H[a][None, :], H[a + 1 :]).mean(axis=1)
            ratio = np.abs(lens[a + 1 :] - lens[a]) / np.maximum(np.maximum(lens[a + 1 :], lens[a]), 1)
            for off in np.flatnonzero((d <= max_hamming) & (ratio <= length_tol)):
                i, j = int(idx[a]), int(idx[a + 1 + off])
                if (i, j) in checked:
                    continue
                checked.add((i, j))
                if not _states_close(recs[i], recs[j], state_scale, state_rel):
                    continue
                ri, rj = find(i), find(j)
                if ri != rj:
                    parent[rj] = ri
                dd = float(d[off])
                dist[i] = min(dist.get(i, dd), dd)
                dist[j] = min(dist.get(j, dd), dd)
    groups: dict[int, list[int]] = defaultdict(list)
    for i in range(len(recs)):
        groups[find(i)].append(i)
    out: dict[str, tuple[str, float]] = {}
    for members in groups.values():
        if len(members) < 2:
            continue
        keep = min(members, key=lambda i: (-(recs[i].blur if recs[i].blur is not None else -1.0), recs[i].episode_id))
        for i in members:
            if i != keep:
                d = float(hamming(np.asarray(recs[i].hashes, np.int64), np.asarray(recs[keep].hashes, np.int64)).mean())
                out[recs[i].episode_id] = (recs[keep].episode_id, d)
    return out


def _states_close(a: HashRecord, b: HashRecord, scale: np.ndarray | None, rel: float) -> bool:
    """Mean |state difference| / spread over aligned positions and the dimensions with a finite
    ``scale`` (NaN marks a dimension to ignore) is at most ``rel``."""
    if a.state_sig is None or b.state_sig is None or scale is None:
        return True
    sa, sb = np.asarray(a.state_sig, np.float64), np.asarray(b.state_sig, np.float64)
    if sa.shape != sb.shape or sa.shape[-1] != len(scale):
        return False
    with np.errstate(invalid="ignore"):
        d = np.abs(sa - sb) / scale
    d = d[np.isfinite(d)]
    return bool(d.size == 0 or d.mean() <= rel)
