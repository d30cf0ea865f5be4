"""Per-dataset normalisation statistics of state and action, computed streaming (two passes).

Pass 1 accumulates exact moments (count, mean and M2 merged with Chan's parallel formula in float64),
min and max per dimension. Pass 2 fills a fixed histogram of ``BINS`` bins per dimension spanning
[min, max] and reads q01/q99 from it, interpolating inside the bin.

Accuracy: count, mean, std (population, ddof=0), min and max are exact up to float64 rounding. A
quantile estimate lies in the histogram bin of the order statistic x_(floor(q(n-1))), so it is within
one bin width, (max - min) / BINS per dimension (< 0.05 % of the range with 2048 bins), of that order
statistic. numpy's default ('linear') quantile interpolates from there towards x_(floor(q(n-1))+1), so
the estimate is within one bin width plus that gap of numpy's value (the gap is what separates
neighbouring samples in the tail: small for many steps, larger for a few hundred). Memory is
O(dims x BINS), independent of the number of steps.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline import schema
from pipeline.store import EpisodeStore

BINS = 2048
QUANTILES = {"q01": 0.01, "q99": 0.99}


@dataclass
class Moments:
    """Exact streaming count / mean / M2 / min / max per dimension (mergeable)."""

    dim: int
    count: int = 0
    mean: np.ndarray = field(default=None)  # type: ignore[assignment]
    m2: np.ndarray = field(default=None)  # type: ignore[assignment]
    min: np.ndarray = field(default=None)  # type: ignore[assignment]
    max: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.mean is None:
            self.mean, self.m2 = np.zeros(self.dim), np.zeros(self.dim)
            self.min, self.max = np.full(self.dim, np.inf), np.full(self.dim, -np.inf)

    def update(self, x: np.ndarray) -> None:
        """Add a batch ``x`` [n, dim]."""
        if len(x) == 0:
            return
        x = np.asarray(x, np.float64)
        other = Moments(self.dim, len(x), x.mean(0), ((x - x.mean(0)) ** 2).sum(0), x.min(0), x.max(0))
        self.merge(other)

    def merge(self, o: Moments) -> None:
        if o.count == 0:
            return
        n = self.count + o.count
        delta = o.mean - self.mean
        self.mean = self.mean + delta * (o.count / n)
        self.m2 = self.m2 + o.m2 + delta**2 * (self.count * o.count / n)
        self.count = n
        self.min, self.max = np.minimum(self.min, o.min), np.maximum(self.max, o.max)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.count, 1))


class Histogram:
    """Fixed bins per dimension over [lo, hi] (from pass 1); quantiles read off the counts."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, bins: int = BINS):
        self.lo, self.hi, self.bins = np.asarray(lo, np.float64), np.asarray(hi, np.float64), bins
        self.width = np.where(self.hi > self.lo, (self.hi - self.lo) / bins, 1.0)
        self.counts = np.zeros((len(self.lo), bins), np.int64)

    def update(self, x: np.ndarray) -> None:
        if len(x) == 0:
            return
        x = np.asarray(x, np.float64)
        b = np.clip(((x - self.lo) / self.width).astype(np.int64), 0, self.bins - 1)  # [n, dim]
        flat = b + np.arange(len(self.lo))[None, :] * self.bins
        self.counts += np.bincount(flat.ravel(), minlength=self.counts.size).reshape(self.counts.shape)

    def quantile(self, q: float) -> np.ndarray:
        out = np.empty(len(self.lo))
        for d in range(len(self.lo)):
            c = self.counts[d]
            n = int(c.sum())
            if n == 0:
                out[d] = np.nan
                continue
            if self.hi[d] <= self.lo[d]:
                out[d] = self.lo[d]
                continue
            rank = q * (n - 1)  # 0-based position, as numpy's 'linear' method
            cum = np.cumsum(c)
            b = int(np.searchsorted(cum, rank, side="right"))
            b = min(b, self.bins - 1)
            below = cum[b] - c[b]
            frac = (rank - below + 0.5) / c[b] if c[b] else 0.5
            out[d] = min(max(self.lo[d] + (b + min(max(frac, 0.0), 1.0)) * self.width[d], self.lo[d]), self.hi[d])
        return out


def _summary(m: Moments, h: Histogram | None) -> dict[str, Any]:
    d = dict(
        count=int(m.count), dim=m.dim, mean=m.mean.tolist(), std=m.std.tolist(), min=m.min.tolist(), max=m.max.tolist()
    )
    for name, q in QUANTILES.items():
        d[name] = h.quantile(q).tolist() if h is not None else list(d["min" if q < 0.5 else "max"])
    return d


def compute_stats(batches: Callable[[], Iterable[dict[str, np.ndarray | None]]], bins: int = BINS) -> dict[str, Any]:
    """Two streaming passes over ``batches()`` (a callable returning an iterable of {'state': [n, Ds],
    'action': [n, Da]} arrays). Returns {'state': {...}, 'action': {...}} (None where absent)."""
    moments: dict[str, Moments] = {}
    for batch in batches():
        for key, x in batch.items():
            if x is None or x.size == 0:
                continue
            m = moments.setdefault(key, Moments(x.shape[1]))
            if x.shape[1] != m.dim:
                raise ValueError(f"{key}: dimension {x.shape[1]} differs from {m.dim} seen before")
            m.update(x)
    hists = {k: Histogram(m.min, m.max, bins) for k, m in moments.items() if m.count}
    if hists:
        for batch in batches():
            for key, x in batch.items():
                if key in hists and x is not None and x.size:
                    hists[key].update(x)
    return {
        key: (_summary(moments[key], hists.get(key)) if key in moments and moments[key].count else None)
        for key in ("state", "action")
    }


def stack_lists(values: pa.Array | pa.ChunkedArray) -> np.ndarray | None:
    """A list<float32> Arrow column (no nulls) -> float32 [n, d]."""
    col = values.combine_chunks() if isinstance(values, pa.ChunkedArray) else values
    if len(col) == 0:
        return None
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
    return flat.reshape(len(col), -1) if len(flat) else np.zeros((len(col), 0), np.float32)


def dataset_stats(
    root: str, dataset_id: str, segments: pa.Table, episode_ids: set[str], bins: int = BINS
) -> dict[str, Any]:
    """Statistics over every stored step inside a kept segment of the given episodes (the mixture uses
    the train-split episodes selected by ``fraction``), reading the committed step parts one at a time."""
    parts = EpisodeStore(root).files(dataset_id, "steps")
    wanted = pa.array(sorted(episode_ids), pa.string())
    segs = segments.filter(pc.is_in(segments["episode_id"], wanted)).select(["episode_id", "start_step", "end_step"])

    def batches() -> Iterator[dict[str, np.ndarray | None]]:
        for uri in parts:
            t = schema.read(
                uri,
                "step",
                columns=["episode_id", "step_index", "state", "action"],
                filters=pc.field("episode_id").isin(wanted),
            )
            if not len(t):
                continue
            keys = t.select(["episode_id", "step_index"]).append_column("_row", pa.array(np.arange(len(t)), pa.int64()))
            j = keys.join(segs, "episode_id", join_type="inner")
            step = j["step_index"].cast(pa.int64())
            inside = pc.and_(pc.greater_equal(step, j["start_step"]), pc.less(step, j["end_step"]))
            rows = np.unique(j.filter(inside)["_row"].to_numpy())
            t = t.take(pa.array(rows, pa.int64()))
            out = {}
            for col in ("state", "action"):
                c = t[col].combine_chunks()
                c = c.filter(pc.is_valid(c)) if c.null_count else c
                out[col] = stack_lists(c)
            yield out

    return compute_stats(batches, bins)
