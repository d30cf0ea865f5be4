"""The ACT's runs for one condition: pretraining on the world's mixture, finetuning on the small robot set,
and the held-out action L1 — through the ACT trainer's own pieces (the ``act_train`` stage's data,
pipeline.act.training.training_data; its loop, in this process, villax_models.act.train.train_local; its
evaluation, pipeline.act.training.evaluate).

Every run of one seed uses the same settings but for what the condition changes: the label set the latents
come from, and whether finetuning starts from a pretrained checkpoint (``init``) or from scratch.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from pipeline.act.training import evaluate, training_data
from villax_models.act.train import read_metrics, train_local
from villax_models.act.train_config import ActTrainConfig


def train(
    settings: ActTrainConfig,
    root: str,
    label_set: str,
    out: str,
    *,
    mixture: str | None = None,
    dataset: str | None = None,
    val_ratio: float = 0.05,
) -> dict[str, Any]:
    """One ACT run (or its resume) into ``out``; returns its final checkpoint, losses and data facts."""
    settings, data, facts = training_data(
        settings, root=root, label_set=label_set, mixture=mixture, dataset=dataset, val_ratio=val_ratio
    )
    t0 = time.monotonic()
    final = train_local(settings, data, out)
    rows = read_metrics(out)
    return dict(
        checkpoint=final,
        train_samples=facts["train_samples"],
        datasets=facts["datasets"],
        steps=len(rows),
        loss_first=rows[0]["loss"],
        loss_last=rows[-1]["loss"],
        wall_s=round(time.monotonic() - t0, 1),
    )


def run_condition(
    base: ActTrainConfig,
    root: str,
    label_set: str,
    out: str,
    *,
    mixture: str,
    dataset: str,
    pretrain_steps: int | None,
    finetune_steps: int,
    val_ratio: float,
    eval_samples: int,
    eval_draws: int = 8,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Pretrain on ``mixture`` (``pretrain_steps`` None: not at all), finetune on ``dataset``'s train split,
    evaluate on its held-out split. Returns the eval's ``point_l1`` (mean of ``eval_draws`` draws) /
    ``action_l1`` (one draw) / ``zero_l1`` and each run's facts."""
    res: dict[str, Any] = {}
    init = None
    if pretrain_steps:
        pre = base.model_copy(update=dict(mode="pretrain", steps=pretrain_steps))
        res["pretrain"] = train(pre, root, label_set, os.path.join(out, "pretrain"), mixture=mixture)
        init = res["pretrain"]["checkpoint"]
    ft = base.model_copy(update=dict(mode="finetune", steps=finetune_steps, init=init))
    res["finetune"] = train(ft, root, label_set, os.path.join(out, "finetune"), dataset=dataset, val_ratio=val_ratio)
    ev = evaluate(
        root,
        dataset,
        label_set,
        res["finetune"]["checkpoint"],
        val_ratio=val_ratio,
        steps=base.sample_steps,
        limit=eval_samples,
        seed=0,
        draws=eval_draws,
    )
    res.update(
        point_l1=ev["point_l1"],
        action_l1=ev["action_l1"],
        zero_l1=ev["zero_l1"],
        per_dim_l1=ev["per_dim_l1"],
        eval_samples=ev["samples"],
    )
    log(
        f"  {os.path.basename(out)}: held-out action L1 {ev['point_l1']:.4f} point, {ev['action_l1']:.4f} one draw "
        f"(predict-the-mean {ev['zero_l1']:.4f}, {ev['samples']} samples; finetune on "
        f"{res['finetune']['train_samples']} samples)"
    )
    return res
