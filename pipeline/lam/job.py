"""Train the LAM on a built mixture's train shards: what the ``lam_train`` stage runs.

Reads the mixture's manifest and ``stats.json`` (``datasets``: per-dataset state/action mean and std, the
proprio targets' normalisation) through :func:`pipeline.mixture.manifest.train_inputs`, which checks
every train shard against the manifest on local disk or an object store; indexes the shards once
(:class:`pipeline.mixture.codec.ShardIndex`: the one shard reader, whose ranged reads every Ray Train
worker then makes itself) and trains with :func:`villax_models.lam.train.fit` into ``out``, a local
folder or a URI (its layout: villax_models/lam/run_folder.py). ``out/final`` is what the labellers load.

The model must fit the data. Fields the preset sizes too small for this mixture (``num_datasets``
below the largest registry index + 1, ``proprio_state_dim`` / ``proprio_action_dim`` below the
mixture's largest dims, ``max_stride`` below its largest K) are raised to fit and listed in
``details.data_overrides``; the same field given explicitly in ``overrides`` too small is an error.
Rerun after a kill: it resumes from the newest checkpoint (same result as an uninterrupted run);
rerun when complete: returns at once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pipeline import storage
from pipeline.engine import StageResult
from pipeline.engine.training import train_run
from pipeline.errors import ConfigError
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.mixture.codec import ShardIndex
from pipeline.mixture.manifest import train_inputs
from villax_models.lam import LamConfig
from villax_models.lam import train as lam_train
from villax_models.lam.run_folder import METRICS_FILE
from villax_models.lam.train import TrainConfig, TrainData


def training_data(root: str, mixture: str, settings: TrainConfig) -> tuple[TrainConfig, TrainData, dict[str, Any]]:
    """(the settings with the data-derived overrides, the data, facts about the mixture for the result)."""
    layout = MixtureLayout(StoreLayout(root).mixture_dir(mixture))
    shards, stats, manifest = train_inputs(layout.dir)
    if not shards:
        raise ConfigError(layout.manifest, "shards", f"mixture '{mixture}' has no train samples")
    clips = ShardIndex(shards)
    expected = sum(s["num_samples"] for s in manifest["shards"] if s["split"] == "train")
    if len(clips) != expected:
        raise ConfigError(
            layout.manifest, "shards", f"the train shards hold {len(clips)} samples, the manifest says {expected}"
        )
    extra = data_overrides(settings, manifest, layout.manifest)
    settings = settings.model_copy(update={"overrides": {**settings.overrides, **extra}})
    data = TrainData(clips=clips, stats=stats, names=tuple(storage.basename(s) for s in shards))
    return (
        settings,
        data,
        dict(
            train_samples=len(clips),
            data_overrides=extra,
            clip_frames=manifest["clip_frames"],
            datasets={d["dataset_id"]: d["clips_train"] for d in manifest["datasets"]},
        ),
    )


def data_overrides(settings: TrainConfig, manifest: dict[str, Any], where: str) -> dict[str, Any]:
    """LamConfig fields raised so the model fits the mixture (see the module docstring)."""
    try:
        base = LamConfig.preset(settings.preset, **settings.overrides)
    except ValueError as exc:
        raise ConfigError(where, "overrides", str(exc)) from exc
    need = {
        "num_datasets": max([d["dataset_index"] for d in manifest["datasets"]] + [0]) + 1,
        "proprio_state_dim": int(manifest.get("max_state_dim") or 0),
        "proprio_action_dim": int(manifest.get("max_action_dim") or 0),
        "max_stride": int(manifest.get("max_stride") or 1),
    }
    out = {}
    for name, value in need.items():
        have = getattr(base, name)
        if value <= have:
            continue
        if name in settings.overrides:
            raise ConfigError(
                where, f"overrides.{name}", f"{have} is too small for mixture '{manifest['name']}', which needs {value}"
            )
        out[name] = value
    if manifest["clip_frames"] < 2:
        raise ConfigError(where, "clip_frames", f"clip_frames {manifest['clip_frames']} < 2: no transitions")
    return out


def run_training(
    settings: TrainConfig,
    *,
    root: str,
    mixture: str,
    out: str,
    ray_address: str | None = None,
    guard: Callable[[], None] | None = None,
    quiet: bool = False,
    verbose: bool = False,
) -> StageResult:
    """Build the training data, join/start Ray, train (or resume) into ``out``, summarise.

    ``guard`` (the stage's lease on ``out``, :class:`pipeline.engine.lease.LeaseGuard`) is checked by the
    training worker before each checkpoint is persisted. A progress bar follows the steps (``quiet``: none)."""
    settings, data, facts = training_data(root, mixture, settings)
    run = train_run(
        lam_train,
        settings,
        data,
        out,
        label=f"lam train {mixture}",
        unit="clips",
        guard=guard,
        ray_address=ray_address,
        quiet=quiet,
        verbose=verbose,
    )
    last = run.last
    return StageResult(
        count_in=facts["train_samples"],
        count_out=1,
        throughput=run.seen / run.wall_s if run.seen and run.wall_s else None,
        throughput_unit="clips/s",
        details=dict(
            checkpoint=run.final,
            metrics=storage.join(storage.parent(run.final), METRICS_FILE),
            steps=len(run.rows),
            samples_seen=last.get("samples", 0),
            first_loss=run.first.get("loss"),
            final_loss=last.get("loss"),
            final_image_loss=last.get("image_loss"),
            final_proprio_loss=last.get("proprio_loss"),
            codes_used=last.get("codes_used"),
            resumed_from_step=run.start,
            wall_s=round(run.wall_s, 2),
            **facts,
        ),
    )
