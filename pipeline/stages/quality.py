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

The work: :func:`pipeline.quality.job.run_quality`. ``villax quality`` (and ``villax quality run``) is
this stage, its options generated from :class:`QualityStageConfig` (:mod:`pipeline.cli.quality`).
"""

from __future__ import annotations

from pydantic import Field

from pipeline.engine import RunContext, StageResult
from pipeline.engine.executors import Executor
from pipeline.layout import StoreLayout
from pipeline.quality.config import load_config
from pipeline.quality.job import run_quality
from pipeline.stages.base import Stage, StageConfig, register
from pipeline.store import EpisodeStore


class QualityStageConfig(StageConfig):
    root: str = Field(description="episode store root")
    datasets: list[str] | None = Field(default=None, description="dataset ids; None: every dataset in the store")
    config: str | None = Field(
        default=None,
        description="quality YAML (thresholds); None: packaged defaults",
        json_schema_extra={"input_file": True},
    )
    episodes_per_unit: int = Field(
        default=32, ge=1, le=100_000, description="episodes per work unit (one part file each)"
    )
    num_cpus: float = Field(default=1.0, gt=0, le=64, description="Ray CPUs per task (fractions allowed)")
    max_in_flight: int | None = Field(
        default=None, ge=1, description="tasks submitted at once; None: 2 x cluster CPUs / num_cpus"
    )
    remeasure: bool = Field(default=False, description="decode and measure again even where measurements match")
    local: bool = Field(
        default=False, description="run the units in this process instead of Ray tasks (debugging, tiny stores)"
    )


@register
class QualityStage(Stage):
    name = "quality"
    Config = QualityStageConfig

    def leases(self, config: QualityStageConfig) -> list[str]:
        # The datasets it will score (one not in the store is refused by run_quality, with its reason).
        present = EpisodeStore(config.root).datasets()
        wanted = present if config.datasets is None else [d for d in config.datasets if d in present]
        return [StoreLayout(config.root).quality_lease(d) for d in wanted]

    def run(self, config: QualityStageConfig, ctx: RunContext) -> StageResult:
        with self.leased(config):
            return self._run(config, ctx)

    def _run(self, config: QualityStageConfig, ctx: RunContext) -> StageResult:
        def executor_for(local_source: str | None) -> Executor:
            return ctx.tasks(
                config.num_cpus, local_source=local_source, max_in_flight=config.max_in_flight, in_process=config.local
            )

        return run_quality(
            config.root,
            config.datasets,
            load_config(config.config),
            ctx.registry(),
            executor_for,
            episodes_per_unit=config.episodes_per_unit,
            remeasure=config.remeasure,
            quiet=ctx.quiet,
        )
