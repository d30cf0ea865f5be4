"""DAGs as data (``dags/*.yaml``), validated before anything runs, executed node by node on Ray.

    name: quickstart
    params: {root: "${workdir}/root"}         # overridable: --param root=/data/store
    nodes:
      ingest_demo:
        stage: ingest                         # a registered stage (pipeline.stages.STAGES)
        inputs: [sample]                      # nodes that must complete first
        params: {dataset: demo_rlds, source: "${workdir}/sample/rlds", root: "${root}"}

Every node gets a fingerprint: sha256 of its stage, its validated params, the code version and its
inputs' fingerprints. A completion marker stores it; a rerun skips nodes whose marker matches.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from pipeline.errors import ConfigError, config_error
from pipeline.fingerprint import bytes_digest, code_version
from pipeline.fingerprint import fingerprint as make_fingerprint
from pipeline.stages import STAGES

_REF = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


@dataclass
class Node:
    id: str
    stage: str
    params: dict[str, Any]
    inputs: list[str]
    config: Any = None  # the stage's validated Config, after substitution


@dataclass
class Dag:
    name: str
    path: str
    description: str
    params: dict[str, Any]
    nodes: dict[str, Node] = field(default_factory=dict)

    def order(self) -> list[str]:
        """Topological order, stable in declaration order."""
        done: list[str] = []
        remaining = dict(self.nodes)
        while remaining:
            ready = [n for n, node in remaining.items() if all(i in done for i in node.inputs)]
            done.extend(ready)
            for n in ready:
                del remaining[n]
        return done

    def ancestors(self, node_id: str) -> set[str]:
        seen: set[str] = set()
        stack = list(self.nodes[node_id].inputs)
        while stack:
            n = stack.pop()
            if n not in seen:
                seen.add(n)
                stack.extend(self.nodes[n].inputs)
        return seen


def _substitute(value: Any, params: dict[str, Any], path: str, where: str) -> Any:
    if isinstance(value, dict):
        return {k: _substitute(v, params, path, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_substitute(v, params, path, f"{where}[{i}]") for i, v in enumerate(value)]
    if not isinstance(value, str):
        return value

    def lookup(name: str) -> Any:
        if name not in params:
            raise ConfigError(path, where, f"unknown parameter '${{{name}}}' (known: {', '.join(sorted(params))})")
        if params[name] is None:
            raise ConfigError(path, where, f"parameter '{name}' has no value: pass --param {name}=...")
        return params[name]

    whole = _REF.fullmatch(value)
    if whole:
        return lookup(whole.group(1))
    return _REF.sub(lambda m: str(lookup(m.group(1))), value)


def load_dag(path: str | Path, workdir: str, overrides: dict[str, str] | None = None) -> Dag:
    """Parse and validate a DAG file; every problem is a ConfigError naming the file and the node."""
    path = str(path)
    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "DAG file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, "<yaml>", f"not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise ConfigError(path, "<root>", "expected a mapping with 'name' and 'nodes'")
    unknown = set(doc) - {"name", "description", "params", "nodes"}
    if unknown:
        raise ConfigError(path, sorted(unknown)[0], "unknown top-level key")
    if not isinstance(doc.get("name"), str) or not doc["name"]:
        raise ConfigError(path, "name", "required: a non-empty string")
    nodes = doc.get("nodes")
    if not isinstance(nodes, dict) or not nodes:
        raise ConfigError(path, "nodes", "required: a mapping of node id -> {stage, params, inputs}")
    declared = dict(doc.get("params") or {})
    for k in overrides or {}:
        if k not in declared:
            raise ConfigError(path, f"params.{k}", f"--param {k}: the DAG declares no such parameter")
    declared.update(overrides or {})
    # A parameter may refer to `workdir` and to parameters declared before it.
    params: dict[str, Any] = {"workdir": workdir}
    for k, v in declared.items():
        params[k] = None if v is None else _substitute(v, params, path, f"params.{k}")
    dag = Dag(doc["name"], path, doc.get("description", ""), params)
    for nid, spec in nodes.items():
        where = f"nodes.{nid}"
        if not isinstance(spec, dict):
            raise ConfigError(path, where, "expected a mapping with 'stage'")
        bad = set(spec) - {"stage", "params", "inputs"}
        if bad:
            raise ConfigError(path, f"{where}.{sorted(bad)[0]}", "unknown key (allowed: stage, params, inputs)")
        stage = spec.get("stage")
        if stage not in STAGES:
            raise ConfigError(path, f"{where}.stage", f"unknown stage '{stage}' (known: {', '.join(sorted(STAGES))})")
        inputs = spec.get("inputs") or []
        if not isinstance(inputs, list) or not all(isinstance(i, str) for i in inputs):
            raise ConfigError(path, f"{where}.inputs", "expected a list of node ids")
        for i in inputs:
            if i not in nodes:
                raise ConfigError(path, f"{where}.inputs", f"input '{i}' is not a node of this DAG")
        dag.nodes[nid] = Node(nid, stage, dict(spec.get("params") or {}), inputs)
    _check_cycles(dag)
    for node in dag.nodes.values():
        values = _substitute(node.params, params, path, f"nodes.{node.id}.params")
        try:
            node.config = STAGES[node.stage].Config.model_validate(values)
        except ValidationError as exc:
            raise config_error(exc, path, f"nodes.{node.id}.params") from None
    return dag


def _check_cycles(dag: Dag) -> None:
    state: dict[str, int] = {}

    def visit(n: str, trail: list[str]) -> None:
        if state.get(n) == 1:
            cycle = trail[trail.index(n) :] + [n]
            raise ConfigError(dag.path, f"nodes.{n}.inputs", f"cycle: {' -> '.join(cycle)}")
        if state.get(n) == 2:
            return
        state[n] = 1
        for i in dag.nodes[n].inputs:
            visit(i, trail + [n])
        state[n] = 2

    for n in dag.nodes:
        visit(n, [])


def _file_contents(config: Any) -> dict[str, str]:
    """Content hashes of the files a node reads its settings from (fields marked ``input_file`` in the
    stage's Config): editing a YAML in place must rerun the node although its path did not change."""
    found: dict[str, str] = {}
    for name, spec in type(config).model_fields.items():
        value = getattr(config, name)
        if (spec.json_schema_extra or {}).get("input_file") and isinstance(value, str) and Path(value).is_file():
            found[name] = bytes_digest(Path(value).read_bytes())
    return found


def fingerprint(node: Node, input_fps: list[str]) -> str:
    params = node.config.model_dump(mode="json")
    return make_fingerprint(
        dict(stage=node.stage, params=params, files=_file_contents(node.config), code=code_version(), inputs=input_fps),
        length=20,
    )
