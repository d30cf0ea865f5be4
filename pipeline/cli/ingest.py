"""``villax ingest``: the ingest stage, its options generated from :class:`pipeline.stages.ingest.IngestConfig`."""

from __future__ import annotations

from pipeline.cli.options import config_command
from pipeline.stages.ingest import IngestConfig, IngestStage

command = config_command(
    IngestConfig,
    IngestStage().run,
    name="ingest",
    summary="Ingest one dataset into the episode store (one Ray task per file/episode).",
    example="villax ingest --dataset bridge_dataset --source ../shared/data/rlds/bridge_dataset/1.0.0 --root store",
)
