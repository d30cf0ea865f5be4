"""``sample``: write the embedded demo data in real source formats (only what is absent).

An RLDS dataset written with tensorflow-datasets (the bridge_dataset layout, TFRecord) and a folder of
egocentric-style MP4s with a caption CSV. Deterministic from the seed, so a rerun after a kill
rewrites exactly the same files.

The output is a LOCAL folder on the driver's machine (the demo generator writes with TensorFlow's and
PyAV's own file APIs): an object-store ``out`` is refused. Ingesting it into a remote root is what
``villax demo`` / ``dags/quickstart.yaml`` do; ingest then copies the referenced videos into the store.
Idempotent: the ``_SAMPLE_COMPLETE`` marker is written last; without it, a previous attempt's folders
are removed and the whole sample is written again.
"""
from __future__ import annotations

import os
import shutil

from pydantic import Field

from pipeline import storage
from pipeline.errors import ConfigError
from pipeline.fixtures.rlds import write_rlds
from pipeline.fixtures.video import write_egocentric_dataset
from pipeline.stages.base import RunContext, Stage, StageConfig, StageResult, register

DONE = "_SAMPLE_COMPLETE"


class SampleConfig(StageConfig):
    out: str = Field(description="local folder for the generated sources")
    rlds_episodes: int = Field(default=12, ge=1)
    rlds_steps: int = Field(default=30, ge=2)
    ego_videos: int = Field(default=4, ge=1)
    ego_clips_per_video: int = Field(default=2, ge=1)
    seed: int = 0


@register
class SampleStage(Stage):
    name = "sample"
    Config = SampleConfig

    def run(self, config: SampleConfig, ctx: RunContext) -> StageResult:
        if storage.is_remote(config.out):
            raise ConfigError(config.out, "out", "the sample is written to a local folder (it is the demo's source); "
                              "give a local path and ingest it into the remote root")
        out = storage.filesystem(config.out)[1]   # absolute; a file:// URI as its path
        rlds_dir, ego_dir = os.path.join(out, "rlds"), os.path.join(out, "ego")
        done = os.path.join(out, DONE)
        if not os.path.isfile(done):
            for d in (rlds_dir, ego_dir):  # a killed earlier attempt may have left half a dataset
                shutil.rmtree(d, ignore_errors=True)
            write_rlds("demo_rlds", rlds_dir, num_episodes=config.rlds_episodes,
                       steps_per_episode=config.rlds_steps, seed=config.seed)
            write_egocentric_dataset(ego_dir, "video_manifest", num_videos=config.ego_videos,
                                     clips_per_video=config.ego_clips_per_video, seed=config.seed,
                                     size=(64, 64), fps=10.0, seconds=6.0)
            storage.write_text(done, "complete\n")   # atomic, and last: the sample is whole once it exists
        version_dir = os.path.join(rlds_dir, "demo_rlds", "1.0.0")
        return StageResult(count_out=config.rlds_episodes + config.ego_videos * config.ego_clips_per_video,
                           details=dict(rlds=version_dir, ego=ego_dir))
