"""ACT training in this process: exact resume after a crash, the checkpoint layout, resume guards, finetuning
from a checkpoint, and the held-out evaluation (samples from memory; Ray Train, the readers and the CLI:
tests/pipeline/stages/test_act_train_stage.py)."""

from __future__ import annotations

import json
import os

import pytest
import torch

from tests.villax_models.lam.training_checks import strip_timing
from villax_models.act import ActModel
from villax_models.act.batches import ActTrainData, step_indices
from villax_models.act.evaluate import action_l1
from villax_models.act.train import ActTrainConfig, checkpoint_step, read_metrics, train_local
from villax_models.lam.run_folder import STATE_FILE

from .factories import SampleList, make_sample, make_samples, tiny_config

MODEL = tiny_config(depth=1).model_dump()


@pytest.fixture(scope="module")
def data():
    return ActTrainData(make_samples(), stats={"robot": {"action": {"mean": [0.0, 0.0]}}}, names=("memory",))


def config(**kw) -> ActTrainConfig:
    base = dict(overrides=MODEL, steps=8, batch_size=4, lr=2e-3, warmup_steps=2, checkpoint_every=3, threads=1)
    return ActTrainConfig(**{**base, **kw})


def _weights(folder) -> dict[str, torch.Tensor]:
    return ActModel.from_pretrained(folder).state_dict()


def test_batches_are_a_function_of_seed_step_and_rank(data):
    a = step_indices(data.samples, 0, 5, 0, 6)
    assert a == step_indices(data.samples, 0, 5, 0, 6) and all(0 <= i < len(data.samples) for i in a)
    assert a != step_indices(data.samples, 0, 6, 0, 6) and a != step_indices(data.samples, 0, 5, 1, 6)

    class Weighted(SampleList):
        def draw(self, rng, count):  # the ACT reader's mixture draw: here, human samples only
            return rng.integers(9, 12, count)

    assert all(i >= 9 for i in step_indices(Weighted(data.samples.samples), 0, 3, 0, 20))


def test_crashed_run_resumes_to_exactly_the_uninterrupted_result(data, tmp_path):
    """8 steps straight vs. crashed after step 5 and rerun (resumes from the step-3 checkpoint): bit-identical
    weights, AdamW state and metrics rows (wall_s excepted); the loss falls."""
    ref = train_local(config(), data, str(tmp_path / "ref"))
    rows = read_metrics(str(tmp_path / "ref"))
    assert [r["step"] for r in rows] == list(range(1, 9))
    out = tmp_path / "crash"
    with pytest.raises(RuntimeError, match="fault_step=5"):
        train_local(config(fault_step=5), data, str(out))
    assert checkpoint_step(str(out / "step-000003")) == 3 and not (out / "step-000006").exists()
    final = train_local(config(fault_step=5), data, str(out))
    assert strip_timing(read_metrics(str(out))) == strip_timing(rows)
    a, b = _weights(ref), _weights(final)
    assert all(torch.equal(a[k], b[k]) for k in a)
    sa = torch.load(tmp_path / "ref" / "step-000008" / STATE_FILE, weights_only=True)
    sb = torch.load(out / "step-000008" / STATE_FILE, weights_only=True)
    assert int(sb["step"]) == 8
    for (ka, va), (kb, vb) in zip(sa["optimizer"]["state"].items(), sb["optimizer"]["state"].items(), strict=True):
        assert ka == kb and all(torch.equal(va[k], vb[k]) for k in va)


def test_checkpoint_layout_guards_and_finetuning_from_it(data, tmp_path):
    out = tmp_path / "pre"
    final = train_local(config(steps=4, checkpoint_every=2), data, str(out))
    assert sorted(p for p in os.listdir(out) if p.startswith("step-")) == ["step-000002", "step-000004"]
    assert set(os.listdir(out / "step-000004")) == {
        "act_config.json",
        "model.safetensors",
        STATE_FILE,
        "train_config.json",
        "normalisation.json",
        "checkpoint.json",
    }
    assert STATE_FILE not in os.listdir(final) and "normalisation.json" in os.listdir(final)
    record = json.load(open(out / "step-000004" / "train_config.json"))
    assert record["data"] == ["memory"] and record["mode"] == "pretrain" and record["steps"] == 4
    assert json.load(open(os.path.join(final, "normalisation.json"))) == data.stats
    keys = {"step", "lr", "grad_norm", "loss", "latent_loss", "action_loss", "latent_targets", "action_samples"}
    assert all(set(r) == keys | {"samples", "wall_s"} for r in read_metrics(str(out)))
    assert train_local(config(steps=4, checkpoint_every=2), data, str(out)) == final  # complete: at once
    with pytest.raises(ValueError, match=r"differs in \['batch_size'\]"):
        train_local(config(steps=6, batch_size=2), data, str(out))
    with pytest.raises(ValueError, match=r"differs in \['data'\]"):
        train_local(config(steps=6), ActTrainData(data.samples, data.stats, ("other",)), str(out))
    with pytest.raises(ValueError, match=r"model config differs in \['depth'\]"):
        train_local(config(steps=6, overrides={**MODEL, "depth": 2}), data, str(out))
    with pytest.raises(ValueError, match="already trained to step 4 > steps=3"):
        train_local(config(steps=3), data, str(out))

    robot = ActTrainData(SampleList([make_sample(i) for i in range(6)]), names=("robot",))
    ft = train_local(
        ActTrainConfig(mode="finetune", init=final, steps=2, batch_size=4, threads=1), robot, str(tmp_path / "ft")
    )
    start, tuned = _weights(final), _weights(ft)
    assert start.keys() == tuned.keys() and any(not torch.equal(start[k], tuned[k]) for k in start)
    rows = read_metrics(str(tmp_path / "ft"))
    assert all(r["loss"] == pytest.approx(r["action_loss"]) for r in rows)  # finetune: the action loss


def test_action_l1_of_a_trained_model(data, tmp_path):
    robot = SampleList([make_sample(i) for i in range(12)])
    final = train_local(
        config(steps=60, checkpoint_every=60, lr=3e-3, mode="finetune"),
        ActTrainData(robot, names=("r",)),
        str(tmp_path / "r"),
    )
    model = ActModel.from_pretrained(final)
    res = action_l1(model, robot, steps=8, limit=9, batch_size=4)
    assert res["samples"] == 9 and res["elements"] == 9 * 4 * 2 and res["per_dim_l1"][2] is None
    assert res["action_l1"] < 0.5 * res["zero_l1"], res  # well below predicting the mean
    assert action_l1(model, robot, steps=8, limit=9, batch_size=4) == res  # seeded
    random_init = ActModel(model.config)
    untrained = action_l1(random_init, robot, steps=8, limit=9, batch_size=4)
    assert untrained["action_l1"] > res["action_l1"]
    assert res["point_l1"] == res["action_l1"] and res["draws"] == 1  # one draw is its own point estimate
    # the mean of draws: closer to the truth than one draw of an untrained model's wide samples
    eight = action_l1(random_init, robot, steps=8, limit=9, batch_size=4, draws=8)
    assert eight["action_l1"] == untrained["action_l1"]  # draw 0 is the one-draw run's noise
    assert eight["point_l1"] < 0.9 * eight["action_l1"], eight
    with pytest.raises(ValueError, match="draws must be >= 1"):
        action_l1(model, robot, draws=0)
    with pytest.raises(ValueError, match="no actions"):
        action_l1(model, SampleList([make_sample(0, human=True)]))
