"""What a DAG stage is: a typed config in, a StageResult out. Stages never know the DAG runner.

A stage is a small class with a pydantic ``Config`` (``extra="forbid"``, so a misspelt parameter is an
error naming the field) and one ``run(config, ctx)``. It must be idempotent at the granularity of its
output files: killed and rerun, it redoes only unfinished work and produces the same outputs.

A stage writes its output scopes (a dataset, a mixture folder, a LAM run folder, a label set: ``leases``)
under their leases (:mod:`pipeline.engine.lease`), held for its whole run by ``with self.leased(config):``,
alone or inside a DAG run: a second run writing the same scope is refused, naming the holder.
"""

from __future__ import annotations

import contextlib
from typing import ClassVar

from pydantic import BaseModel, ConfigDict

from pipeline.engine import RunContext, StageResult, lease


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Stage:
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]]

    def run(self, config: StageConfig, ctx: RunContext) -> StageResult:  # pragma: no cover - interface
        raise NotImplementedError

    def leases(self, config: StageConfig) -> list[str]:
        """The lease objects of the scopes this run of the stage writes (layout's ``*.lease`` paths)."""
        return []

    def leased(self, config: StageConfig) -> contextlib.AbstractContextManager[list[lease.Lease]]:
        """Hold :meth:`leases` for the block (LeaseHeld if another run holds one of them)."""
        return lease.hold_all(self.leases(config), f"{self.name} stage")


STAGES: dict[str, type[Stage]] = {}


def register(cls: type[Stage]) -> type[Stage]:
    STAGES[cls.name] = cls
    return cls
