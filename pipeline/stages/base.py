"""What a DAG stage is: a typed config in, a StageResult out. Stages never know the DAG runner.

A stage is a small class with a pydantic ``Config`` (``extra="forbid"``, so a misspelt parameter is an
error naming the field) and one ``run(config, ctx)``. It must be idempotent at the granularity of its
output files: killed and rerun, it redoes only unfinished work and produces the same outputs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict


class StageConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass
class StageResult:
    count_in: int = 0
    count_out: int = 0
    count_dropped: int = 0
    count_quarantined: int = 0
    throughput: float | None = None
    throughput_unit: str = ""
    details: dict[str, Any] = field(default_factory=dict)   # per-reason counts, output paths, ...

    def to_dict(self) -> dict[str, Any]:
        return dict(count_in=self.count_in, count_out=self.count_out, count_dropped=self.count_dropped,
                    count_quarantined=self.count_quarantined, throughput=self.throughput,
                    throughput_unit=self.throughput_unit, details=self.details)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StageResult":
        return cls(**d)


@dataclass
class RunContext:
    """What the runner hands a stage: where things live and how to reach Ray."""

    workdir: str
    ray_address: str | None = None
    registry_files: tuple[str, ...] = ()
    quiet: bool = False

    def registry(self):
        from pipeline.registry import load_registry

        return load_registry(list(self.registry_files))

    def ensure_ray(self) -> None:
        from pipeline.ray_env import ensure_ray

        ensure_ray(self.ray_address)

    def tasks(self, num_cpus: float = 1.0, *, local_source: str | None = None, max_in_flight: int | None = None,
              in_process: bool = False):
        """The executor for a stage's units: Ray tasks (or this process, ``in_process``).

        A stage that reads a *local* source folder pins its tasks to the driver's node: on a cluster of
        several machines no other node can read that folder (docs/cluster.md)."""
        from pipeline import storage
        from pipeline.engine import InProcess, RayTasks, driver_node_id

        if in_process:
            return InProcess()
        self.ensure_ray()
        import ray

        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        pin = local_source is not None and not storage.is_remote(local_source) and nodes > 1
        return RayTasks(num_cpus=num_cpus, max_in_flight=max_in_flight, node_id=driver_node_id() if pin else None)


class Stage:
    name: ClassVar[str]
    Config: ClassVar[type[StageConfig]]

    def run(self, config: StageConfig, ctx: RunContext) -> StageResult:  # pragma: no cover - interface
        raise NotImplementedError


STAGES: dict[str, type[Stage]] = {}


def register(cls: type[Stage]) -> type[Stage]:
    STAGES[cls.name] = cls
    return cls
