"""Pass 2: decide every episode of a unit from its measurements and write its scores and segments parts.

Runs after the dataset context (:mod:`pipeline.quality.context`) is known; the engine writes the unit's
marker after the parts (:mod:`pipeline.engine.ledger`). The marker's details carry the unit's counts
per decision and reason, which the dataset's record (``_done.json``) adds up.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any

from pipeline.engine import Counts, UnitOutcome, WorkUnit
from pipeline.quality.config import Thresholds
from pipeline.quality.decide import Decision, decide_episode
from pipeline.quality.facts import DatasetContext
from pipeline.quality.plan import rows_of
from pipeline.quality.results import write_parts
from pipeline.quality.scan import read_lowdim, read_measure, record_from_row

NOT_MEASURED = dict(num_frames=0, error="not measured", frames={})


def _summary(decisions: list[Decision]) -> dict[str, Any]:
    """Counts per decision, per reason (an episode may have several) and steps removed per reason."""
    by_decision: Counter = Counter()
    reasons: Counter = Counter()
    removed: Counter = Counter()
    for d in decisions:
        by_decision[d.row["decision"]] += 1
        reasons.update(filter(None, d.row["reason"].split(",")))
        removed.update(d.removed)
    segs = [s for d in decisions for s in d.segments]
    return dict(
        kept=sum(1 for d in decisions if d.row["decision"] != "drop"),
        segments=len(segs),
        kept_steps=int(sum(s["end_step"] - s["start_step"] for s in segs)),
        decisions=dict(by_decision),
        reasons=dict(reasons),
        removed_steps=dict(removed),
    )


@dataclass(frozen=True)
class DecideWork:
    """The decide pass of one unit, shipped to a Ray task (once per run: the context is shared).

    ``ctx`` holds no duplicates; each unit's own come in ``unit.payload["duplicates"]``, with
    ``episodes`` (Arrow IPC bytes), ``steps`` (its ingest unit's step parts) and ``measure`` (its
    measurement part, as the measure pass's marker lists it)."""

    root: str
    dataset_id: str
    thresholds_json: str
    ctx: DatasetContext

    def __call__(self, unit: WorkUnit) -> UnitOutcome:
        th = Thresholds.model_validate_json(self.thresholds_json)
        t0 = time.perf_counter()
        p = unit.payload
        episodes = rows_of(p["episodes"])
        meas = {r["episode_id"]: r for r in read_measure(p["measure"]).to_pylist()}
        need = [e["episode_id"] for e in episodes if e.get("has_state") or e.get("has_action")]
        lowdim = read_lowdim(p["steps"], need) if need else {}
        ctx = replace(self.ctx, duplicates=p["duplicates"])
        decisions = []
        for ep in episodes:
            m = meas.get(ep["episode_id"])
            states, actions = lowdim.get(ep["episode_id"], (None, None))
            decisions.append(
                decide_episode(
                    ep, record_from_row(m) if m else dict(NOT_MEASURED), ctx, th, actions=actions, states=states
                )
            )
        files = write_parts(
            self.root, self.dataset_id, unit.id, [d.row for d in decisions], [s for d in decisions for s in d.segments]
        )
        details = dict(ingest_unit=p["ingest_unit"], **_summary(decisions), seconds=time.perf_counter() - t0)
        kept = details["kept"]
        return UnitOutcome(
            files=files,
            counts=Counts(read=len(decisions), written=kept, dropped=len(decisions) - kept),
            details=details,
            items=len(decisions),
        )
