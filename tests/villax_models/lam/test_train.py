"""LAM training: exact resume, checkpoint layout, Ray Train with 1 and 2 workers (clips from memory).

The same loop on shards and run folders on an object store, on a multi-node cluster, and behind the
DAG stage and the CLI: tests/pipeline/lam/.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest
import torch
from pydantic import ValidationError
from safetensors.torch import load_file

from experiments.lam.synthetic import EMBODIMENTS, dataset_stats, make_samples
from villax_models.lam import LatentActionModel
from villax_models.lam.train import (
    STATE_FILE,
    TrainConfig,
    TrainData,
    checkpoint_complete,
    checkpoint_step,
    fit,
    latest_checkpoint,
    lr_at,
    read_metrics,
    train_local,
)

from .factories import ClipList
from .training_checks import same_weights, strip_timing, tb_scalars

OVERRIDES = {"num_datasets": 8, "proprio_state_dim": 3, "proprio_action_dim": 3}


@pytest.fixture(scope="module")
def world():
    """A small synthetic world: two robot embodiments (K = 2, 4) and proprio-free human clips."""
    samples = sum(
        (make_samples(EMBODIMENTS[d], 4, 4, 3, seed=0) for d in ("synth_arm_a", "synth_arm_b", "synth_human")), []
    )
    return TrainData(ClipList(samples), dataset_stats(samples), ("world",))


def config(**kw) -> TrainConfig:
    base = dict(
        overrides=OVERRIDES,
        steps=8,
        batch_size=3,
        lr=1e-3,
        warmup_steps=2,
        schedule="cosine",
        checkpoint_every=3,
        dead_code_every=2,
        threads=1,
    )
    return TrainConfig(**{**base, **kw})


def test_lr_schedule_and_settings_are_validated():
    cfg = TrainConfig(lr=1.0, warmup_steps=4, steps=14, schedule="cosine")
    assert [lr_at(s, cfg) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_at(4, cfg) == 1.0 and lr_at(9, cfg) == pytest.approx(0.5)
    assert lr_at(13, cfg) == pytest.approx(0.0245, abs=1e-3)
    const = TrainConfig(lr=1.0, warmup_steps=4, steps=14)
    assert lr_at(13, const) == 1.0  # the paper: warmup, then constant
    for bad, where in (
        ({"preset": "huge"}, "preset"),
        ({"overrides": {"d_tt": 4}}, "d_tt"),
        ({"steps": 0}, "steps"),
        ({"schedule": "linear"}, "schedule"),
        ({"stpes": 3}, "stpes"),
    ):
        with pytest.raises(ValidationError, match=where):
            TrainConfig(**bad)
    assert all(f.description for f in TrainConfig.model_fields.values())  # the CLI's help comes from them


def test_interrupted_runs_resume_to_exactly_the_uninterrupted_result(world, tmp_path):
    """8 steps straight vs. crashed after step 5 (resume from the step-3 checkpoint) and after step 7
    (resume from step 6, a dead-code restart step): bit-identical weights, optimiser state and
    metrics rows (wall_s excepted: it is a timing). Codebook restarts happen at steps 2, 4, 6, 8."""
    ref = train_local(config(), world, str(tmp_path / "ref"))
    rows = read_metrics(str(tmp_path / "ref"))
    assert [r["step"] for r in rows] == list(range(1, 9))
    assert sum(r["codes_restarted"] for r in rows) > 0  # the restart path is exercised
    for crash, resumed_from in ((5, 3), (7, 6)):
        out = tmp_path / f"crash{crash}"
        with pytest.raises(RuntimeError, match=f"fault_step={crash}"):
            train_local(config(fault_step=crash), world, str(out))
        assert checkpoint_step(str(out / f"step-{resumed_from:06d}")) == resumed_from
        assert len(read_metrics(str(out))) == crash  # rows past the checkpoint get recomputed
        final = train_local(config(fault_step=crash), world, str(out))
        same_weights(ref, final)
        assert strip_timing(read_metrics(str(out))) == strip_timing(rows)
        a = torch.load(tmp_path / "ref" / "step-000008" / STATE_FILE, weights_only=True)
        b = torch.load(out / "step-000008" / STATE_FILE, weights_only=True)
        for (ka, va), (kb, vb) in zip(a["optimizer"]["state"].items(), b["optimizer"]["state"].items(), strict=True):
            assert ka == kb and all(torch.equal(va[k], vb[k]) for k in va)
        # the weights at the crash step, computed uninterrupted and after the resume, are identical
        before = load_file(out / "_fault" / f"step-{crash}-from-0-rank-0.safetensors")
        after = load_file(out / "_fault" / f"step-{crash}-from-{resumed_from}-rank-0.safetensors")
        assert all(torch.equal(before[k], after[k]) for k in before)


def test_checkpoint_layout_logs_and_resume_guards(world, tmp_path):
    out = tmp_path / "run"
    short = dict(steps=4, checkpoint_every=2, dead_code_every=3)
    final = train_local(config(**short), world, str(out))
    assert sorted(p for p in os.listdir(out) if p.startswith("step-")) == ["step-000002", "step-000004"]
    step = out / "step-000004"
    assert {
        "model_config.json",
        "model.safetensors",
        "extensions.safetensors",
        STATE_FILE,
        "train_config.json",
        "normalisation.json",
        "checkpoint.json",
    } == set(os.listdir(step))
    assert STATE_FILE not in os.listdir(final)  # final/ is the model only
    meta = json.load(open(step / "model_config.json"))
    assert meta["architecture"] == "IgorModel" and meta["config"]["num_datasets"] == 8
    model = LatentActionModel.from_pretrained(final)
    assert model.has_proprio_fdm and model.config.proprio_state_dim == 3
    state = torch.load(step / STATE_FILE, weights_only=True)  # tensors only: loads under weights_only
    assert int(state["step"]) == 4 and state["usage"].shape == (16,) and state["recent"].shape[1] == 16
    assert json.load(open(step / "normalisation.json")) == json.loads(json.dumps(world.stats))
    record = json.load(open(step / "train_config.json"))
    assert record["shards"] == ["world"] and record["out"] == str(out) and record["steps"] == 4
    rows = read_metrics(str(out))
    keys = {
        "step",
        "lr",
        "grad_norm",
        "loss",
        "image_loss",
        "proprio_loss",
        "proprio_state_loss",
        "proprio_action_loss",
        "vq_loss",
        "perplexity",
        "codes_used",
        "codes_restarted",
        "samples",
        "wall_s",
    }
    assert all(set(r) == keys for r in rows)
    tb = tb_scalars(str(out / "tb"))
    assert [s for s, _ in tb["train/loss"]] == [1, 2, 3, 4]
    assert [v for _, v in tb["train/loss"]] == pytest.approx([r["loss"] for r in rows])
    # a folder a kill left half-copied (here: a truncated weights file) is never resumed from
    shutil.copytree(step, out / "step-000006")
    with open(out / "step-000006" / "model.safetensors", "r+b") as f:
        f.truncate(100)
    assert latest_checkpoint(str(out)) == str(step) and not checkpoint_complete(str(out / "step-000006"))
    shutil.rmtree(out / "step-000006")
    # complete: a rerun returns at once; a different data order or model is refused
    assert train_local(config(**short), world, str(out)) == final
    longer = dict(short, steps=6)
    with pytest.raises(ValueError, match=r"differs in \['batch_size'\]"):
        train_local(config(**longer, batch_size=2), world, str(out))
    with pytest.raises(ValueError, match=r"differs in \['shards'\]"):
        train_local(config(**longer), TrainData(world.clips, world.stats, ("other",)), str(out))
    with pytest.raises(ValueError, match=r"model config differs in \['mlp_ratio'\]"):
        train_local(config(**longer, overrides={**OVERRIDES, "mlp_ratio": 3.0}), world, str(out))
    with pytest.raises(ValueError, match="already trained to step 4 > steps=3"):
        train_local(config(**dict(short, steps=3)), world, str(out))


def test_ray_two_workers_ddp_failure_restart_is_exact(world, tmp_path, ray_cluster):
    """TorchTrainer with 2 CPU workers (DDP over gloo): a worker group that crashes after step 5 is
    restarted by Ray (FailureConfig) from the step-3 checkpoint (ray.train.get_checkpoint); the
    weights at step 5 equal those of the uninterrupted first attempt, on both ranks."""
    out = tmp_path / "ddp"
    final = fit(config(steps=6, batch_size=2, num_workers=2, max_failures=1, fault_step=5), world, str(out))
    assert os.path.isdir(final) and os.path.isfile(out / "checkpoint_manager_snapshot.json")
    assert sorted(p for p in os.listdir(out) if p.startswith("step-")) == ["step-000003", "step-000006"]
    dumps = {n: load_file(out / "_fault" / n) for n in os.listdir(out / "_fault")}
    assert sorted(dumps) == [f"step-5-from-{s}-rank-{r}.safetensors" for s in (0, 3) for r in (0, 1)]
    ref = dumps["step-5-from-0-rank-0.safetensors"]
    for other in dumps.values():  # resumed == uninterrupted, and the DDP replicas agree
        assert all(torch.equal(ref[k], other[k]) for k in ref)
    rows = read_metrics(str(out))
    assert [r["step"] for r in rows] == list(range(1, 7)) and rows[-1]["samples"] == 6 * 2 * 2
    assert LatentActionModel.from_pretrained(final).has_proprio_fdm
