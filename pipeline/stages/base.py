"""What a DAG stage is: a typed config in, a StageResult out. Stages never know the DAG runner.

A stage is a small class with a pydantic ``Config`` (``extra="forbid"``, so a misspelt parameter is an
error naming the field) and one ``run(config, ctx)``. It must be idempotent at the granularity of its
output files: killed and rerun, it redoes only unfinished work and produces the same outputs.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict

from pipeline.engine import RunContext, StageResult


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Stage:
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]]

    def run(self, config: StageConfig, ctx: RunContext) -> StageResult:  # pragma: no cover - interface
        raise NotImplementedError


STAGES: dict[str, type[Stage]] = {}


def register(cls: type[Stage]) -> type[Stage]:
    STAGES[cls.name] = cls
    return cls
