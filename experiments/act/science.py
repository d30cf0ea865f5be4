"""The ACT science experiment, per seed: world -> store -> mixture -> LAMs -> label sets -> ACT runs.

``run_seed`` (script: ``experiments/act_science.py``):

1. the synthetic world into a store (``world.py``): synth_arm_a, synth_arm_b (robots), synth_human (video
   without actions) and synth_arm_c, the small robot set (never in the LAM's or the pretraining's data);
2. one mixture of the first three: the LAM's training clips and the ACT's pretraining data;
3. three LAMs (``labels.py``: trained on the mixture, untrained, "none" = constant latents), each labelling
   every dataset through the labelling stage;
4. per condition (``CONDITIONS``: a label set, pretrained or not) the ACT pretrained on the mixture, then
   finetuned on synth_arm_c's train split (``finetune_val_ratio`` of its episodes held out), and its
   held-out action L1 (``policy.py``). Every ACT run of a seed has the same settings and seed.

Rows of the table (``report.py``): the condition grid {no pretraining, pretrained} x {no labels, untrained
LAM, trained LAM}, plus predict-the-mean (``zero_l1``). Claims: pretraining on trained-LAM labels lowers
the held-out L1 vs no pretraining (the best of the three no-pretraining rows), vs pretraining on
untrained-LAM labels, vs pretraining without labels.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from experiments.hardware import hardware
from villax_models.act.train_config import ActTrainConfig
from villax_models.lam.train import TrainConfig

from .labels import LABEL_SETS, label, lam_checkpoints
from .policy import run_condition
from .world import MIXTURE, build_world_mixture, write_world

PRETRAIN_DATASETS = ("synth_arm_a", "synth_arm_b", "synth_human")
# row name: (labels: a key of labels.LABEL_SETS, pretrained)
CONDITIONS: dict[str, tuple[str, bool]] = {
    "scratch_none": ("none", False),
    "scratch_untrained": ("untrained", False),
    "scratch_trained": ("trained", False),
    "pretrain_none": ("none", True),
    "pretrain_untrained": ("untrained", True),
    "pretrain_trained": ("trained", True),
}


@dataclass
class ActExperimentConfig:
    """Defaults: the full run (tens of minutes per seed on one CPU core; not yet run at this size)."""

    out: str
    seeds: tuple[int, ...] = (0, 1, 2)
    size: int = 32
    episode_frames: int = 25  # recorded frames per episode (one every 0.2 s): arm_c 24 steps ... arm_b 96
    episodes: dict[str, int] = field(
        default_factory=lambda: {"synth_arm_a": 200, "synth_arm_b": 200, "synth_human": 200, "synth_arm_c": 40}
    )
    finetune_dataset: str = "synth_arm_c"
    finetune_val_ratio: float = 0.75  # of synth_arm_c's episodes held out: ~10 left to finetune on
    distractors: bool = False  # whole-frame distractor motion (experiments/lam/distractors.py)
    # Every frame shows the waypoint the motion heads to. Without it the next actions depend on a hidden
    # waypoint and velocity: seed 0 of the first full run (hidden goal) had no condition beat the mean.
    show_goal: bool = True
    clip_frames: int = 4  # the tiny LAM's d_t
    lam_steps: int = 3000
    lam_batch: int = 32
    lam_lr: float = 1e-3
    act_preset: str = "tiny"
    act_overrides: dict[str, Any] = field(default_factory=dict)
    pretrain_steps: int = 1500
    finetune_steps: int = 1000  # 500 (the first full run) left the scratch finetune at the mean's level
    act_batch: int = 16
    act_lr: float = 5e-4
    eval_samples: int = 512
    eval_draws: int = 8  # draws averaged into the point estimate (point_l1)
    sample_steps: int = 10
    threads: int = 1
    # "no pretraining" once (constant latents): the labels of a finetune from scratch are its own auxiliary
    # targets, not pretraining; --conditions adds scratch_untrained / scratch_trained (~5 min each)
    conditions: tuple[str, ...] = ("scratch_none", "pretrain_none", "pretrain_untrained", "pretrain_trained")


# The seconds-scale configuration of the test suite (tests/experiments/test_act_science.py).
SMOKE: dict[str, Any] = dict(
    seeds=(0,),
    episode_frames=13,
    episodes={"synth_arm_a": 3, "synth_arm_b": 3, "synth_human": 3, "synth_arm_c": 6},
    finetune_val_ratio=0.5,
    lam_steps=10,
    lam_batch=8,
    act_overrides={"depth": 1},
    pretrain_steps=4,
    finetune_steps=4,
    act_batch=4,
    eval_samples=8,
    eval_draws=2,
    sample_steps=2,
    conditions=tuple(CONDITIONS),  # every row the script can print
)


def lam_settings(cfg: ActExperimentConfig, seed: int) -> TrainConfig:
    return TrainConfig(
        preset="tiny",
        steps=cfg.lam_steps,
        batch_size=cfg.lam_batch,
        lr=cfg.lam_lr,
        warmup_steps=min(50, cfg.lam_steps // 10),
        schedule="cosine",
        checkpoint_every=max(cfg.lam_steps // 3, 1),
        dead_code_every=50,
        seed=seed,
        threads=cfg.threads,
    )


def act_settings(cfg: ActExperimentConfig, seed: int) -> ActTrainConfig:
    return ActTrainConfig(
        preset=cfg.act_preset,
        overrides=cfg.act_overrides,
        batch_size=cfg.act_batch,
        lr=cfg.act_lr,
        checkpoint_every=max(max(cfg.pretrain_steps, cfg.finetune_steps) // 2, 1),
        seed=seed,
        threads=cfg.threads,
        sample_steps=cfg.sample_steps,
    )


def run_seed(cfg: ActExperimentConfig, seed: int, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Every step of the experiment for one seed, in ``<out>/seed-<seed>/``; returns the world, the LAM and
    label facts and per condition its ``action_l1`` / ``zero_l1``. Reruns reuse what is complete."""
    base = os.path.join(cfg.out, f"seed-{seed}")
    root = os.path.join(base, "store")
    t0 = time.monotonic()
    world = write_world(root, cfg.episodes, seed, cfg.episode_frames, cfg.size, cfg.distractors, cfg.show_goal)
    mixture = build_world_mixture(root, list(PRETRAIN_DATASETS), cfg.size, cfg.clip_frames, seed)
    log(f"seed {seed}: world {world['datasets']}, mixture {mixture['samples']} clips, {time.monotonic() - t0:.0f} s")
    checkpoints, lam = lam_checkpoints(root, MIXTURE, os.path.join(base, "lam"), lam_settings(cfg, seed), log)
    labels = label(root, checkpoints, base, log)
    act = act_settings(cfg, seed)
    rows: dict[str, Any] = {}
    for name in cfg.conditions:
        kind, pretrained = CONDITIONS[name]
        rows[name] = run_condition(
            act,
            root,
            LABEL_SETS[kind],
            os.path.join(base, "act", name),
            mixture=MIXTURE,
            dataset=cfg.finetune_dataset,
            pretrain_steps=cfg.pretrain_steps if pretrained else None,
            finetune_steps=cfg.finetune_steps,
            val_ratio=cfg.finetune_val_ratio,
            eval_samples=cfg.eval_samples,
            eval_draws=cfg.eval_draws,
            log=log,
        )
    return dict(world=world, mixture=mixture, lam=lam, labels=labels, conditions=rows)


def run_experiment(cfg: ActExperimentConfig, log: Callable[[str], None] = print) -> dict[int, dict[str, Any]]:
    """``run_seed`` for every seed; also writes ``<out>/seed-<seed>/result.json``."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = {}
    for seed in cfg.seeds:
        out[seed] = run_seed(cfg, seed, log)
        path = os.path.join(cfg.out, f"seed-{seed}", "result.json")
        with open(path + ".tmp", "w") as f:
            json.dump(dict(config=asdict(cfg), hardware=hardware(), result=out[seed]), f, indent=1, default=str)
        os.replace(path + ".tmp", path)
    return out


def saved_results(
    cfg: ActExperimentConfig,
) -> tuple[ActExperimentConfig, dict[int, dict[str, Any]], dict[int, dict[str, Any] | None]]:
    """The config, results and hardware (None: not saved) of ``cfg.seeds`` from their ``result.json`` (each
    seed may have run in a process of its own). Refuses seeds whose settings differ but for the seed list:
    their rows would not compare."""
    results, machines, first = {}, {}, None
    for seed in cfg.seeds:
        path = os.path.join(cfg.out, f"seed-{seed}", "result.json")
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: seed {seed} has no saved result (run it without --from-results)")
        with open(path) as f:
            doc = json.load(f)
        settings = {k: v for k, v in doc["config"].items() if k not in ("seeds", "out", "threads")}
        if first is not None and settings != first:
            diff = sorted(k for k in set(settings) | set(first) if settings.get(k) != first.get(k))
            raise ValueError(f"{path}: settings differ from seed {cfg.seeds[0]}'s in {diff}")
        first = first or settings
        results[seed], machines[seed] = doc["result"], doc.get("hardware")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in first.items()}
    return ActExperimentConfig(out=cfg.out, seeds=cfg.seeds, threads=cfg.threads, **kw), results, machines
