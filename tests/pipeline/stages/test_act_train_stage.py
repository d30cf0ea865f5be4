"""`villax act train` on a labelled store (Ray Train, the ACT readers): pretraining over a mixture of robot
and human-video datasets, finetuning one embodiment from the pretrained checkpoint with the held-out action
L1, and the command's options and errors. (Exact resume after a crash: tests/villax_models/act/test_train.py;
the Ray Train session's resume from its snapshot is the LAM trainer's, tests/villax_models/lam/test_train.py.)"""

from __future__ import annotations

import json
import os

import pytest
import torch
import typer
from typer.testing import CliRunner

from pipeline.act.training import evaluate, training_data
from pipeline.cli import app as villax_app
from pipeline.cli.act import app as act_app
from pipeline.cli.options import option_name
from pipeline.errors import ConfigError
from pipeline.stages import STAGES
from pipeline.stages.act_train import ActTrainStageConfig
from tests.pipeline.query import factory as F
from villax_models.act import ActModel, ActModelConfig, ActTrainConfig
from villax_models.act.train import read_metrics

FAST = ["--preset", "tiny", "--overrides", "depth=1", "--batch-size", "4", "--lr", "2e-3", "--quiet"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The query factory's world (bridge and jaco_play robots, demo_ego human video), labelled (set v1: 2 tokens
    of a 4-wide codebook) and mixed (bridge 2 : jaco_play 1 : demo_ego 1)."""
    root = str(tmp_path_factory.mktemp("act-store"))
    w = F.make_world(root)
    F.label_world(w, "v1", codebook=F.make_codebook(seed=1))
    F.build_mixture(root, "mix", F.DOC_MIXTURE)
    return root


def _train(*args: str) -> dict:
    res = CliRunner().invoke(act_app, ["train", *args])
    assert res.exit_code == 0, res.output
    return json.loads(res.output[res.output.index("{") :])


def test_pretrain_then_finetune_with_held_out_l1(store, tmp_path, ray_cluster):
    pre = str(tmp_path / "pre")
    args = ["--mode", "pretrain", "--root", store, "--mixture", "mix", "--label-set", "v1", "--out", pre, *FAST]
    first = _train(*args, "--steps", "4", "--checkpoint-every", "2")["details"]
    assert first["datasets"] == {"bridge": 29, "jaco_play": 25, "demo_ego": 16}  # the readers' samples
    assert first["data_overrides"] == {"num_datasets": 904}  # the registry's largest index is 903
    assert first["resumed_from_step"] == 0 and first["steps"] == 4
    rows = read_metrics(pre)
    assert all(r["latent_targets"] > 0 for r in rows)
    assert any(r["action_samples"] < 4 for r in rows)  # human video in the batches: latents only

    again = _train(*args, "--steps", "4", "--checkpoint-every", "2")["details"]  # complete: returns at once
    assert again["resumed_from_step"] == 4 and again["checkpoint"] == first["checkpoint"] and read_metrics(pre) == rows
    meta = json.load(open(os.path.join(pre, "final", "act_config.json")))
    assert meta["config"]["num_datasets"] == 904 and meta["config"]["depth"] == 1
    norm = json.load(open(os.path.join(pre, "final", "normalisation.json")))
    assert set(norm) == {"bridge", "jaco_play", "demo_ego"} and norm["demo_ego"]["action"] is None

    ft = str(tmp_path / "ft")
    init = os.path.join(pre, "final")
    fargs = ["--mode", "finetune", "--root", store, "--dataset", "jaco_play", "--label-set", "v1", "--out", ft]
    res = _train(*fargs, "--init", init, "--val-ratio", "0.3", "--steps", "4", "--eval-samples", "8", *FAST)
    d = res["details"]
    assert d["init"] == init and d["datasets"] == {"jaco_play": 14} and d["data_overrides"] == {}
    assert all(r["loss"] == pytest.approx(r["action_loss"]) for r in read_metrics(ft))  # finetune: action loss
    start, tuned = ActModel.from_pretrained(init).state_dict(), ActModel.from_pretrained(d["checkpoint"]).state_dict()
    assert any(not torch.equal(start[k], tuned[k]) for k in start)
    ev = d["eval"]
    assert ev["split"] == "val" and ev["samples"] == 8 and 0 < ev["elements"] <= 8 * 4 * 3  # 8 of its 11 samples
    assert ev["action_l1"] > 0 and ev["zero_l1"] > 0 and ev["point_l1"] > 0 and ev["draws"] == 4
    again = evaluate(store, "jaco_play", "v1", d["checkpoint"], val_ratio=0.3, limit=8, draws=4)  # issue 17's
    assert again == ev


def test_command_options_are_the_config_fields_and_errors_are_one_line(store, tmp_path):
    cmd = typer.main.get_command(villax_app).commands["act"].commands["train"]
    options = {o for p in cmd.params for o in p.opts} - {"--help"}
    fields = {
        n for n, f in ActTrainStageConfig.model_fields.items() if (f.json_schema_extra or {}).get("cli") is not False
    }
    shared = {o for o in options if o.lstrip("-") in ("address", "registry", "quiet", "verbose")}
    assert options == {option_name(n) for n in fields} | shared and "--address" in shared
    assert "act_train" in STAGES
    both = CliRunner().invoke(
        act_app,
        [
            "train",
            "--root",
            store,
            "--mixture",
            "mix",
            "--dataset",
            "bridge",
            "--label-set",
            "v1",
            "--out",
            str(tmp_path / "x"),
        ],
    )
    assert both.exit_code == 1 and both.output.startswith("error: ") and "exactly one of mixture" in both.output
    nolabels = CliRunner().invoke(
        act_app, ["train", "--root", store, "--mixture", "mix", "--label-set", "nope", "--out", str(tmp_path / "y")]
    )
    assert nolabels.exit_code == 1 and nolabels.output.startswith("error: "), nolabels.output


def test_the_model_must_fit_the_data(store, tmp_path):
    """From scratch the data-decided fields are fitted (an explicit override that does not fit is named); a
    checkpoint given with --init must fit as it is."""
    settings, data, facts = training_data(ActTrainConfig(), root=store, label_set="v1", dataset="jaco_play")
    assert facts["data_overrides"] == {} and settings.model_settings().latent_dim == 2 * 4  # tiny fits jaco_play (5)
    assert data.names == ("dataset:jaco_play", "labels:v1") and set(data.stats) == {"jaco_play"}
    with pytest.raises(ConfigError, match=r"overrides.state_dim.*needs 4"):
        training_data(ActTrainConfig(overrides={"state_dim": 2}), root=store, label_set="v1", dataset="jaco_play")
    other = tmp_path / "other"
    ActModel(ActModelConfig.preset("tiny", depth=1, num_datasets=904, latent_code_dim=8)).save_pretrained(other)
    with pytest.raises(ConfigError, match=r"field 'latent_code_dim': the checkpoint's latent_code_dim is 8.* needs 4"):
        training_data(ActTrainConfig(init=str(other)), root=store, label_set="v1", mixture="mix")
    with pytest.raises(ConfigError, match="not an ACT checkpoint"):
        training_data(ActTrainConfig(init=str(tmp_path)), root=store, label_set="v1", mixture="mix")
