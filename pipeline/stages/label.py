"""``label``: run the LAM's IDM over every kept frame into a versioned Parquet label set (Ray Data).

    {stage: label, params: {root, checkpoint, label_set, mode: exact}}

Rows: one per kept frame t whose successor t+K is in the same segment (K = the dataset's frame stride),
for each stride phase asked. ``exact`` = ``LatentActionModel.idm`` on the whole decoded strided segment;
``fast`` = non-overlapping windows, with its agreement with exact measured on a sample. Counts reconcile:
frames eligible (count_in) = labelled (count_out) + quarantined (count_quarantined). ``root`` and
``checkpoint`` may be local folders or URIs (``s3://...``). See ``pipeline.labeling`` for the layout,
the units and the exactly-once rule.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline.engine import RunContext, StageResult
from pipeline.layout import StoreLayout
from pipeline.stages.base import Stage, StageConfig, register


class LabelConfig(StageConfig):
    root: str = Field(description="store root, a folder or URI (episodes/, quality/; labels/ is written here)")
    checkpoint: str = Field(
        description="LAM checkpoint folder or URI (official layout: model_config.json + model.safetensors)"
    )
    label_set: str = Field(pattern=r"^[A-Za-z0-9_.-]+$", description="name of the label set under <root>/labels/")
    datasets: list[str] | None = Field(
        default=None, description="dataset ids; None: every dataset with a completed quality run"
    )
    mode: Literal["exact", "fast"] = Field(
        default="exact", description="exact: the release's windowing; fast: non-overlapping windows"
    )
    phases: list[int] | Literal["all"] | None = Field(
        default=None, description="stride phases p (frames start+p, start+p+K, ...); None: [0]; 'all': 0..K-1"
    )
    store_vectors: bool = Field(default=False, description="also store the post-VQ code vectors (n*d floats per row)")
    store_tokens: bool = Field(default=False, description="also store the pre-VQ tokens (n*d floats per row)")
    camera: str | None = Field(default=None, description="camera to label; None: the episode's primary (first) camera")
    episodes_per_unit: int = Field(
        default=16, ge=1, le=100_000, description="episodes per unit (one part file per unit and phase)"
    )
    window_batch: int | None = Field(
        default=None, ge=1, le=65_536, description="IDM windows per encoder pass; None: chosen for the device"
    )
    precision: Literal["fp32", "bf16", "fp16"] = Field(
        default="fp32", description="encoder precision; bf16/fp16 autocast is for GPUs (codes may differ at near-ties)"
    )
    chunks_per_batch: int = Field(
        default=8, ge=1, le=4096, description="decoded chunks per actor call (windows of all are batched)"
    )
    max_chunk_frames: int = Field(
        default=256, ge=2, le=1_000_000, description="longest frame chunk handed to the actor (memory bound)"
    )
    num_actors: int | None = Field(
        default=None, ge=1, le=1024, description="IDM actors; None: one per GPU, else one per core / model_threads"
    )
    actor_num_cpus: float = Field(
        default=0.5, gt=0, le=64, description="Ray CPUs per actor (fractional on small machines)"
    )
    decode_num_cpus: float = Field(default=1.0, gt=0, le=64, description="Ray CPUs per decode task")
    decode_tasks: int | None = Field(
        default=None, ge=1, le=4096, description="concurrent decode tasks; None: cluster CPUs / 2"
    )
    model_threads: int | None = Field(
        default=None, ge=1, le=256, description="torch threads in each actor; None: 1 on CPU, torch's default on GPU"
    )
    agreement_fraction: float = Field(
        default=0.01,
        ge=0,
        le=1,
        description="fast mode: share of sequences also run in exact mode to measure "
        "agreement (plus one per dataset); costs ~fraction x (d_t - 1) extra compute",
    )
    retry_quarantined: bool = Field(default=False, description="redo units that quarantined episodes in an earlier run")


@register
class LabelStage(Stage):
    name = "label"
    Config = LabelConfig

    def leases(self, config: LabelConfig) -> list[str]:
        return [StoreLayout(config.root).label_lease(config.label_set)]

    def run(self, config: LabelConfig, ctx: RunContext) -> StageResult:
        with self.leased(config):  # first: a run refused for a held label set is refused at once
            # Imported here, not at the top: the job loads torch, the model and Ray Data (~3 s measured), which
            # every `villax` command (--help included) would pay, since importing pipeline.stages registers
            # this stage.
            from pipeline.labeling.job import run_label

            return run_label(config, ctx)
