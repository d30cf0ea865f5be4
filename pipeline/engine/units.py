"""What the engine moves around: a work unit, what it produced, and the counts that must reconcile."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import VillaxError


@dataclass(frozen=True)
class WorkUnit:
    """One piece of a stage's work: a source file, a group of episodes, a shard, a DAG node.

    ``id`` names the unit's marker and part files, so it must be stable across runs (derive it with
    :func:`pipeline.fingerprint.stable_id` from ``key``). ``fingerprint`` covers everything the unit's
    outputs depend on; a marker with another fingerprint is redone. ``payload`` is what the worker needs
    beyond the key: small and picklable (Ray ships it to another node).
    """

    id: str
    key: str
    fingerprint: str
    payload: Any = None


class ReconcileError(VillaxError):
    """Counts that should add up do not: a bug, never bad data."""


@dataclass
class Counts:
    """``read = written + dropped + quarantined``, per unit and per run."""

    read: int = 0
    written: int = 0
    dropped: int = 0
    quarantined: int = 0

    def check(self, where: str) -> Counts:
        if self.read != self.written + self.dropped + self.quarantined:
            raise ReconcileError(
                f"{where}: counts do not reconcile: read {self.read} != written {self.written} + "
                f"dropped {self.dropped} + quarantined {self.quarantined}"
            )
        return self

    def __add__(self, other: Counts) -> Counts:
        return Counts(
            self.read + other.read,
            self.written + other.written,
            self.dropped + other.dropped,
            self.quarantined + other.quarantined,
        )

    def to_dict(self) -> dict[str, int]:
        return dict(read=self.read, written=self.written, dropped=self.dropped, quarantined=self.quarantined)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Counts:
        return cls(
            int(d.get("read", 0)), int(d.get("written", 0)), int(d.get("dropped", 0)), int(d.get("quarantined", 0))
        )


@dataclass
class UnitOutcome:
    """What one unit produced: its files by table (URIs it wrote), its counts, and facts for its marker.

    ``files`` lists every file the unit owns, so readers find them through the marker and a rerun with
    another plan can delete them; ``items`` is the unit of throughput (frames, episodes, clips).
    """

    files: dict[str, list[str]] = field(default_factory=dict)
    counts: Counts = field(default_factory=Counts)
    details: dict[str, Any] = field(default_factory=dict)
    items: int = 0
    sizes: dict[str, int] = field(default_factory=dict)  # sizes the unit knows (saves a HEAD per file)
