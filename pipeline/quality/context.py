"""Between the passes: the dataset-wide context the decisions need, from every unit's measurements.

The context is small whatever the dataset size: per-episode hashes and median blur, and a bounded
sample of state/action rows for robust statistics (at most ``LOWDIM_SAMPLE_BUDGET`` rows are kept while
the measurement parts are read, a few at a time, in plan order, so the result does not depend on
timing). Near-duplicates are found here (:mod:`pipeline.quality.dedup`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa

from pipeline.fingerprint import fingerprint
from pipeline.quality import metrics as M
from pipeline.quality.config import Resolved, Thresholds
from pipeline.quality.dedup import HashRecord, find_duplicates
from pipeline.quality.facts import DatasetContext
from pipeline.quality.scan import read_measure

LOWDIM_SAMPLE_BUDGET = 200_000
READ_AHEAD = 8  # measurement parts fetched at once (object stores: latency-bound), in plan order
COLUMNS = [
    "episode_id",
    "num_steps",
    "num_frames",
    "blur",
    "dark_px",
    "bright_px",
    "hashes",
    "state_sig",
    "state_sample",
    "action_sample",
]

T = TypeVar("T")


def judged_blur(row: dict[str, Any], th: Thresholds) -> float | None:
    """The episode's median blur over frames that are neither dark nor over-exposed (as decide does); None if none."""
    n = int(row["num_frames"] or 0)
    if not n:
        return None
    blur = np.asarray(row["blur"][:n], np.float64)
    ok = (np.asarray(row["dark_px"][:n]) < th.dark_pixel_fraction) & (
        np.asarray(row["bright_px"][:n]) < th.overexposed_pixel_fraction
    )
    b = blur[ok]
    b = b[np.isfinite(b)]
    return float(np.median(b)) if b.size else None


class _Reservoir:
    """Keeps at most ``budget`` rows (uniform, deterministic) of a stream of row blocks."""

    def __init__(self, budget: int, seed: int = 0):
        self.budget, self.rng, self.parts, self.n = budget, np.random.default_rng(seed), [], 0

    def add(self, rows: np.ndarray) -> None:
        if rows is None or not len(rows):
            return
        self.parts.append(rows)
        self.n += len(rows)
        if self.n > 2 * self.budget:
            allr = np.concatenate(self.parts)
            keep = self.rng.choice(len(allr), self.budget, replace=False)
            self.parts, self.n = [allr[np.sort(keep)]], self.budget

    def rows(self) -> np.ndarray | None:
        if not self.parts:
            return None
        dims = {p.shape[1] for p in self.parts}
        if len(dims) != 1:  # mixed dimensionality in one dataset: keep the most common
            common = Counter(p.shape[1] for p in self.parts).most_common(1)[0][0]
            self.parts = [p for p in self.parts if p.shape[1] == common]
        return np.concatenate(self.parts)


def _sample(rows: list | None) -> np.ndarray | None:
    if not rows:
        return None
    try:
        return np.asarray(rows, np.float64)
    except ValueError:
        return None


def _ordered(fn: Callable[[str], T], items: Iterable[str], ahead: int = READ_AHEAD) -> Iterator[T]:
    """``fn`` over ``items`` on a few threads, results in order, at most ``ahead`` held at once."""
    items = list(items)
    with ThreadPoolExecutor(max(1, min(ahead, len(items)))) as pool:
        pending = [pool.submit(fn, x) for x in items[:ahead]]
        for i in range(len(items)):
            result = pending.pop(0).result()
            if i + ahead < len(items):
                pending.append(pool.submit(fn, items[i + ahead]))
            yield result


def _stats(res: _Reservoir) -> dict[str, np.ndarray] | None:
    rows = res.rows()
    return M.robust_stats(rows) if rows is not None else None


def build_context(
    measure_parts: list[str], resolved: Resolved, requires_language: bool, stride: int = 1
) -> tuple[DatasetContext, str]:
    """The dataset context from the measurement parts (in plan order) and its hash (part of every
    decide unit's fingerprint); ``stride``: the registry's frame stride K."""
    th = resolved.thresholds
    recs: list[HashRecord] = []
    blurs: list[float] = []
    st_res, ac_res = _Reservoir(LOWDIM_SAMPLE_BUDGET, 1), _Reservoir(LOWDIM_SAMPLE_BUDGET, 2)
    table: pa.Table
    for table in _ordered(lambda u: read_measure(u, COLUMNS), measure_parts):
        for row in table.to_pylist():
            b = judged_blur(row, th)
            if b is not None:
                blurs.append(b)
            st_res.add(_sample(row["state_sample"]))
            ac_res.add(_sample(row["action_sample"]))
            if row["hashes"]:
                recs.append(
                    HashRecord(
                        row["episode_id"],
                        int(row["num_steps"]),
                        np.asarray(row["hashes"], np.int64),
                        _sample(row["state_sig"]),
                        b,
                    )
                )
    st, ac = _stats(st_res), _stats(ac_res)
    dups = {}
    if th.duplicate_hamming is not None:
        # constant state dimensions (zeros, a fixed gripper) say nothing about sameness: left out
        scale = np.where(st["varying"], st["scale"], np.nan) if st is not None else None
        dups = find_duplicates(recs, th.duplicate_hamming, th.duplicate_length_tol, scale, th.duplicate_state_rel)
    ctx = DatasetContext(
        kind=resolved.kind,
        requires_language=requires_language,
        stride=stride,
        blur_median=float(np.median(blurs)) if blurs else None,
        num_episodes=len(blurs),
        state_stats=st,
        action_stats=ac,
        duplicates=dups,
    )
    return ctx, context_hash(ctx)


def context_hash(ctx: DatasetContext) -> str:
    def enc(st):
        return None if st is None else {k: np.round(np.asarray(v, np.float64), 9).tolist() for k, v in st.items()}

    return fingerprint(
        dict(
            kind=ctx.kind,
            lang=ctx.requires_language,
            stride=ctx.stride,
            blur=ctx.blur_median,
            n=ctx.num_episodes,
            st=enc(ctx.state_stats),
            ac=enc(ctx.action_stats),
            dups=sorted(ctx.duplicates.items()),
        )
    )
