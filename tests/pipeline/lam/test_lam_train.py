"""LAM training through the pipeline: `villax lam train` and the DAG stage on a built mixture, and runs whose
shards and run folder are on an object store (the loopback S3 server), resumed exactly after a crash."""

from __future__ import annotations

import json
import os

import pytest
import torch
from typer.testing import CliRunner

from pipeline import storage
from pipeline.cli.lam import app as lam_app
from pipeline.engine import RunContext
from pipeline.lam.job import training_data
from pipeline.layout import StoreLayout
from pipeline.stages import STAGES
from pipeline.stages.lam_train import LamTrainConfig
from tests.villax_models.lam.training_checks import same_weights, strip_timing, tb_scalars
from villax_models.lam.run_folder import STATE_FILE
from villax_models.lam.train import checkpoint_step, latest_checkpoint, read_metrics, train_local

from .factory import real_mixture, world_config, world_data

STAGE_SETTINGS = dict(
    preset="tiny", steps=24, batch_size=4, lr=2e-3, warmup_steps=3, checkpoint_every=12, num_workers=1
)


def _local_reference(root: str, name: str, out: str, **settings) -> str:
    """The in-process loop on the same mixture (Ray workers run one torch thread: so does this)."""
    stage_cfg = LamTrainConfig(root=root, mixture=name, out=out, **settings)
    cfg, data, _ = training_data(root, name, stage_cfg.train_settings())
    return train_local(cfg.model_copy(update={"threads": 1}), data, out)


def test_cli_trains_on_a_real_mixture_like_the_in_process_loop(tmp_path_factory, tmp_path, ray_cluster):
    """`villax lam train` (1 Ray Train worker) on shards written by pipeline.mixture: it reads every
    train clip, the tiny model's loss falls, the data-derived config fits the registry indices
    (900, 901) and dims, and the result equals the in-process loop bit for bit. The DAG stage on
    the finished folder returns at once with the same checkpoint."""
    root, name = real_mixture(tmp_path_factory)
    out = tmp_path / "cli"
    args = [
        "train",
        "--mixture",
        name,
        "--root",
        root,
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--steps",
        "24",
        "--num-workers",
        "1",
        "--batch-size",
        "4",
        "--lr",
        "2e-3",
        "--warmup-steps",
        "3",
        "--checkpoint-every",
        "12",
        "--quiet",
    ]
    res = CliRunner().invoke(lam_app, args)
    assert res.exit_code == 0, res.output
    result = json.loads(res.output[res.output.index("{") :])
    d = result["details"]
    assert result["count_in"] == d["train_samples"] == 28  # every train clip of the mixture
    assert d["data_overrides"] == {"num_datasets": 902}  # tiny has 16 rows; the demo indices are 900, 901
    rows = read_metrics(str(out))
    avg = lambda key, part: sum(r[key] for r in part) / len(part)  # noqa: E731
    assert avg("loss", rows[-4:]) < 0.7 * avg("loss", rows[:4]), [r["loss"] for r in rows]
    assert avg("image_loss", rows[-4:]) < avg("image_loss", rows[:4])

    local = str(tmp_path / "local")
    same_weights(os.path.join(out, "final"), _local_reference(root, name, local, **STAGE_SETTINGS))
    assert strip_timing(read_metrics(local)) == strip_timing(rows)

    again = STAGES["lam_train"]().run(
        LamTrainConfig(root=root, mixture=name, out=str(out), **STAGE_SETTINGS), RunContext(workdir=str(tmp_path))
    )
    assert again.details["checkpoint"] == os.path.join(out, "final") and again.details["resumed_from_step"] == 24
    bad = CliRunner().invoke(lam_app, ["train", "--mixture", "nope", "--root", root, "--out", str(tmp_path / "x")])
    assert bad.exit_code == 1 and "not built" in bad.output and bad.output.startswith("error: ")


def test_object_store_run_resumes_exactly_from_the_store(tmp_path, s3_root):
    """Shards and run folder on S3 (in-process loop): a crash after step 5, a rerun resumes from the
    step-3 checkpoint it downloads, and the result equals an uninterrupted run on local disk bit for
    bit: weights, optimiser state, metrics rows. The store holds final/ (official layout), every
    checkpoint, metrics.jsonl and both attempts' TensorBoard files."""
    ref = train_local(world_config(), world_data(str(tmp_path / "world")), str(tmp_path / "ref"))
    data = world_data(f"{s3_root}/world")
    out = f"{s3_root}/lam/run"
    with pytest.raises(RuntimeError, match="fault_step=5"):
        train_local(world_config(fault_step=5), data, out)
    assert latest_checkpoint(out) == f"{out}/step-000003" and checkpoint_step(f"{out}/step-000003") == 3
    assert len(read_metrics(out)) == 5  # uploaded when the loop failed; rows 4, 5 get recomputed
    final = train_local(world_config(fault_step=5), data, out)
    assert final == f"{out}/final"
    assert sorted(storage.basename(u) for u in storage.list_files(final)) == [
        "extensions.safetensors",
        "model.safetensors",
        "model_config.json",
        "normalisation.json",
        "train_config.json",
    ]
    assert {d for d in storage.list_dirs(out)} >= {"step-000003", "step-000006", "step-000008", "final", "tb"}
    with storage.local_tree(final) as got:
        same_weights(ref, got)
    assert strip_timing(read_metrics(out)) == strip_timing(read_metrics(str(tmp_path / "ref")))
    with storage.local_tree(f"{out}/step-000008") as got:
        a = torch.load(tmp_path / "ref" / "step-000008" / STATE_FILE, weights_only=True)
        b = torch.load(os.path.join(got, STATE_FILE), weights_only=True)
        assert all(
            torch.equal(va[k], b["optimizer"]["state"][ka][k]) for ka, va in a["optimizer"]["state"].items() for k in va
        )
    with storage.local_tree(f"{out}/tb") as tb:
        assert len(os.listdir(tb)) == 2  # one event file per attempt; the second purges steps >= 4
        steps = [s for s, _ in tb_scalars(tb)["train/loss"]]
        assert steps == [1, 2, 3, 4, 5, 4, 5, 6, 7, 8]


def test_stage_on_the_object_store(tmp_path_factory, tmp_path, s3_root, ray_cluster):
    """The DAG stage (one Ray Train worker) with the mixture and the run folder on S3 (the mixture folder
    copied there as built): its result names the run on S3, and it equals the in-process loop on the
    local copy of the mixture. (A Ray Train restart from a checkpoint on S3, after a lost node:
    test_node_loss.py.)"""
    root, name = real_mixture(tmp_path_factory)
    storage.copy_tree(StoreLayout(root).mixture_dir(name), StoreLayout(s3_root).mixture_dir(name))
    settings = dict(STAGE_SETTINGS, steps=10, checkpoint_every=4)
    out = f"{s3_root}/lam/run"
    result = STAGES["lam_train"]().run(
        LamTrainConfig(root=s3_root, mixture=name, out=out, **settings), RunContext(workdir=str(tmp_path))
    )
    assert result.details["checkpoint"] == f"{out}/final" and result.details["metrics"] == f"{out}/metrics.jsonl"
    assert result.count_in == 28 and [r["step"] for r in read_metrics(out)] == list(range(1, 11))
    assert {"step-000004", "step-000008", "step-000010", "final", "tb"} <= set(storage.list_dirs(out))
    local = str(tmp_path / "local")
    with storage.local_tree(f"{out}/final") as got:
        same_weights(got, _local_reference(root, name, local, **settings))
    assert strip_timing(read_metrics(out)) == strip_timing(read_metrics(local))
