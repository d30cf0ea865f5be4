"""villax: robot logs and human video -> latent-action training data. Each verb maps to a stage.

\b
Examples:
    villax demo --workdir ./demo-workdir
    villax dag run dags/quickstart.yaml --workdir W
    villax dag status --workdir W --json
    villax ingest --dataset bridge_dataset --source /data/bridge_dataset/1.0.0 --root /data/store
"""
from __future__ import annotations

import json
import sys
from importlib import resources
from pathlib import Path
from typing import Optional

import typer

from pipeline.errors import VillaxError

app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False, rich_markup_mode=None)
dag_app = typer.Typer(help="Run, inspect and show DAGs (dags/*.yaml).", no_args_is_help=True)
app.add_typer(dag_app, name="dag")

RegistryOpt = typer.Option(None, "--registry", help="extra dataset registry YAML file(s)")


def _ctx(workdir: str, address: Optional[str], registry: Optional[list[str]], quiet: bool = False):
    from pipeline.stages import RunContext

    return RunContext(workdir=str(Path(workdir).resolve()), ray_address=address,
                      registry_files=tuple(str(Path(r).resolve()) for r in registry or []), quiet=quiet)


def packaged_dag(name: str) -> str:
    return str(resources.files("dags").joinpath(f"{name}.yaml"))


def _parse_params(items: Optional[list[str]]) -> dict[str, str]:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise VillaxError(f"--param '{item}': expected NAME=VALUE")
        k, v = item.split("=", 1)
        out[k] = v
    return out


def _run(dag_path: str, workdir: str, address, force, until, params, registry) -> list[dict]:
    from pipeline.dag import load_dag
    from pipeline.runner import run_dag

    ctx = _ctx(workdir, address, registry)
    dag = load_dag(dag_path, ctx.workdir, _parse_params(params))
    rows = run_dag(dag, ctx, force=set(force or []), until=until)
    bad = [r for r in rows if r["status"] in ("failed", "not_run")]
    if bad:
        raise VillaxError(f"{dag_path}: {len(bad)} node(s) did not complete: "
                          + ", ".join(f"{r['node']} ({r['status']}: {r['error']})" for r in bad))
    return rows


@dag_app.command("run")
def dag_run(dag: str = typer.Argument(..., help="DAG YAML file"),
            workdir: str = typer.Option(".", help="where outputs and run state live"),
            address: Optional[str] = typer.Option(None, help="join an existing Ray cluster (default: embedded local)"),
            force: Optional[list[str]] = typer.Option(None, help="rerun this node even if complete (repeatable)"),
            until: Optional[str] = typer.Option(None, help="run only this node and what it needs"),
            param: Optional[list[str]] = typer.Option(None, help="override a DAG parameter: NAME=VALUE (repeatable)"),
            registry: Optional[list[str]] = RegistryOpt):
    """Run a DAG; complete nodes whose fingerprint matches are skipped.

    Example: villax dag run dags/quickstart.yaml --workdir W --force train_lam
    """
    _run(dag, workdir, address, force, until, param, registry)


@dag_app.command("status")
def dag_status(workdir: str = typer.Option(".", help="the workdir of the run"),
               as_json: bool = typer.Option(False, "--json", help="print the run record as JSON")):
    """The last run's per-node status. Example: villax dag status --workdir W --json"""
    from pipeline.runner import last_run

    rows = last_run(str(Path(workdir).resolve()))
    if as_json:
        for r in rows:
            r["details"] = json.loads(r.pop("details_json"))
        typer.echo(json.dumps({"run_id": rows[0]["run_id"] if rows else None, "dag": rows[0]["dag"] if rows else None,
                               "nodes": rows}, indent=2, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"run {rows[0]['run_id']} of {rows[0]['dag']}" if rows else "run")
    for col in ("node", "stage", "status", "in", "out", "dropped", "quarantined", "wall s", "throughput"):
        t.add_column(col)
    for r in rows:
        tp = f"{r['throughput']:.1f} {r['throughput_unit']}" if r["throughput"] else ""
        t.add_row(r["node"], r["stage"], r["status"], str(r["count_in"]), str(r["count_out"]), str(r["count_dropped"]),
                  str(r["count_quarantined"]), f"{r['wall_s']:.1f}", tp)
    Console().print(t)


@dag_app.command("show")
def dag_show(dag: str = typer.Argument(..., help="DAG YAML file"),
             workdir: str = typer.Option(".", help="used to resolve ${workdir}"),
             param: Optional[list[str]] = typer.Option(None, help="NAME=VALUE")):
    """Print the graph: nodes in run order with their inputs and resolved params."""
    from pipeline.dag import load_dag

    d = load_dag(dag, str(Path(workdir).resolve()), _parse_params(param))
    typer.echo(f"{d.name}: {d.description}".rstrip(": "))
    for nid in d.order():
        n = d.nodes[nid]
        arrow = f" <- {', '.join(n.inputs)}" if n.inputs else ""
        typer.echo(f"  {nid} [{n.stage}]{arrow}")
        for k, v in n.config.model_dump(mode="json").items():
            typer.echo(f"      {k}: {v}")


@app.command()
def demo(workdir: str = typer.Option("demo-workdir", help="where the sample, the store and all outputs go"),
         address: Optional[str] = typer.Option(None, help="join an existing Ray cluster")):
    """Generate the embedded sample (if absent) and run dags/quickstart.yaml end to end.

    Example: villax demo --workdir /tmp/villax-demo
    """
    import time

    t0 = time.monotonic()
    rows = _run(packaged_dag("quickstart"), workdir, address, None, None, None, None)
    from pipeline.summary import print_summary

    print_summary(str(Path(workdir).resolve()), rows, time.monotonic() - t0)


@app.command()
def ingest(dataset: str = typer.Option(..., help="registry dataset_id"),
           source: str = typer.Option(..., help="source folder (format-specific)"),
           root: str = typer.Option(..., help="episode store root"),
           format: Optional[str] = typer.Option(None, help="override the registry's source_format"),
           address: Optional[str] = typer.Option(None, help="join an existing Ray cluster"),
           registry: Optional[list[str]] = RegistryOpt):
    """Ingest one dataset into the episode store (one Ray task per file/episode).

    Example: villax ingest --dataset bridge_dataset --source ../shared/data/rlds/bridge_dataset/1.0.0 --root store
    """
    from pipeline.stages.ingest import IngestConfig, IngestStage

    _run_stage(IngestStage, IngestConfig(dataset=dataset, source=source, root=root, format=format), address, registry)


def _run_stage(stage_cls, config, address=None, registry=None) -> None:
    ctx = _ctx(".", address, registry)
    result = stage_cls().run(config, ctx)
    typer.echo(json.dumps(result.to_dict(), indent=2, default=str))


def _mount_optional() -> None:
    """Commands of stages that live in their own packages (mounted lazily to keep `--help` fast)."""
    import importlib

    for module, attr, name, kind in (("pipeline.stages.quality", "quality_app", "quality", "app"),
                                     ("pipeline.stages.mixture", "mixture_app", "mixture", "app"),
                                     ("pipeline.stages.lam_train", "lam_app", "lam", "app"),
                                     ("pipeline.labeling.cli", "label_command", "label", "command"),
                                     ("pipeline.query.cli", "query_command", "query", "command"),
                                     ("pipeline.query.labels_cli", "labels_app", "labels", "app")):
        try:
            obj = getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.split(".")[0] in ("pipeline", "villax_models"):
                continue  # that stage is not part of this build
            raise
        if kind == "app":
            app.add_typer(obj, name=name)
        else:
            app.command(name)(obj)


def run(typer_app: typer.Typer) -> None:
    """Run a Typer app as a command: VillaxError -> "error: ..." and exit 1, usage errors as click shows them."""
    try:
        typer_app(standalone_mode=False)
    except VillaxError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(1)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # usage errors: typer raises its vendored click's, not click's own
        import click

        try:
            from typer._click.exceptions import ClickException as TyperClickException
        except ImportError:  # typer versions that use click directly
            TyperClickException = click.ClickException
        if isinstance(exc, (click.ClickException, TyperClickException)):
            exc.show()
            sys.exit(exc.exit_code)
        raise


def main() -> None:
    import os

    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TensorFlow (fixture writing) is noisy on import
    _mount_optional()
    run(app)


if __name__ == "__main__":
    main()
