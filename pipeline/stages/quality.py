"""``quality``: score every episode of the store, decide keep/trim/split/drop, write kept segments.

Two passes per dataset (:mod:`pipeline.quality.job`), both as work units (groups of episodes of one
ingest unit) through the engine:

1. measure (:mod:`pipeline.quality.scan`): decode each episode once, streamed and downscaled, and store
   per-frame measurements + perceptual hashes. Skipped for units whose marker matches (same analysis
   settings, same episodes), so changing only thresholds never re-decodes.
2. decide (:mod:`pipeline.quality.finalize`): after a small cross-episode pass (dataset statistics of
   states/actions, median blur, near-duplicates from the hashes), write each unit's scores and segments
   parts, then its marker. Skipped for units whose marker matches.

``_done.json`` is written last with the fingerprint and the counts per decision and reason; a dataset
whose record matches is skipped as a whole. A killed run is resumed by running it again: finished
units are skipped, unfinished ones redone, no duplicates. A storage failure (after retries) fails the
stage naming the unit and the object; it never becomes a drop.

``villax quality`` (and ``villax quality run``) is this stage, its options generated from
:class:`QualityStageConfig`; ``villax quality report`` is :mod:`pipeline.quality.cli`.
"""
from __future__ import annotations

from collections import Counter
from typing import Any

from pydantic import Field

from pipeline.cli_options import config_command
from pipeline.engine import RunContext, StageResult
from pipeline.engine.executors import Executor
from pipeline.errors import ConfigError
from pipeline.layout import StoreLayout
from pipeline.quality.cli import mount_run, quality_app
from pipeline.quality.config import QualityConfig, load_config
from pipeline.quality.job import run_dataset
from pipeline.registry import Registry
from pipeline.stages.base import Stage, StageConfig, register
from pipeline.store import EpisodeStore

__all__ = ["QualityStage", "QualityStageConfig", "quality_app"]


class QualityStageConfig(StageConfig):
    root: str = Field(description="episode store root")
    datasets: list[str] | None = Field(default=None, description="dataset ids; None: every dataset in the store")
    config: str | None = Field(default=None, description="quality YAML (thresholds); None: packaged defaults",
                               json_schema_extra={"input_file": True})
    episodes_per_unit: int = Field(default=32, ge=1, le=100_000,
                                   description="episodes per work unit (one part file each)")
    num_cpus: float = Field(default=1.0, gt=0, le=64, description="Ray CPUs per task (fractions allowed)")
    max_in_flight: int | None = Field(default=None, ge=1,
                                      description="tasks submitted at once; None: 2 x cluster CPUs / num_cpus")
    remeasure: bool = Field(default=False, description="decode and measure again even where measurements match")
    local: bool = Field(default=False,
                        description="run the units in this process instead of Ray tasks (debugging, tiny stores)")


def _datasets(config: QualityStageConfig, qcfg: QualityConfig, registry: Registry) -> list[str]:
    """The datasets to run, after checking the quality YAML and the request against registry and store."""
    for d in sorted(qcfg.dataset_ids()):
        if d not in registry:
            raise ConfigError(qcfg.paths[-1], f"datasets.{d}", "not a dataset of the registry")
    present = EpisodeStore(config.root).datasets()
    wanted = config.datasets if config.datasets is not None else present
    for d in wanted:
        if d not in present:
            raise ConfigError(config.root, "datasets", f"no dataset '{d}' in the episode store "
                              f"(has: {', '.join(present) or 'none'})")
    return list(wanted)


@register
class QualityStage(Stage):
    name = "quality"
    Config = QualityStageConfig

    def run(self, config: QualityStageConfig, ctx: RunContext) -> StageResult:
        qcfg = load_config(config.config)
        registry = ctx.registry()
        datasets = _datasets(config, qcfg, registry)

        def executor_for(local_source: str | None) -> Executor:
            return ctx.tasks(config.num_cpus, local_source=local_source, max_in_flight=config.max_in_flight,
                             in_process=config.local)

        per: dict[str, Any] = {}
        for ds in datasets:
            per[ds] = run_dataset(config.root, registry.get(ds), qcfg, executor_for,
                                  episodes_per_unit=config.episodes_per_unit, remeasure=config.remeasure,
                                  quiet=ctx.quiet)
        frames = sum(r.get("frames_measured", 0) for r in per.values())
        measure_s = sum(r.get("measure_s", 0.0) for r in per.values())
        reasons, decisions = Counter(), Counter()
        for r in per.values():
            reasons.update(r["reasons"])
            decisions.update(r["decisions"])
        layout = StoreLayout(config.root)
        return StageResult(count_in=sum(r["episodes"] for r in per.values()),
                           count_out=sum(r["kept"] for r in per.values()),
                           count_dropped=sum(r["dropped"] for r in per.values()),
                           throughput=frames / measure_s if measure_s else None, throughput_unit="frames/s",
                           details=dict(reasons=dict(reasons), decisions=dict(decisions), datasets=per,
                                        outputs={ds: layout.quality_dir(ds) for ds in datasets}))


mount_run(config_command(
    QualityStageConfig, lambda config, ctx: QualityStage().run(config, ctx), name="quality",
    summary="Score every episode, decide keep/trim/split/drop with a reason, write kept segments.",
    example="villax quality --datasets bridge --root /data/store --config quality.yaml"))
