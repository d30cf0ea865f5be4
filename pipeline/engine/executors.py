"""Where units run: in this process, or as Ray tasks on any node of the cluster.

Both yield ``(unit_id, result, error)`` in completion order; ``error`` is a one-line message (the
VillaxError's own text, or the exception type, message and the line that raised). Ray retries a task
whose worker or node died (``max_retries``), which is what makes a lost node survivable: every unit
rewrites only its own files and publishes its marker last, so a retried unit leaves no trace of the
lost attempt.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import ray
import ray.exceptions
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from pipeline.errors import VillaxError

Result = tuple[str, Any, str | None]


def describe_error(exc: BaseException) -> str:
    """One line for a unit's failure: the cause's own message for our errors, else type, message, origin."""
    cause = exc
    if isinstance(exc, ray.exceptions.RayTaskError) and exc.cause is not None:
        cause = exc.cause
    if isinstance(cause, VillaxError):
        return str(cause)
    frames = traceback.extract_tb(cause.__traceback__) if cause.__traceback__ else []
    where = f" (at {frames[-1].filename.rsplit('/', 1)[-1]}:{frames[-1].lineno})" if frames else ""
    text = str(cause).splitlines()[0] if str(cause) else ""
    return f"{type(cause).__name__}: {text}{where}"


class Executor(Protocol):
    def map(self, fn: Callable, ledger: Any, work: Callable, units: list) -> Iterator[Result]: ...

    def cancel(self) -> None: ...


class InProcess:
    """Units one after another in this process (tiny stores, debugging, and where Ray is not wanted)."""

    def map(self, fn: Callable, ledger: Any, work: Callable, units: list) -> Iterator[Result]:
        for u in units:
            try:
                yield u.id, fn(ledger, work, u), None
            except Exception as exc:  # reported by the engine with the unit's key
                yield u.id, None, describe_error(exc)

    def cancel(self) -> None:
        pass


def _call(fn: Callable, ledger: Any, work: Callable, unit: Any) -> Any:
    """The Ray task: ``fn`` travels through the object store like ``ledger`` and ``work`` (once per map)."""
    return fn(ledger, work, unit)


def driver_node_id() -> str:
    return ray.get_runtime_context().get_node_id()


@dataclass
class RayTasks:
    """One Ray task per unit, at most ``max_in_flight`` submitted at once (arguments built lazily).

    ``node_id`` pins every task to one node: for sources that only that node can read (a local folder
    given to a multi-node run). ``max_retries`` covers worker and node deaths, not exceptions.
    """

    num_cpus: float = 1.0
    max_in_flight: int | None = None
    max_retries: int = 3
    node_id: str | None = None
    memory: int | None = None

    def __post_init__(self) -> None:
        self._pending: list = []

    def _options(self) -> dict[str, Any]:
        opts: dict[str, Any] = dict(num_cpus=self.num_cpus, max_retries=self.max_retries, retry_exceptions=False)
        if self.memory:
            opts["memory"] = self.memory
        if self.node_id:
            opts["scheduling_strategy"] = NodeAffinitySchedulingStrategy(self.node_id, soft=False)
        return opts

    def map(self, fn: Callable, ledger: Any, work: Callable, units: list) -> Iterator[Result]:
        remote = ray.remote(_call).options(**self._options())
        shared_fn, shared_ledger, shared_work = ray.put(fn), ray.put(ledger), ray.put(work)
        window = self.max_in_flight or max(2, int(2 * ray.cluster_resources().get("CPU", 2) / self.num_cpus))
        queue = list(units)[::-1]
        ids: dict[Any, str] = {}
        self._pending = []
        while queue or self._pending:
            while queue and len(self._pending) < window:
                u = queue.pop()
                ref = remote.remote(shared_fn, shared_ledger, shared_work, u)
                ids[ref] = u.id
                self._pending.append(ref)
            done, self._pending = ray.wait(self._pending, num_returns=1)
            ref = done[0]
            unit_id = ids.pop(ref)
            try:
                result, error = ray.get(ref), None
            except Exception as exc:  # RayTaskError, WorkerCrashedError after retries, ...
                result, error = None, describe_error(exc)
            yield unit_id, result, error

    def cancel(self) -> None:
        for ref in self._pending:
            try:
                ray.cancel(ref)
            except Exception:  # already finished or gone: nothing to stop
                pass
        self._pending = []
