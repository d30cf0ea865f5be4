"""``ingest``: a source folder -> the episode store. One Ray task per work unit (file / episode).

Source and root may each be a local path or an object-store URI. The work, the counts and what a
storage failure does: :mod:`pipeline.ingest.job`.
"""

from __future__ import annotations

from pydantic import Field

from pipeline.engine import RunContext, StageResult
from pipeline.ingest.job import run_ingest
from pipeline.layout import StoreLayout
from pipeline.stages.base import Stage, StageConfig, register


class IngestConfig(StageConfig):
    dataset: str = Field(description="registry dataset_id")
    source: str = Field(description="source folder/file (format-specific)")
    root: str = Field(description="episode store root")
    format: str | None = Field(default=None, description="override the registry's source_format")
    crf: int = Field(default=18, ge=0, le=51, description="H.264 CRF for image streams encoded to MP4")
    preset: str = Field(default="veryfast", description="x264 preset for image streams encoded to MP4 (speed vs size)")
    max_units: int | None = Field(default=None, ge=1, description="ingest only the first N units (smoke runs)")


@register
class IngestStage(Stage):
    name = "ingest"
    Config = IngestConfig

    def leases(self, config: IngestConfig) -> list[str]:
        return [StoreLayout(config.root).dataset_lease(config.dataset)]

    def run(self, config: IngestConfig, ctx: RunContext) -> StageResult:
        dataset = ctx.registry().get(config.dataset)  # an unknown dataset: refused before any lease
        with self.leased(config):
            return run_ingest(
                dataset,
                config.source,
                config.root,
                ctx,
                fmt=config.format,
                crf=config.crf,
                preset=config.preset,
                max_units=config.max_units,
            )
