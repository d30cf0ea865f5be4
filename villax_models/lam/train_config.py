"""`TrainConfig`: every setting of a LAM training run, declared once (defaults, bounds, descriptions).

The training loop (``train.py``) reads it; the ``lam_train`` DAG stage extends it with where the data
and the output live (``pipeline/stages/lam_train.py``), and the command line is generated from those
fields. Torch-free (pydantic only), so declaring a stage does not import torch.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .config import PRESETS, LamConfig


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: str = Field(default="tiny", description="LamConfig preset: tiny | small | paper")
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="LamConfig field overrides, e.g. d_t=4 (raised to fit the data "
        "where the preset is too small: see the lam_train stage)",
    )
    steps: int = Field(default=100, ge=1, description="total optimiser steps (a resumed run continues to this)")
    batch_size: int = Field(
        default=8, ge=1, description="clips per worker per step (global batch = batch_size * num_workers)"
    )
    lr: float = Field(default=1.5e-4, gt=0, description="peak learning rate of AdamW (paper appendix A)")
    warmup_steps: int = Field(default=10, ge=0, description="linear warmup steps (the paper: 2000 at batch 512)")
    schedule: Literal["constant", "cosine"] = Field(
        default="constant", description="after warmup: constant (the paper) or cosine (to 0 at `steps`)"
    )
    weight_decay: float = Field(
        default=0.05, ge=0, description="AdamW weight decay, on >= 2-D weights except codebook/embeddings/latents"
    )
    grad_clip: float = Field(default=1.0, gt=0, description="maximum global gradient norm")
    checkpoint_every: int = Field(default=20, ge=1, description="checkpoint every N steps (and at the last step)")
    dead_code_every: int = Field(
        default=10,
        ge=0,
        description="every N steps restart codes used <= dead_code_threshold times since the last check (0: never)",
    )
    dead_code_threshold: float = Field(default=0.0, ge=0, description="usage at or below which a code is dead")
    seed: int = Field(default=0, description="seed of the model init, the data order and every random draw")
    num_workers: int = Field(default=1, ge=1, description="Ray Train workers (DDP ranks)")
    use_gpu: bool | None = Field(default=None, description="train on GPUs (default: when the Ray cluster has them)")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        default="auto", description="auto: bf16 autocast on a CUDA GPU with bf16, else float32"
    )
    threads: int | None = Field(
        default=None, ge=1, description="torch intra-op threads per worker (default: leave as is)"
    )
    max_failures: int = Field(
        default=0,
        ge=-1,
        description="Ray Train restarts of a failed worker group, from the latest checkpoint (-1: unlimited)",
    )
    embodiment_context: bool = Field(
        default=True, description="give c_e the dataset index and control Hz (off: the ablation)"
    )
    prefetch: bool = Field(default=True, description="build the next batch on a thread while this step trains")
    fault_step: int | None = Field(
        default=None,
        ge=1,
        json_schema_extra={"cli": False},
        description="testing: crash once at this step of a run started from scratch",
    )

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, v: str) -> str:
        if v not in PRESETS:
            raise ValueError(f"unknown LamConfig preset {v!r}; choose from {sorted(PRESETS)}")
        return v

    @field_validator("overrides")
    @classmethod
    def _known_fields(cls, v: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(v) - set(LamConfig.model_fields))
        if unknown:
            raise ValueError(f"unknown LamConfig field(s) {unknown}")
        return v

    def lam_config(self, **extra: Any) -> LamConfig:
        """The model config: the preset with ``overrides`` (and ``extra``) applied."""
        return LamConfig.preset(self.preset, **{**self.overrides, **extra})


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate of 0-based ``step``: linear warmup over warmup_steps, then constant or cosine."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.schedule == "constant":
        return cfg.lr
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
