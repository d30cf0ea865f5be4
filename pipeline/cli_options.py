"""CLI options generated from a stage's pydantic config: each setting is declared once, in its config.

    command = config_command(LabelConfig, run_label, name="label", summary=..., example=...)
    app.command("label")(command)

Every field of the config becomes ``--field-name`` with the field's default and its ``description`` as
help; ``Literal`` fields list their choices; list fields take repeated or comma-separated values; dict
fields take repeated ``KEY=VALUE`` (values parsed as YAML scalars). A field whose
``json_schema_extra`` says ``{"cli": False}`` is left out (values the stage computes itself). The
command adds the run options every stage shares (``--address``, ``--registry``, ``--quiet``), builds
the config (validation errors name the option: ``villax label: field '--label-set': ...``), runs the
stage and prints its result as JSON.
"""
from __future__ import annotations

import inspect
import json
import types
import typing
from pathlib import Path
from typing import Any, Callable, Literal, Optional, Union

import typer
import yaml
from pydantic import BaseModel, ValidationError

from pipeline.engine import RunContext, StageResult
from pipeline.errors import ConfigError

RUN_OPTIONS = ("address", "registry", "quiet")


def option_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def run_context(address: str | None = None, registry: list[str] | None = None, quiet: bool = False,
                workdir: str = ".") -> RunContext:
    """The one RunContext factory of the command line."""
    return RunContext(workdir=str(Path(workdir).resolve()), ray_address=address,
                      registry_files=tuple(str(Path(r).resolve()) for r in registry or []), quiet=quiet)


def _unwrap(annotation: Any) -> tuple[Any, bool]:
    """(the annotation without None, whether None was allowed)."""
    origin = typing.get_origin(annotation)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(args) < len(typing.get_args(annotation))
        return (args[0] if len(args) == 1 else Union[tuple(args)]), optional
    return annotation, False


def _cli_type(annotation: Any) -> tuple[Any, str]:
    """(the type typer parses, how to turn it back: 'scalar' | 'list' | 'dict' | 'union')."""
    ann, _ = _unwrap(annotation)
    origin = typing.get_origin(ann)
    if ann in (str, int, float, bool):
        return ann, "scalar"
    if origin is Literal:
        return ann, "scalar"
    if origin is list:
        return list[str], "list"
    if origin is dict:
        return list[str], "dict"
    return list[str], "union"     # e.g. list[int] | Literal["all"]: strings in, pydantic decides


def _choices(annotation: Any) -> list[str]:
    ann, _ = _unwrap(annotation)
    out: list[str] = []
    for part in typing.get_args(ann) if typing.get_origin(ann) in (Union, types.UnionType) else [ann]:
        if typing.get_origin(part) is Literal:
            out.extend(str(a) for a in typing.get_args(part))
    return out


def _parameters(config: type[BaseModel], exclude: set[str]) -> tuple[list[inspect.Parameter], dict[str, str]]:
    params, kinds = [], {}
    for name, field in config.model_fields.items():
        extra = field.json_schema_extra if isinstance(field.json_schema_extra, dict) else {}
        if name in exclude or extra.get("cli") is False:
            continue
        typ, kind = _cli_type(field.annotation)
        help_text = field.description or ""
        choices = _choices(field.annotation)
        if kind != "scalar" and choices:
            help_text += f" (or: {', '.join(choices)})"
        if kind in ("list", "union"):
            help_text += " (repeatable, or comma-separated)"
        if kind == "dict":
            help_text += " (repeatable KEY=VALUE)"
        required = field.is_required()
        default = ... if required else (None if kind != "scalar" else field.get_default(call_default_factory=True))
        if kind == "scalar" and typ is bool:
            opt = typer.Option(default, f"{option_name(name)}/--no-{name.replace('_', '-')}", help=help_text)
        else:
            opt = typer.Option(default, option_name(name), help=help_text, show_default=not required)
        annotation = typ if kind == "scalar" and (required or default is not None) else Optional[typ]
        params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=opt, annotation=annotation))
        kinds[name] = kind
    return params, kinds


def _value(kind: str, raw: Any, where: str) -> Any:
    if raw is None or kind == "scalar":
        return raw
    items = [v.strip() for item in raw for v in str(item).split(",") if v.strip()]
    if kind == "dict":
        out = {}
        for item in items:
            if "=" not in item:
                raise ConfigError(where, "", f"expected KEY=VALUE, got '{item}'")
            k, v = item.split("=", 1)
            out[k] = yaml.safe_load(v)
        return out
    if not items:
        return None
    if kind == "union" and len(items) == 1:
        return items[0]      # a single word may be a Literal alternative ('all'); pydantic decides
    return items


def build_config(config: type[BaseModel], values: dict[str, Any], kinds: dict[str, str], where: str) -> BaseModel:
    data = {k: _value(kinds[k], v, f"{where} {option_name(k)}") for k, v in values.items()}
    data = {k: v for k, v in data.items() if v is not None or not config.model_fields[k].is_required()}
    try:
        return config.model_validate({k: v for k, v in data.items() if v is not None})
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = err["loc"][0] if err["loc"] else ""
        raise ConfigError(where, option_name(str(loc)) if loc in config.model_fields else str(loc), err["msg"]) from None


def print_result(result: StageResult) -> None:
    typer.echo(json.dumps(result.to_dict(), indent=2, default=str))


def config_command(config: type[BaseModel], run: Callable[[Any, RunContext], Any], *, name: str, summary: str,
                   example: str, exclude: tuple[str, ...] = (), report: Callable[[Any], None] = print_result,
                   fixed: dict[str, Any] | None = None) -> Callable[..., None]:
    """A typer command whose options are ``config``'s fields plus the shared run options.

    ``fixed`` supplies fields the command sets itself (left out of the options)."""
    params, kinds = _parameters(config, set(exclude) | set(fixed or {}))
    shared = [
        inspect.Parameter("address", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[str],
                          default=typer.Option(None, "--address", help="join an existing Ray cluster (default: an "
                                               "embedded local one)")),
        inspect.Parameter("registry", inspect.Parameter.KEYWORD_ONLY, annotation=Optional[list[str]],
                          default=typer.Option(None, "--registry", help="extra dataset registry YAML file(s)")),
        inspect.Parameter("quiet", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                          default=typer.Option(False, "--quiet", help="no progress output")),
    ]

    def command(**kwargs: Any) -> None:
        ctx = run_context(kwargs.pop("address"), kwargs.pop("registry"), kwargs.pop("quiet"))
        cfg = build_config(config, {**kwargs, **(fixed or {})}, {**kinds, **{k: "scalar" for k in fixed or {}}},
                           f"villax {name}")
        report(run(cfg, ctx))

    command.__signature__ = inspect.Signature(params + shared)  # type: ignore[attr-defined]
    command.__name__ = name.replace("-", "_")
    command.__doc__ = f"{summary}\n\nExample: {example}"
    return command
