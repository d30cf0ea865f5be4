"""DAG validation and the runner's skip / force / until semantics, with a small real stage."""

import json
from pathlib import Path

import pytest
import yaml
from pydantic import Field

from pipeline import storage
from pipeline.dag import load_dag
from pipeline.engine import RunContext, StageResult
from pipeline.errors import ConfigError
from pipeline.runner import last_run, run_dag
from pipeline.stages import Stage, StageConfig, register


class WriteConfig(StageConfig):
    out: str
    text: str = Field(default="x")
    settings: str | None = Field(default=None, json_schema_extra={"input_file": True})


@register
class WriteFileStage(Stage):
    """Appends to a log so tests can see exactly which nodes did work."""

    name = "test_write"
    Config = WriteConfig

    def run(self, config, ctx):
        storage.write_text(config.out, config.text)
        with open(Path(ctx.workdir) / "work.log", "a") as f:
            f.write(config.out + "\n")
        return StageResult(
            count_in=1, count_out=1, throughput=1.0, throughput_unit="files/s", details={"out": config.out}
        )


DAG = """
name: t
params: {base: "${workdir}/out", text: hello}
nodes:
  a: {stage: test_write, params: {out: "${base}/a", text: "${text}"}}
  b: {stage: test_write, inputs: [a], params: {out: "${base}/b"}}
  c: {stage: test_write, inputs: [b], params: {out: "${base}/c"}}
"""


def _write(tmp_path, text):
    p = tmp_path / "dag.yaml"
    p.write_text(text)
    return str(p)


def _log(tmp_path):
    f = tmp_path / "work.log"
    return [Path(line).name for line in f.read_text().split()] if f.exists() else []


def test_rerun_skips_complete_nodes_and_force_until_work(tmp_path):
    path = _write(tmp_path, DAG)
    ctx = RunContext(workdir=str(tmp_path))
    rows = run_dag(load_dag(path, str(tmp_path)), ctx, log=lambda m: None)
    assert [r["status"] for r in rows] == ["completed"] * 3 and _log(tmp_path) == ["a", "b", "c"]
    rows = run_dag(load_dag(path, str(tmp_path)), ctx, log=lambda m: None)
    assert [r["status"] for r in rows] == ["skipped"] * 3 and _log(tmp_path) == ["a", "b", "c"]
    assert [r["status"] for r in last_run(str(tmp_path))] == ["skipped"] * 3
    rows = run_dag(load_dag(path, str(tmp_path)), ctx, force={"b"}, log=lambda m: None)
    assert [r["status"] for r in rows] == ["skipped", "completed", "skipped"]
    # A changed parameter changes a's fingerprint and so its descendants' too.
    rows = run_dag(load_dag(path, str(tmp_path), {"text": "bye"}), ctx, until="b", log=lambda m: None)
    assert [(r["node"], r["status"]) for r in rows] == [("a", "completed"), ("b", "completed")]
    assert (tmp_path / "out" / "a").read_text() == "bye"
    rec = last_run(str(tmp_path))
    assert rec[0]["throughput_unit"] == "files/s" and json.loads(rec[0]["details_json"])["out"].endswith("/a")


def test_failed_node_is_recorded_and_dependants_not_run(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "a").mkdir()  # a directory where the file should go: the write fails
    rows = run_dag(
        load_dag(_write(tmp_path, DAG), str(tmp_path)), RunContext(workdir=str(tmp_path)), log=lambda m: None
    )
    assert [r["status"] for r in rows] == ["failed", "not_run", "not_run"]
    assert rows[0]["error"]


@pytest.mark.parametrize(
    "text,field,problem",
    [
        ("name: t\nnodes:\n  a: {stage: nope}\n", "nodes.a.stage", "unknown stage 'nope'"),
        (
            "name: t\nnodes:\n  a: {stage: test_write, inputs: [zz], params: {out: o}}\n",
            "nodes.a.inputs",
            "'zz' is not a node",
        ),
        (
            "name: t\nnodes:\n  a: {stage: test_write, inputs: [b], params: {out: o}}\n"
            "  b: {stage: test_write, inputs: [a], params: {out: o}}\n",
            "nodes.a.inputs",
            "cycle: a -> b -> a",
        ),
        (
            "name: t\nnodes:\n  a: {stage: test_write, params: {out: o, colour: red}}\n",
            "nodes.a.params.colour",
            "Extra inputs",
        ),
        ("name: t\nnodes:\n  a: {stage: test_write, params: {}}\n", "nodes.a.params.out", "Field required"),
        (
            "name: t\nnodes:\n  a: {stage: test_write, params: {out: '${nowhere}'}}\n",
            "nodes.a.params.out",
            "unknown parameter",
        ),
        (
            "name: t\nparams: {src: null}\nnodes:\n  a: {stage: test_write, params: {out: '${src}'}}\n",
            "nodes.a.params.out",
            "--param src=",
        ),
        ("name: t\nnodes: [1, 2\n", "<yaml>", "not valid YAML"),
        ("nodes: {}\n", "name", "required"),
    ],
)
def test_malformed_dags_name_file_and_field(tmp_path, text, field, problem):
    with pytest.raises(ConfigError) as err:
        load_dag(_write(tmp_path, text), str(tmp_path))
    assert err.value.field == field and problem in err.value.problem and err.value.path.endswith("dag.yaml")


def test_shipped_dags_validate(tmp_path):
    root = Path(__file__).parents[2] / "dags"
    load_dag(root / "quickstart.yaml", str(tmp_path))
    pretrain = root / "villax_pretrain.yaml"
    load_dag(pretrain, str(tmp_path), {k: str(tmp_path) for k in _required_params(pretrain)})


def _required_params(path):
    return [k for k, v in (yaml.safe_load(path.read_text())["params"] or {}).items() if v is None]


def test_editing_a_config_file_in_place_reruns_the_node(tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("a: 1\n")
    path = _write(
        tmp_path, f"name: t\nnodes:\n  a: {{stage: test_write, params: {{out: '{tmp_path}/o', settings: '{cfg}'}}}}\n"
    )
    ctx = RunContext(workdir=str(tmp_path))
    run_dag(load_dag(path, str(tmp_path)), ctx, log=lambda m: None)
    assert run_dag(load_dag(path, str(tmp_path)), ctx, log=lambda m: None)[0]["status"] == "skipped"
    cfg.write_text("a: 2\n")
    assert run_dag(load_dag(path, str(tmp_path)), ctx, log=lambda m: None)[0]["status"] == "completed"
