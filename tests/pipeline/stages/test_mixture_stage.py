"""The mixture stage on Ray, run through the DAG runner: run record, reuse across an edit."""

import json
from pathlib import Path

from pipeline.dag import load_dag
from pipeline.engine import RunContext
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.mixture import edit
from pipeline.registry import load_registry
from pipeline.runner import last_run, run_dag
from pipeline.stages import STAGES
from tests.pipeline.mixture.factory import Ds, make_store, whole_segments, write_spec


def test_mixture_stage_on_ray_records_notes_and_reuses_clip_work(ray_cluster, tmp_path):
    assert "mixture" in STAGES
    root = tmp_path / "root"
    make_store(root, [Ds("demo_rlds", [24] * 6 + [4]), Ds("demo_ego", [30] * 3, proprio=False)])
    whole_segments(root, "demo_rlds")
    whole_segments(root, "demo_ego")
    spec = write_spec(
        tmp_path / "mix.yaml",
        "stage_mix",
        [
            dict(dataset_id="demo_rlds", weight=60),
            dict(dataset_id="demo_ego", weight=30),
            dict(dataset_id="kuka", weight=10),
        ],
        shard_samples=8,
        split=dict(train=0.7, val=0.3),
    )
    dag = tmp_path / "dag.yaml"
    dag.write_text(
        f"name: mixdag\nnodes:\n  mixture:\n    stage: mixture\n    params: {{spec: '{spec}', root: '{root}'}}\n"
    )
    ctx = RunContext(workdir=str(tmp_path / "w"), quiet=True)

    rows = run_dag(load_dag(str(dag), ctx.workdir), ctx, log=lambda m: None)
    assert rows[0]["status"] == "completed", rows[0]["error"]
    details = json.loads(last_run(ctx.workdir)[0]["details_json"])  # the run record carries the notes
    assert any("kuka: not ingested" in n for n in details["notes"])
    assert any("demo_rlds: 1 episode(s) shorter than one clip" in n for n in details["notes"])
    assert details["clip_index"] == {"reused": [], "built": ["demo_ego", "demo_rlds"]}
    assert rows[0]["throughput_unit"] == "clips/s" and rows[0]["count_out"] == sum(details["samples"].values())
    assert rows[0]["count_in"] == rows[0]["count_out"] + rows[0]["count_dropped"] == details["counts"]["read"]
    out = MixtureLayout(StoreLayout(str(root)).mixture_dir("stage_mix"))
    m = json.loads(open(out.manifest).read())
    assert m["notes"] == details["notes"] and len(m["shards"]) == len(list(Path(out.shards_dir).glob("*.tar")))

    # an edit of the spec file reruns the node (its content is part of the config) and reuses the clip work
    edit.edit_file(spec, edit.set_weight, load_registry(), dataset_id="demo_ego", weight=40)
    rows = run_dag(load_dag(str(dag), ctx.workdir), ctx, log=lambda m: None)
    assert rows[0]["status"] == "completed"
    details = json.loads(rows[0]["details_json"])
    assert details["clip_index"] == {"reused": ["demo_ego", "demo_rlds"], "built": []}
    assert details["stats"]["computed"] == []
    rows = run_dag(load_dag(str(dag), ctx.workdir), ctx, log=lambda m: None)
    assert rows[0]["status"] == "skipped"
