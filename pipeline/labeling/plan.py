"""Units of labelling work, as plain data: deterministic from the kept segments and the settings.

Frames and rows. A kept segment is ``[start, end)`` in episode steps (step i = frame i). With the
dataset's frame stride K and a stride phase p (0 <= p < K) the IDM sees the frame sequence

    f_k = start + p + k*K,  k = 0, 1, ...  while f_k < end

and every consecutive pair (f_k, f_{k+1}) gets one row: t = f_k, t_next = f_k + K. So a row exists for
every kept frame t whose successor t+K lies in the same segment (for the chosen phases; phases 0..K-1
together label every such frame). A (segment, phase) with fewer than two frames has no transition: it
is *not eligible* (reason ``shorter_than_one_transition``) and produces no row.

Units. Episodes are grouped per ingest unit, sorted by episode_id and chunked into groups of at most
``episodes_per_unit`` (the quality stage's rule, so a new ingest unit does not reshuffle old groups).
A *unit* is (group, phase): it owns one Parquet part and one marker. One decode job handles one group
and all of its pending phases, so a video is decoded once however many phases are labelled.

Agreement sample (fast mode). A deterministic score per sequence (:func:`check_score`) picks the
sequences that are also run in exact mode: those below ``agreement_fraction``, plus the dataset's
lowest-scoring one (:func:`first_check_key`), so even a small run reports an agreement.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from pipeline.engine import WorkUnit
from pipeline.fingerprint import fingerprint, stable_id

# Bump when the rows a unit produces change for the same inputs (forces every unit to be redone).
LABEL_FORMAT = 1

NOT_ELIGIBLE_SHORT = "shorter_than_one_transition"

# The episode columns a decode task needs (kept small: they travel with every task).
DECODE_EPISODE_COLUMNS = ("dataset_id", "episode_id", "source_uri", "num_steps", "videos")
# ... and what planning needs besides (units group episodes by their ingest unit).
PLAN_EPISODE_COLUMNS = (*DECODE_EPISODE_COLUMNS, "ingest_unit")

Phases = list[int] | Literal["all"] | None


@dataclass(frozen=True)
class LabelSequence:
    """One (segment, phase): the strided frame sequence the IDM labels as a whole."""

    episode_id: str
    segment_index: int
    start: int  # segment start step (inclusive)
    end: int  # segment end step (exclusive)
    phase: int
    stride: int

    @property
    def frames(self) -> range:
        return range(self.start + self.phase, self.end, self.stride)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def transitions(self) -> int:
        """Rows this sequence yields (frames t with t + K inside the segment)."""
        return max(0, self.n_frames - 1)

    def key(self) -> tuple[str, int, int]:
        return (self.episode_id, self.segment_index, self.phase)


@dataclass
class LabelUnit:
    dataset_id: str
    unit_id: str
    group: str  # "<ingest_unit>#<k>"
    phase: int
    stride: int
    sequences: list[LabelSequence]
    fingerprint: str = ""

    @property
    def eligible(self) -> int:
        return sum(s.transitions for s in self.sequences)

    @property
    def episodes(self) -> list[str]:
        return sorted({s.episode_id for s in self.sequences})

    @property
    def key(self) -> str:
        """What the unit is, for messages and its marker: ``<dataset>/<ingest unit>#<k>/p<phase>``."""
        return f"{self.dataset_id}/{self.group}/p{self.phase}"

    def work_unit(self) -> WorkUnit:
        return WorkUnit(self.unit_id, self.key, self.fingerprint)


@dataclass
class DecodeJob:
    """One decode task: the episodes of one group, for every pending unit (phase) of that group."""

    dataset_id: str
    group: str
    camera: str | None
    resolution: int
    episodes: dict[str, dict[str, Any] | None]  # episode_id -> episode row (None: not in the store)
    units: list[LabelUnit]
    always_check: frozenset = frozenset()  # sequence keys checked against exact mode whatever the sample

    @property
    def eligible(self) -> int:
        return sum(u.eligible for u in self.units)


@dataclass
class LabelPlan:
    """The labelling plan of one dataset: its units (every (group, phase) with a transition) and counts."""

    dataset_id: str
    stride: int
    phases: list[int]
    phases_skipped: list[int]  # asked for, but >= K for this dataset
    units: list[LabelUnit]
    groups: dict[str, list[str]]  # group -> episode ids (sorted)
    segments: int
    not_eligible: Counter = field(default_factory=Counter)  # reason -> (segment, phase) count
    missing_episodes: list[str] = field(default_factory=list)  # in the segment table, not in the store

    @property
    def eligible(self) -> int:
        return sum(u.eligible for u in self.units)


def resolve_phases(phases: Phases, stride: int) -> tuple[list[int], list[int]]:
    """(phases used, phases skipped because >= K). None -> [0]; "all" -> 0..K-1."""
    if phases is None:
        return [0], []
    if phases == "all":
        return list(range(stride)), []
    want = sorted(set(int(p) for p in phases))
    if any(p < 0 for p in want):
        raise ValueError(f"phases must be >= 0, got {want}")
    return [p for p in want if p < stride], [p for p in want if p >= stride]


def unit_id_for(dataset_id: str, group: str, phase: int) -> str:
    return stable_id(f"{dataset_id}|{group}|p{phase}")


def _fingerprint(unit: LabelUnit, extra: dict[str, Any]) -> str:
    return fingerprint(
        LABEL_FORMAT,
        unit.dataset_id,
        unit.group,
        unit.phase,
        unit.stride,
        [(s.episode_id, s.segment_index, s.start, s.end) for s in unit.sequences],
        extra,
    )


def check_score(seq: LabelSequence, dataset_id: str) -> float:
    """A deterministic uniform [0, 1) score per sequence: the agreement sample is the lowest scores."""
    h = hashlib.sha1(f"{dataset_id}|{seq.episode_id}|{seq.segment_index}|{seq.phase}".encode()).digest()
    return int.from_bytes(h[:8], "little") / 2**64


def is_check_sample(seq: LabelSequence, dataset_id: str, fraction: float) -> bool:
    """Deterministic ~fraction of sequences for the fast-vs-exact agreement measurement."""
    if fraction <= 0:
        return False
    return fraction >= 1 or check_score(seq, dataset_id) < fraction


def plan_dataset(
    dataset_id: str,
    segments: Iterable[dict[str, Any]],
    episodes: Iterable[dict[str, Any]],
    stride: int,
    phases: Phases = None,
    episodes_per_unit: int = 32,
    fingerprint_extra: dict[str, Any] | None = None,
) -> LabelPlan:
    """Plan one dataset. ``segments``: rows of schema segment; ``episodes``: rows of schema episode
    (at least episode_id and ingest_unit). Deterministic: same inputs, same units in the same order."""
    if stride < 1:
        raise ValueError(f"{dataset_id}: frame stride must be >= 1, got {stride}")
    use, skipped = resolve_phases(phases, stride)
    ep_rows = {e["episode_id"]: e for e in episodes}
    segs_by_ep: dict[str, list[dict[str, Any]]] = {}
    n_segments = 0
    for s in segments:
        segs_by_ep.setdefault(s["episode_id"], []).append(s)
        n_segments += 1
    missing = sorted(e for e in segs_by_ep if e not in ep_rows)
    by_iu: dict[str, list[str]] = {}
    for eid in segs_by_ep:
        iu = ep_rows[eid]["ingest_unit"] if eid in ep_rows else "_missing_"
        by_iu.setdefault(iu, []).append(eid)
    groups: dict[str, list[str]] = {}
    for iu in sorted(by_iu):
        eids = sorted(by_iu[iu])
        for k in range(0, len(eids), episodes_per_unit):
            groups[f"{iu}#{k // episodes_per_unit}"] = eids[k : k + episodes_per_unit]
    not_eligible: Counter = Counter()
    units: list[LabelUnit] = []
    for group, eids in groups.items():
        for phase in use:
            seqs = []
            for eid in eids:
                for s in sorted(segs_by_ep[eid], key=lambda r: r["segment_index"]):
                    seq = LabelSequence(
                        eid, int(s["segment_index"]), int(s["start_step"]), int(s["end_step"]), phase, stride
                    )
                    if seq.transitions == 0:
                        not_eligible[NOT_ELIGIBLE_SHORT] += 1
                        continue
                    seqs.append(seq)
            if not seqs:
                continue
            u = LabelUnit(dataset_id, unit_id_for(dataset_id, group, phase), group, phase, stride, seqs)
            u.fingerprint = _fingerprint(u, fingerprint_extra or {})
            units.append(u)
    return LabelPlan(dataset_id, stride, use, skipped, units, groups, n_segments, not_eligible, missing)


def decode_jobs(
    plan: LabelPlan,
    units: Sequence[LabelUnit],
    episodes: dict[str, dict[str, Any]],
    camera: str | None,
    resolution: int,
    always_check: frozenset = frozenset(),
) -> list[DecodeJob]:
    """Group the pending ``units`` of a plan into one decode job per episode group (plan order)."""
    by_group: dict[str, list[LabelUnit]] = {}
    for u in units:
        by_group.setdefault(u.group, []).append(u)
    jobs = []
    for group in plan.groups:
        if group not in by_group:
            continue
        eids = sorted({e for u in by_group[group] for e in u.episodes})
        jobs.append(
            DecodeJob(
                plan.dataset_id,
                group,
                camera,
                resolution,
                {e: _slim(episodes.get(e)) for e in eids},
                by_group[group],
                always_check,
            )
        )
    return jobs


def first_check_key(plan: LabelPlan) -> frozenset:
    """The dataset's sequence with the lowest agreement-sample score: fast mode always checks it, so even a
    small run reports an agreement (deterministic: the same sequence on every run)."""
    seqs = [s for u in plan.units for s in u.sequences]
    if not seqs:
        return frozenset()
    return frozenset([min(seqs, key=lambda s: check_score(s, plan.dataset_id)).key()])


def _slim(ep: dict[str, Any] | None) -> dict[str, Any] | None:
    """The episode columns decoding needs (keeps task arguments small)."""
    if ep is None:
        return None
    return {k: ep[k] for k in DECODE_EPISODE_COLUMNS if k in ep}
