"""A training run driven from the pipeline: the part the LAM job and the ACT job share.

    run = train_run(trainer, settings, data, out, label="lam train M", unit="clips", guard=..., quiet=...)
    run.final, run.start, run.rows, run.wall_s, run.seen

``trainer`` is the model library's trainer module (``villax_models.lam.train`` or ``villax_models.act.train``):
both give ``fit``, ``latest_checkpoint``, ``checkpoint_step`` and ``read_metrics`` over the same run-folder
layout. Here: join or start Ray, resume from the newest complete checkpoint, follow the steps with a progress
bar fed from the run folder's metrics, and turn a storage failure under Ray Train into one StorageError
naming the run folder (not Ray Train's nested tracebacks). Content errors propagate as they are.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from pipeline import storage
from pipeline.progress import StepWatch, progress
from pipeline.ray_env import ensure_ray


@dataclass(frozen=True)
class TrainedRun:
    final: str  # the final checkpoint (folder or URI)
    start: int  # the step this invocation resumed from (0: a fresh run)
    rows: list[dict[str, Any]]  # the run folder's metrics, every step so far
    wall_s: float
    seen: int  # samples this invocation trained on

    @property
    def first(self) -> dict[str, Any]:
        return self.rows[0] if self.rows else {}

    @property
    def last(self) -> dict[str, Any]:
        return self.rows[-1] if self.rows else {}


def train_run(
    trainer: ModuleType,
    settings: Any,
    data: Any,
    out: str,
    *,
    label: str,
    unit: str,
    guard: Callable[[], None] | None = None,
    ray_address: str | None = None,
    quiet: bool = True,
    verbose: bool = False,
) -> TrainedRun:
    """Train (or resume) ``settings.steps`` steps of ``settings.batch_size * settings.num_workers`` samples."""
    fs = storage.filesystem(out)[0] if storage.is_remote(out) else None  # the pipeline's S3 settings
    ensure_ray(ray_address, verbose=verbose)
    t0 = time.monotonic()
    resumed = trainer.latest_checkpoint(out, fs)
    start = trainer.checkpoint_step(resumed, fs) if resumed else 0
    per_step = settings.batch_size * settings.num_workers
    poll = 10.0 if storage.is_remote(out) else 1.0  # a metrics read is a GET on object storage
    try:
        with (
            progress(label, max(settings.steps - start, 0), unit, quiet) as bar,
            StepWatch(lambda: trainer.read_metrics(out, fs), bar, start, per_step, poll),
        ):
            final = trainer.fit(settings, data, out, fs, guard)
    except Exception as exc:
        cause = storage.infrastructure_cause(exc)
        if cause is None:
            raise
        raise storage.StorageError(out, "training", cause) from exc
    wall = time.monotonic() - t0
    seen = max(settings.steps - start, 0) * per_step
    return TrainedRun(final, start, trainer.read_metrics(out, fs), wall, seen)
