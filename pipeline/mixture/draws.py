"""Deterministic weighted draws: which clips go to which split, how many draws each dataset gets,
and the shuffled order of all draws. Everything here is a pure function of (spec, clip indices,
episode rows); no I/O.

- Split by episode: an episode is in ``val`` when hash(seed, episode_id) < split.val, so no episode
  is in both and the assignment is stable when other datasets or weights change.
- ``fraction``: an episode is used when an independent hash(seed, episode_id) < fraction.
- Draws per split: N_split x share, apportioned by largest remainder (so every dataset's realised
  share is within 1/N_split of its share among the datasets that have clips in that split).
  N is ``total_clips`` (val gets round(total x split.val)) or, with ``auto``, the clips available.
  ``weighting: by_size`` apportions by weight x the dataset's clips in that split (Octo's
  balance_weights), so ``auto`` + by_size draws every available clip exactly once.
- A dataset with fewer clips than draws repeats clips (each clip floor(n/P) or ceil(n/P) times, noted);
  with more, it draws a random subset. Each dataset draws from its own seeded generator, so a change
  to one dataset's weight changes only how many clips the others draw, not which order they come in.
- The draws of a split are shuffled together (one permutation from the seed) and cut into shards of
  near-equal size, so datasets mix within and across shards (:class:`SplitShards` turns shard k's
  draws into its sample dicts).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.mixture.clips import ClipParams
from pipeline.mixture.spec import DatasetEntry, MixtureSpec

SPLITS = ("train", "val")
_SPLIT_CODE = {"train": 1, "val": 2}
# The episode columns planning and the shard samples read (the rest of an episode row is not needed).
SAMPLE_EPISODE_COLUMNS = [
    "episode_id",
    "dataset_id",
    "source_uri",
    "num_steps",
    "control_hz",
    "language",
    "cameras",
    "has_state",
    "has_action",
    "state_dim",
    "action_dim",
    "videos",
    "ingest_unit",
]


def unit_hash(seed: int, tag: str, key: str) -> float:
    """A uniform number in [0, 1) from (seed, tag, key); stable across runs, machines and Python versions."""
    d = hashlib.blake2b(f"{seed}|{tag}|{key}".encode(), digest_size=8).digest()
    return int.from_bytes(d, "big") / 2.0**64


def split_of(episode_id: str, seed: int, val_ratio: float) -> str:
    return "val" if unit_hash(seed, "split", episode_id) < val_ratio else "train"


def episode_selected(episode_id: str, seed: int, fraction: float) -> bool:
    return fraction >= 1.0 or unit_hash(seed, "fraction", episode_id) < fraction


def apportion(total: int, weights: list[float]) -> list[int]:
    """Largest-remainder apportionment of ``total`` by ``weights`` (ties: earlier first)."""
    s = sum(weights)
    if total <= 0 or s <= 0:
        return [0] * len(weights)
    exact = [total * w / s for w in weights]
    out = [math.floor(x) for x in exact]
    order = sorted(range(len(weights)), key=lambda i: (-(exact[i] - out[i]), i))
    for i in order[: total - sum(out)]:
        out[i] += 1
    return out


def rng_for(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed & 0xFFFFFFFF, *keys]))


@dataclass
class DatasetInputs:
    """What planning needs from the store for one dataset (any of it may be missing: that is a status)."""

    episodes: pa.Table | None = None  # episode rows (schema: episode), None: not ingested
    clips: pa.Table | None = None  # clip index rows, None: no kept segments
    report: dict[str, Any] = field(default_factory=dict)
    segments_note: str = ""
    clip_index_uri: str = ""


@dataclass
class MixtureDatasetPlan:
    """One dataset of a mixture, resolved: its clip pools per split, share, draw counts and notes."""

    entry: DatasetEntry
    index: int
    kind: str
    control_hz: float
    params: ClipParams
    cameras: list[str]
    status: str = "ok"  # ok | zero_weight | not_ingested | no_segments | no_clips
    episodes: int = 0
    clips_indexed: int = 0
    clips_available: int = 0
    share: float = 0.0  # the spec's share (by_size: weight x clips available)
    pools: dict[str, pa.Table] = field(default_factory=dict)  # split -> clip rows (+ camera)
    draws: dict[str, int] = field(default_factory=lambda: {s: 0 for s in SPLITS})
    notes: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def dataset_id(self) -> str:
        return self.entry.dataset_id

    def pool_size(self, split: str) -> int:
        p = self.pools.get(split)
        return len(p) if p is not None else 0


@dataclass
class MixturePlan:
    """The resolved mixture: every dataset's plan and the number of draws per split."""

    spec: MixtureSpec
    datasets: list[MixtureDatasetPlan]
    totals: dict[str, int]
    notes: list[str]

    def realised_share(self, dp: MixtureDatasetPlan, split: str = "train") -> float:
        return dp.draws[split] / self.totals[split] if self.totals[split] else 0.0

    def dataset(self, dataset_id: str) -> MixtureDatasetPlan:
        return next(d for d in self.datasets if d.dataset_id == dataset_id)


def _choose_cameras(episodes: pa.Table, prefer: list[str]) -> dict[str, str | None]:
    out = {}
    for eid, cams in zip(episodes["episode_id"].to_pylist(), episodes["cameras"].to_pylist()):
        cams = cams or []
        pick = next((c for c in prefer if c in cams), None) if prefer else (cams[0] if cams else None)
        out[eid] = pick
    return out


def _pools(dp: MixtureDatasetPlan, inputs: DatasetInputs, spec: MixtureSpec) -> None:
    """Filter the clip index by fraction, camera and max_clips, then split by episode."""
    e = dp.entry
    clips = inputs.clips
    eps = inputs.episodes
    camera = _choose_cameras(eps, dp.cameras)
    no_cam = sorted(k for k, v in camera.items() if v is None)
    if no_cam:
        dp.notes.append(
            f"{e.dataset_id}: {len(no_cam)} episode(s) have none of the cameras {dp.cameras} "
            f"(e.g. {no_cam[0]}): skipped"
        )
    eids = clips["episode_id"].to_pylist()
    uniq = sorted(set(eids))
    use = {u: camera.get(u) is not None and episode_selected(u, spec.seed, e.fraction) for u in uniq}
    mask = np.fromiter((use[x] for x in eids), bool, len(eids))
    idx = np.flatnonzero(mask)
    if e.max_clips is not None and len(idx) > e.max_clips:
        pick = rng_for(spec.seed, dp.index, 99).permutation(len(idx))[: e.max_clips]
        idx = idx[np.sort(pick)]
        dp.notes.append(f"{e.dataset_id}: max_clips {e.max_clips} keeps {e.max_clips} of {int(mask.sum())} clips")
    sel = clips.take(pa.array(idx, pa.int64()))
    sel_eids = [eids[i] for i in idx]
    sel = sel.append_column("camera", pa.array([camera[x] for x in sel_eids], pa.string()))
    split = {u: split_of(u, spec.seed, spec.split.val) for u in set(sel_eids)}
    labels = np.array([split[x] for x in sel_eids], dtype=object)
    for s in SPLITS:
        dp.pools[s] = sel.filter(pa.array(labels == s)) if len(sel) else sel
    dp.clips_available = len(sel)
    n_ep = {s: len({x for x in sel_eids if split[x] == s}) for s in SPLITS}
    if dp.clips_available and spec.split.val > 0 and n_ep["val"] == 0:
        dp.notes.append(
            f"{e.dataset_id}: none of its {n_ep['train']} used episode(s) fell in the val split: no val clips from it"
        )


def _plan_dataset(e: DatasetEntry, registry, inp: DatasetInputs, spec: MixtureSpec) -> MixtureDatasetPlan:
    """One dataset's status, notes and clip pools (nothing about the other datasets yet)."""
    reg = registry.get(e.dataset_id)
    stride = e.stride or reg.frame_stride
    params = ClipParams(spec.clip_frames, stride, e.hop)
    dp = MixtureDatasetPlan(e, reg.index, reg.kind, reg.control_hz, params, list(e.cameras or reg.cameras[:1]))
    dp.report = inp.report
    if inp.episodes is None or len(inp.episodes) == 0:
        dp.status = "not_ingested"
        dp.notes.append(
            f"{e.dataset_id}: not ingested (no episodes in the store): its weight {e.weight:g} is not drawn"
        )
    elif inp.clips is None:
        dp.status = "no_segments"
        dp.episodes = len(inp.episodes)
        dp.notes.append(f"{e.dataset_id}: no kept segments: {inp.segments_note or 'quality output missing'}")
    else:
        dp.episodes = len(inp.episodes)
        dp.clips_indexed = len(inp.clips)
        r = inp.report
        if r.get("episodes_with_segments", 1) == 0:
            dp.notes.append(f"{e.dataset_id}: the quality stage kept no segment of its {dp.episodes} episode(s)")
        if r.get("episodes_too_short"):
            ex = ", ".join(r.get("too_short_examples", []))
            dp.notes.append(
                f"{e.dataset_id}: {r['episodes_too_short']} episode(s) shorter than one clip "
                f"({params.span} steps = {spec.clip_frames} frames at K={stride}) give no clips "
                f"(e.g. {ex})"
            )
        if r.get("segments_unknown_episode"):
            dp.notes.append(
                f"{e.dataset_id}: {r['segments_unknown_episode']} kept segment(s) name episodes "
                "not in the store (stale quality output?): ignored"
            )
        if r.get("segments_clamped"):
            dp.notes.append(f"{e.dataset_id}: {r['segments_clamped']} segment(s) end past their episode: clamped")
        _pools(dp, inp, spec)
        if dp.clips_available == 0:
            dp.status = "no_clips"
            dp.notes.append(
                f"{e.dataset_id}: 0 usable clips (indexed {dp.clips_indexed}, fraction {e.fraction:g}): "
                "its weight is not drawn"
            )
    if e.weight == 0 and dp.status == "ok":
        dp.status = "zero_weight"
    return dp


def _shares(plans: list[MixtureDatasetPlan], spec: MixtureSpec) -> list[str]:
    """Set every dataset's share of the weight; notes on weighted datasets that give no clips."""
    raw = [(d.entry.weight * (d.clips_available if spec.weighting == "by_size" else 1.0)) for d in plans]
    tot = sum(raw)
    for d, w in zip(plans, raw):
        d.share = w / tot if tot else 0.0
    missing = [d for d in plans if d.entry.weight > 0 and d.status != "ok"]
    if missing and len(missing) == sum(1 for d in plans if d.entry.weight > 0):
        return ["no weighted dataset of the mixture gives clips: nothing to draw"]
    if missing:
        lost = sum(d.entry.weight for d in missing) / sum(d.entry.weight for d in plans)
        return [
            f"{len(missing)} weighted dataset(s) give no clips ({', '.join(d.dataset_id for d in missing)}; "
            f"{lost:.2%} of the weight): the other shares are renormalised"
        ]
    return []


def _apportion_split(plans: list[MixtureDatasetPlan], spec: MixtureSpec, s: str, notes: list[str]) -> int:
    """Set every dataset's draws in split ``s``; returns the split's total."""
    eligible = [d for d in plans if d.status == "ok" and d.pool_size(s) > 0]
    if spec.total_clips == "auto":
        n = sum(d.pool_size(s) for d in eligible)
    else:
        n_val = round(spec.total_clips * spec.split.val)
        n = n_val if s == "val" else spec.total_clips - n_val
        if not eligible and n:
            notes.append(f"{s}: no dataset has clips in this split: 0 of {n} {s} draws made")
            n = 0
    # by_size: in proportion to the clips each dataset has in this split (auto: each clip once)
    counts = apportion(
        n, [d.entry.weight * d.pool_size(s) if spec.weighting == "by_size" else d.share for d in eligible]
    )
    for d, c in zip(eligible, counts):
        d.draws[s] = c
        p = d.pool_size(s)
        if c > p:
            d.notes.append(f"{d.dataset_id}: {s}: {c} draws from {p} clips: each clip repeats ~{c / p:.1f}x")
    return sum(counts)


def plan_mixture(spec: MixtureSpec, registry, inputs: dict[str, DatasetInputs]) -> MixturePlan:
    """Resolve the spec against the available clips: pools, shares and draw counts per split."""
    plans = [_plan_dataset(e, registry, inputs.get(e.dataset_id, DatasetInputs()), spec) for e in spec.datasets]
    notes = _shares(plans, spec)
    totals = {s: _apportion_split(plans, spec, s, notes) for s in SPLITS}
    return MixturePlan(spec, plans, totals, notes)


@dataclass
class Draws:
    """The shuffled draws of one split: per position, the dataset (position in plan.datasets),
    the row in that dataset's pool and the repetition number."""

    dataset: np.ndarray
    row: np.ndarray
    rep: np.ndarray

    def __len__(self) -> int:
        return len(self.dataset)


def draw(plan: MixturePlan, split: str) -> Draws:
    seed = plan.spec.seed
    ds, rows, reps = [], [], []
    for i, d in enumerate(plan.datasets):
        n, p = d.draws[split], d.pool_size(split)
        if n == 0:
            continue
        full, rem = divmod(n, p)
        r = rng_for(seed, d.index, _SPLIT_CODE[split])
        extra = r.permutation(p)[:rem]
        rows.append(np.concatenate([np.tile(np.arange(p), full), extra]))
        reps.append(np.concatenate([np.repeat(np.arange(full), p), np.full(rem, full)]))
        ds.append(np.full(n, i))
    if not ds:
        z = np.zeros(0, np.int64)
        return Draws(z, z, z)
    dsa, rowa, repa = (np.concatenate(x).astype(np.int64) for x in (ds, rows, reps))
    perm = rng_for(seed, 7, _SPLIT_CODE[split]).permutation(len(dsa))
    return Draws(dsa[perm], rowa[perm], repa[perm])


def shard_bounds(n: int, shard_samples: int) -> list[tuple[int, int]]:
    """[start, end) of each shard: ceil(n / shard_samples) shards of near-equal size."""
    if n == 0:
        return []
    k = math.ceil(n / shard_samples)
    edges = [round(i * n / k) for i in range(k + 1)]
    return list(zip(edges[:-1], edges[1:]))


def shard_name(split: str, k: int) -> str:
    """The name of split ``split``'s k-th shard (``<shard>`` in pipeline.layout's mixture templates)."""
    return f"{split}-{k:06d}"


def _slim_episode(row: dict[str, Any], camera: str) -> dict[str, Any]:
    return dict(
        episode_id=row["episode_id"],
        dataset_id=row["dataset_id"],
        source_uri=row["source_uri"],
        videos=[v for v in row["videos"] if v["camera"] == camera],
    )


class SplitShards:
    """The shards of one split: shard k's sample dicts, materialised one shard at a time (memory O(shard)).

    ``episodes`` maps dataset_id -> its episode rows (at least :data:`SAMPLE_EPISODE_COLUMNS`). Picklable:
    the shard writers (Ray tasks) get it once and materialise their own shard."""

    def __init__(self, plan: MixturePlan, split: str, episodes: dict[str, pa.Table]):
        self.plan, self.split, self.episodes = plan, split, episodes
        self.draws = draw(plan, split)
        self.bounds = shard_bounds(len(self.draws), plan.spec.shard_samples)
        self._index: dict[str, dict[str, int]] = {}

    def __len__(self) -> int:
        return len(self.bounds)

    def __getstate__(self) -> dict[str, Any]:
        return dict(self.__dict__, _index={})  # the row lookup is rebuilt where it is used

    def _episode_rows(self, dataset_id: str, eids: list[str]) -> list[dict[str, Any]]:
        t = self.episodes[dataset_id]
        if dataset_id not in self._index:
            self._index[dataset_id] = {e: i for i, e in enumerate(t["episode_id"].to_pylist())}
        idx = self._index[dataset_id]
        return t.take(pa.array([idx[e] for e in eids], pa.int64())).to_pylist()

    def samples(self, k: int) -> list[dict[str, Any]]:
        a, b = self.bounds[k]
        ds, rows, reps = self.draws.dataset[a:b], self.draws.row[a:b], self.draws.rep[a:b]
        out: list[dict[str, Any] | None] = [None] * (b - a)
        spec = self.plan.spec
        for i in np.unique(ds):
            pos = np.flatnonzero(ds == i)
            d = self.plan.datasets[int(i)]
            clips = d.pools[self.split].take(pa.array(rows[pos], pa.int64())).to_pylist()
            eps = self._episode_rows(d.dataset_id, [c["episode_id"] for c in clips])
            for p, clip, ep, rep in zip(pos, clips, eps, reps[pos]):
                out[p] = dict(
                    key=f"{d.index:04d}_{clip['episode_id']}_{clip['t0']:07d}_r{int(rep)}",
                    dataset_id=d.dataset_id,
                    dataset_index=d.index,
                    control_hz=float(ep["control_hz"]),
                    stride=d.params.stride,
                    clip_frames=spec.clip_frames,
                    episode_id=clip["episode_id"],
                    segment_index=int(clip["segment_index"]),
                    t0=int(clip["t0"]),
                    camera=clip["camera"],
                    rep=int(rep),
                    language=ep["language"],
                    has_state=bool(ep["has_state"]),
                    has_action=bool(ep["has_action"]),
                    state_dim=int(ep["state_dim"]),
                    action_dim=int(ep["action_dim"]),
                    ingest_unit=ep["ingest_unit"],
                    episode=_slim_episode(ep, clip["camera"]),
                )
        return out  # type: ignore[return-value]
