"""Inputs of the LAM training tests: a mixture built by pipeline.mixture.build, and the synthetic world's shards."""

from __future__ import annotations

import os

from experiments.lam.synthetic import EMBODIMENTS, dataset_stats, make_samples, write_shards
from pipeline.mixture.build import build_mixture
from pipeline.mixture.codec import ShardIndex
from pipeline.mixture.spec import load_spec
from pipeline.registry import load_registry
from tests.pipeline.mixture.factory import Ds, make_store, whole_segments, write_spec
from villax_models.lam.train import TrainConfig, TrainData

_BUILT: dict[str, tuple[str, str]] = {}
OVERRIDES = {"num_datasets": 8, "proprio_state_dim": 3, "proprio_action_dim": 3}


def real_mixture(tmp_path_factory) -> tuple[str, str]:
    """(root, mixture name) of a mixture built by pipeline.mixture.build from a tiny store: a robot
    dataset with 3-d states / 2-d actions at K=2 and a proprio-free human dataset at K=3, 4-frame
    clips. Built once per test session."""
    if "m" not in _BUILT:
        base = tmp_path_factory.mktemp("lam_mixture")
        root = base / "root"
        reg = load_registry()
        make_store(root, [Ds("demo_rlds", [30] * 6), Ds("demo_ego", [40] * 4, proprio=False)])
        whole_segments(root, "demo_rlds")
        whole_segments(root, "demo_ego")
        spec = write_spec(
            base / "lamtest.yaml",
            "lamtest",
            [dict(dataset_id="demo_rlds", weight=70), dict(dataset_id="demo_ego", weight=30)],
            shard_samples=8,
            split=dict(train=0.8, val=0.2),
        )
        build_mixture(load_spec(spec, reg), reg, str(root), log=lambda m: None)
        _BUILT["m"] = (str(root), "lamtest")
    return _BUILT["m"]


def world_samples() -> list[dict]:
    """A small synthetic world: two robot embodiments (K = 2, 4) and proprio-free human clips."""
    return sum(
        (make_samples(EMBODIMENTS[d], 4, 4, 3, seed=0) for d in ("synth_arm_a", "synth_arm_b", "synth_human")), []
    )


def world_data(shard_dir: str) -> TrainData:
    """The world written as shards into ``shard_dir`` (a local folder or a URI), read back by ShardIndex."""
    samples = world_samples()
    shards = write_shards(samples, shard_dir, shard_samples=10)
    return TrainData(ShardIndex(shards), dataset_stats(samples), tuple(os.path.basename(s) for s in shards))


def world_config(**kw) -> TrainConfig:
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
