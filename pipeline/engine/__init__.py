"""The one execution layer every stage goes through (see docs/architecture.md).

    plan units -> fingerprint -> skip units whose marker matches -> fan out (Ray tasks / in process)
    -> each unit writes its files, then its marker -> reconcile counts (read = written + dropped + quarantined)

:mod:`~pipeline.engine.units` (WorkUnit, UnitOutcome, Counts), :mod:`~pipeline.engine.ledger` (the
marker-last commit protocol and the reader's view of committed files), :mod:`~pipeline.engine.executors`
(where units run), :mod:`~pipeline.engine.run` (the loop) and :mod:`~pipeline.engine.lease` (one writer per
output scope: a second run writing the same scope is refused, naming the holder).
"""

from pipeline.engine.context import RunContext, StageResult
from pipeline.engine.executors import InProcess, RayTasks, describe_error, driver_node_id
from pipeline.engine.ledger import UnitLedger, counts_of
from pipeline.engine.run import UnitFailed, UnitRun, commit_unit, run_units
from pipeline.engine.units import Counts, ReconcileError, UnitOutcome, WorkUnit

__all__ = [
    "RunContext",
    "StageResult",
    "WorkUnit",
    "UnitOutcome",
    "Counts",
    "ReconcileError",
    "UnitLedger",
    "counts_of",
    "run_units",
    "UnitRun",
    "UnitFailed",
    "commit_unit",
    "InProcess",
    "RayTasks",
    "describe_error",
    "driver_node_id",
]
