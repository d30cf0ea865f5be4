"""``sample``: write the embedded demo data in real source formats (only what is absent).

The output is a LOCAL folder on the driver's machine (the demo generator writes with TensorFlow's and
PyAV's own file APIs): an object-store ``out`` is refused. Ingesting it into a remote root is what
``villax demo`` / ``dags/quickstart.yaml`` do; ingest then copies the referenced videos into the store.
What is written, and how a killed run is redone: :mod:`pipeline.fixtures.demo`.
"""

from __future__ import annotations

from pydantic import Field

from pipeline import storage
from pipeline.engine import RunContext, StageResult
from pipeline.errors import ConfigError
from pipeline.fixtures.demo import write_demo_sample
from pipeline.stages.base import Stage, StageConfig, register


class SampleConfig(StageConfig):
    out: str = Field(description="local folder for the generated sources")
    rlds_episodes: int = Field(default=12, ge=1, description="episodes of the RLDS dataset")
    rlds_steps: int = Field(default=30, ge=2, description="steps per RLDS episode")
    ego_videos: int = Field(default=4, ge=1, description="egocentric MP4 files")
    ego_clips_per_video: int = Field(default=2, ge=1, description="captioned clips per egocentric video")
    seed: int = Field(default=0, description="seed of every generated frame, state and action")


@register
class SampleStage(Stage):
    name = "sample"
    Config = SampleConfig

    def run(self, config: SampleConfig, ctx: RunContext) -> StageResult:
        if storage.is_remote(config.out):
            raise ConfigError(
                config.out,
                "out",
                "the sample is written to a local folder (it is the demo's source); "
                "give a local path and ingest it into the remote root",
            )
        sample = write_demo_sample(
            storage.filesystem(config.out)[1],  # absolute; a file:// URI as its path
            rlds_episodes=config.rlds_episodes,
            rlds_steps=config.rlds_steps,
            ego_videos=config.ego_videos,
            ego_clips_per_video=config.ego_clips_per_video,
            seed=config.seed,
        )
        return StageResult(count_out=sample.episodes, details=dict(rlds=sample.rlds, ego=sample.ego))
