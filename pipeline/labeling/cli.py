"""``villax label``: the labelling stage from the command line (registered as ``app.command("label")``).

The options mirror :class:`pipeline.stages.label.LabelConfig` (its field descriptions are the help texts).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from pydantic import ValidationError

from pipeline.engine.context import RunContext
from pipeline.errors import ConfigError, config_error
from pipeline.stages.label import LabelConfig, LabelStage


def _split(values: Optional[list[str]]) -> list[str]:
    return [v.strip() for item in values or [] for v in item.split(",") if v.strip()]


def parse_phases(values: Optional[list[str]]):
    """['0,1', '3'] -> [0, 1, 3]; ['all'] -> 'all'; None/[] -> None (phase 0)."""
    items = _split(values)
    if not items:
        return None
    if items == ["all"]:
        return "all"
    try:
        return sorted({int(v) for v in items})
    except ValueError:
        raise ConfigError("--phases", "phases", f"expected integers or 'all', got {items}") from None


def _help(name: str) -> str:
    return LabelConfig.model_fields[name].description or ""


def label_command(
        checkpoint: str = typer.Option(..., "--checkpoint", help=_help("checkpoint")),
        root: str = typer.Option(..., "--root", help=_help("root")),
        label_set: str = typer.Option(..., "--label-set", help="label set name: <root>/labels/<name>/"),
        datasets: Optional[list[str]] = typer.Option(None, "--datasets",
                                                     help="dataset ids (repeatable or comma-separated); "
                                                          "default: all with a quality run"),
        mode: str = typer.Option("exact", "--mode", help="exact (the release's windowing) | fast (non-overlapping "
                                                         "windows)"),
        phases: Optional[list[str]] = typer.Option(None, "--phases", help="stride phases, e.g. 0,1,2 or all "
                                                                          "(default 0)"),
        store_vectors: bool = typer.Option(False, "--store-vectors", help=_help("store_vectors")),
        store_tokens: bool = typer.Option(False, "--store-tokens", help=_help("store_tokens")),
        camera: Optional[str] = typer.Option(None, "--camera", help=_help("camera")),
        episodes_per_unit: int = typer.Option(16, "--episodes-per-unit", help=_help("episodes_per_unit")),
        window_batch: int = typer.Option(64, "--window-batch", help=_help("window_batch")),
        num_actors: Optional[int] = typer.Option(None, "--num-actors", help=_help("num_actors")),
        decode_tasks: Optional[int] = typer.Option(None, "--decode-tasks", help=_help("decode_tasks")),
        model_threads: Optional[int] = typer.Option(None, "--model-threads", help=_help("model_threads")),
        agreement_fraction: float = typer.Option(0.01, "--agreement-fraction", help=_help("agreement_fraction")),
        address: Optional[str] = typer.Option(None, "--address", help="join an existing Ray cluster (default: "
                                                                      "embedded local)"),
        registry: Optional[list[str]] = typer.Option(None, "--registry", help="extra dataset registry YAML file(s)"),
        quiet: bool = typer.Option(False, "--quiet", help="no progress output"),
):
    """Label every kept frame with the LAM's latent actions (IDM) into <root>/labels/<label-set>/.

    Example: villax label --checkpoint root/lam/quickstart/final --root root --label-set quickstart --mode exact
    """
    if mode not in ("exact", "fast"):
        raise ConfigError("--mode", "mode", f"expected 'exact' or 'fast', got '{mode}'")
    try:
        cfg = LabelConfig(checkpoint=checkpoint, root=root, label_set=label_set, datasets=_split(datasets) or None,
                          mode=mode, phases=parse_phases(phases), store_vectors=store_vectors,
                          store_tokens=store_tokens, camera=camera, episodes_per_unit=episodes_per_unit,
                          window_batch=window_batch, num_actors=num_actors, decode_tasks=decode_tasks,
                          model_threads=model_threads, agreement_fraction=agreement_fraction)
    except ValidationError as exc:
        raise config_error(exc, "villax label") from None
    ctx = RunContext(workdir=str(Path(".").resolve()), ray_address=address,
                     registry_files=tuple(str(Path(r).resolve()) for r in registry or []), quiet=quiet)
    result = LabelStage().run(cfg, ctx)
    d = result.details
    typer.echo(f"label {label_set}: eligible {result.count_in}, labeled {result.count_out}, quarantined "
               f"{result.count_quarantined}; {d['units_run']}/{d['units']} units run, "
               f"{d['rows_per_s'] or 0:.1f} rows/s -> {d['output']}", err=True)
    typer.echo(json.dumps(result.to_dict(), indent=2, default=str))
