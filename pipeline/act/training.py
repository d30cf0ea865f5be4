"""Train the ACT on the ACT readers' samples: what the ``act_train`` stage runs, and the held-out evaluation.

    samples      --mixture NAME: ActDataset.pretrain (the mixture's datasets, weights, split, stats);
                 --dataset ID:   ActDataset.finetune (one dataset, its own train-split statistics)
    latents      the label set's codebook vectors (``--label-set``), n of them spaced by each dataset's K
    model        --init CKPT: that checkpoint's config and weights; else the preset, with the fields the
                 data decides set to fit it (below); ``villax_models.act.train.fit`` trains it into ``out``
    result       the run's losses, and for a dataset run the held-out action L1 (:func:`evaluate`) on its
                 ``val`` split when it has one (``eval_samples`` of it)

Data-derived model fields (from scratch; listed in ``details.data_overrides``): ``num_datasets``, when the
data's indices do not fit it, raised to the registry's largest index + 1 (so a later finetune on any
registered embodiment fits its embedding), ``state_dim`` / ``action_dim`` raised to the data's largest
dims, ``latent_tokens`` / ``latent_code_dim`` set to the label set's (n_tok, codebook width). A field given
in ``overrides`` that does not fit is an error naming it; with ``--init`` the checkpoint must fit the data
the same way.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from pipeline import storage
from pipeline.act.dataset import ActConfig, ActDataset
from pipeline.engine import StageResult
from pipeline.engine.training import train_run
from pipeline.errors import ConfigError
from pipeline.registry import Registry, load_registry
from villax_models.act.checkpoint import CONFIG_FILE, parse_model_config
from villax_models.act.config import ActModelConfig
from villax_models.act.train_config import ActTrainConfig
from villax_models.lam.checkpoint import CheckpointError
from villax_models.lam.run_folder import METRICS_FILE, NORMALISATION_FILE


def init_config(init: str) -> ActModelConfig:
    """The model config of checkpoint ``init`` (a local folder or a URI)."""
    uri = storage.join(init, CONFIG_FILE)
    try:
        text = storage.read_text(uri)
    except FileNotFoundError:
        raise ConfigError(init, "init", f"not an ACT checkpoint: no {CONFIG_FILE}") from None
    try:
        return parse_model_config(json.loads(text), uri)
    except (ValueError, CheckpointError) as exc:
        raise ConfigError(uri, "init", str(exc)) from None


def reader_config(model: ActModelConfig, *, pretrain: bool) -> ActConfig:
    return ActConfig(
        chunk=model.chunk, n_latents=model.n_latents, wrist=model.wrist, image_size="mixture" if pretrain else None
    )


def open_samples(
    root: str,
    model: ActModelConfig,
    label_set: str,
    *,
    mixture: str | None = None,
    dataset: str | None = None,
    split: str = "train",
    val_ratio: float = 0.05,
    stats: dict[str, Any] | None = None,
    registry: Registry | None = None,
) -> ActDataset:
    """The reader over a mixture (pretraining) or one dataset (its own statistics unless ``stats``)."""
    if mixture:
        cfg = reader_config(model, pretrain=True)
        return ActDataset.pretrain(root, mixture, label_set, split=split, config=cfg, registry=registry)
    return ActDataset.finetune(
        root,
        dataset,
        label_set,
        split=split,
        val_ratio=val_ratio,
        stats=stats,
        config=reader_config(model, pretrain=False),
        registry=registry,
    )


def _misfits(model: ActModelConfig, ds: ActDataset, label_set: str, where: str) -> list[tuple[str, int, int]]:
    """(field, the model's value, what the data needs) for each model field that does not fit the data: the
    dataset-index rows and dims must be at least the data's, the latents exactly the label set's."""
    ix = ds.index
    if ix.codebook is None or ix.n_tok == 0:
        raise ConfigError(where, "label_set", f"label set '{label_set}' has no codebook vectors in its manifest")
    at_least = {
        "num_datasets": max(d.dataset_index for d in ix.datasets) + 1,
        "state_dim": max(int(ix.max_state_dim), 1),
        "action_dim": max(int(ix.max_action_dim), 1),
    }
    equal = {"latent_tokens": int(ix.n_tok), "latent_code_dim": int(ix.codebook.shape[1])}
    out = [(k, getattr(model, k), v) for k, v in at_least.items() if getattr(model, k) < v]
    return out + [(k, getattr(model, k), v) for k, v in equal.items() if getattr(model, k) != v]


def _fit_data(
    settings: ActTrainConfig, ds: ActDataset, label_set: str, where: str, registry: Registry
) -> dict[str, Any]:
    """The overrides that make the preset fit the data (see the module docstring); an explicit override that
    does not fit is an error. ``num_datasets`` goes to the registry's largest index + 1, so that a finetune
    on any registered embodiment fits the embedding."""
    out: dict[str, Any] = {}
    for name, have, need in _misfits(settings.model_settings(), ds, label_set, where):
        if name in settings.overrides:
            raise ConfigError(where, f"overrides.{name}", f"{have} does not fit the data, which needs {need}")
        out[name] = need
    if "num_datasets" in out:
        registry_rows = max(s.index for s in registry.datasets.values()) + 1
        out["num_datasets"] = max(out["num_datasets"], registry_rows)
    return out


def _check_fits(model: ActModelConfig, ds: ActDataset, label_set: str, init: str, where: str) -> None:
    for name, have, need in _misfits(model, ds, label_set, where):
        raise ConfigError(
            init, name, f"the checkpoint's {name} is {have}, the data (label set '{label_set}') needs {need}"
        )


def training_data(
    settings: ActTrainConfig,
    *,
    root: str,
    label_set: str,
    mixture: str | None = None,
    dataset: str | None = None,
    val_ratio: float = 0.05,
    registry: Registry | None = None,
) -> tuple[ActTrainConfig, Any, dict[str, Any]]:
    """(the settings with the data-derived overrides, the ActTrainData, facts about the data for the result)."""
    from villax_models.act.batches import ActTrainData

    where = f"mixture '{mixture}'" if mixture else f"dataset '{dataset}'"
    model = init_config(settings.init) if settings.init else settings.model_settings()
    registry = registry or load_registry()
    ds = open_samples(root, model, label_set, mixture=mixture, dataset=dataset, val_ratio=val_ratio, registry=registry)
    if len(ds) == 0:
        raise ConfigError(where, "split", f"{where} has no training samples ({'; '.join(ds.index.notes) or 'empty'})")
    extra: dict[str, Any] = {}
    if settings.init:
        _check_fits(model, ds, label_set, settings.init, where)
    else:
        extra = _fit_data(settings, ds, label_set, where, registry)
        settings = settings.model_copy(update={"overrides": {**settings.overrides, **extra}})
    stats = {d.dataset_id: d.stats for d in ds.index.datasets}
    names = (f"mixture:{mixture}" if mixture else f"dataset:{dataset}", f"labels:{label_set}")
    facts = dict(
        train_samples=len(ds),
        data_overrides=extra,
        datasets=dict(zip([d.dataset_id for d in ds.index.datasets], ds.index.dataset_sizes())),
    )
    return settings, ActTrainData(samples=ds, stats=stats, names=names), facts


def evaluate(
    root: str,
    dataset_id: str,
    label_set: str,
    checkpoint: str,
    *,
    split: str = "val",
    val_ratio: float = 0.05,
    steps: int = 10,
    limit: int | None = 256,
    batch_size: int = 16,
    seed: int = 0,
    draws: int = 1,
    registry: Registry | None = None,
) -> dict[str, Any]:
    """Held-out action L1 of ``checkpoint`` (a local folder or a URI, e.g. a finetuning run's final/) on
    ``dataset_id``'s ``split`` (the episodes ``val_ratio`` holds out, as the finetuning reader split them),
    normalised with the checkpoint's own statistics for it (its normalisation.json; a dataset the checkpoint
    has none for: the dataset's own); see
    :func:`villax_models.act.evaluate.action_l1`."""
    from villax_models.act.evaluate import action_l1
    from villax_models.act.model import ActModel

    with storage.local_tree(checkpoint) as local:
        model = ActModel.from_pretrained(local)
        try:
            stats = json.loads(storage.read_text(storage.join(local, NORMALISATION_FILE))).get(dataset_id)
        except FileNotFoundError:
            stats = None
    ds = open_samples(
        root,
        model.config,
        label_set,
        dataset=dataset_id,
        split=split,
        val_ratio=val_ratio,
        stats=stats,
        registry=registry,
    )
    if len(ds) == 0:
        raise ConfigError(f"dataset '{dataset_id}'", "split", f"no '{split}' samples (val_ratio {val_ratio})")
    out = action_l1(model, ds, steps=steps, limit=limit, batch_size=batch_size, seed=seed, draws=draws)
    return {**out, "dataset_id": dataset_id, "split": split, "checkpoint": checkpoint}


def run_training(
    settings: ActTrainConfig,
    *,
    root: str,
    label_set: str,
    out: str,
    mixture: str | None = None,
    dataset: str | None = None,
    val_ratio: float = 0.05,
    eval_samples: int = 0,
    ray_address: str | None = None,
    guard: Callable[[], None] | None = None,
    registry: Registry | None = None,
    quiet: bool = True,
    verbose: bool = False,
) -> StageResult:
    """Build the samples, join/start Ray, train (or resume) into ``out``, evaluate (a dataset run), summarise."""
    from villax_models.act import train as act_train

    settings, data, facts = training_data(
        settings,
        root=root,
        label_set=label_set,
        mixture=mixture,
        dataset=dataset,
        val_ratio=val_ratio,
        registry=registry,
    )
    run = train_run(
        act_train,
        settings,
        data,
        out,
        label=f"act {settings.mode}",
        unit="samples",
        guard=guard,
        ray_address=ray_address,
        quiet=quiet,
        verbose=verbose,
    )
    final, first, last = run.final, run.first, run.last
    details: dict[str, Any] = dict(
        checkpoint=final,
        metrics=storage.join(storage.parent(final), METRICS_FILE),
        mode=settings.mode,
        init=settings.init,
        steps=len(run.rows),
        samples_seen=last.get("samples", 0),
        first_loss=first.get("loss"),
        final_loss=last.get("loss"),
        final_latent_loss=last.get("latent_loss"),
        final_action_loss=last.get("action_loss"),
        resumed_from_step=run.start,
        wall_s=round(run.wall_s, 2),
        **facts,
    )
    if dataset and eval_samples:
        details["eval"] = _held_out(root, dataset, label_set, final, settings, val_ratio, eval_samples, registry)
    return StageResult(
        count_in=facts["train_samples"],
        count_out=1,
        throughput=run.seen / run.wall_s if run.seen and run.wall_s else None,
        throughput_unit="samples/s",
        details=details,
    )


def _held_out(
    root: str,
    dataset: str,
    label_set: str,
    final: str,
    settings: ActTrainConfig,
    val_ratio: float,
    limit: int,
    registry: Registry | None,
) -> dict[str, Any] | str:
    try:
        return evaluate(
            root,
            dataset,
            label_set,
            final,
            val_ratio=val_ratio,
            steps=settings.sample_steps,
            limit=limit,
            seed=0,
            draws=4,  # point_l1 beside the single draw's: only it can be held against zero_l1 (evaluate.py)
            registry=registry,
        )
    except (ConfigError, ValueError) as exc:  # no val split, or only human video: say so, the run itself is fine
        return f"not evaluated: {exc}"
