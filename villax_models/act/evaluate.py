"""Held-out action error of a trained ACT: L1 between sampled action chunks and the recorded ones.

    from villax_models.act.evaluate import action_l1
    result = action_l1(model, val_samples, steps=10, limit=256, draws=8)
    # {"action_l1": ..., "point_l1": ..., "zero_l1": ...}

Each sample's chunk is drawn by ``steps`` Euler steps from noise (ActModel.sample, latents sampled jointly),
then compared element by element where ``action_mask`` holds, in the normalised units the data is in
(normalisation.json of the checkpoint says how to undo it). ``zero_l1`` is the L1 of always predicting 0,
the dataset's mean action under mean/std normalisation: a model worth its training is below it.

``action_l1`` scores one draw, as a robot executes one. ``point_l1`` scores the mean of ``draws`` draws per
sample, the policy's point estimate. They differ where the future is uncertain: a policy that has learnt
the spread of the actions exactly scores ~1.4x the mean predictor's L1 with single draws of a Gaussian
(E|X - X'| = 2σ/√π against E|X - μ| = σ√(2/π)), so only ``point_l1`` can be held against ``zero_l1``.
Deterministic for a given ``seed`` (noise of batch k, draw j from seed + k + j * 1000003: draw 0 is the same
whatever ``draws`` is).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from .batches import SampleSource
from .inputs import prepare
from .model import ActModel


@torch.no_grad()
def action_l1(
    model: ActModel,
    samples: SampleSource,
    *,
    steps: int = 10,
    batch_size: int = 16,
    limit: int | None = None,
    seed: int = 0,
    draws: int = 1,
    device: torch.device | str | None = None,
) -> dict[str, Any]:
    """Mean absolute error of sampled action chunks over ``samples`` (``limit``: that many, evenly spaced):
    of one draw (``action_l1``) and of the mean of ``draws`` draws (``point_l1``; the same with one)."""
    if draws < 1:
        raise ValueError(f"action_l1: draws must be >= 1, got {draws}")
    n = len(samples)
    if n == 0:
        raise ValueError("action_l1: no samples to evaluate")
    idx = np.arange(n) if limit is None or limit >= n else np.linspace(0, n - 1, limit).round().astype(int)
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    err = point = zero = count = 0.0
    per_dim = torch.zeros(model.config.action_dim, dtype=torch.float64)
    per_dim_n = torch.zeros_like(per_dim)
    try:
        for k, start in enumerate(range(0, len(idx), batch_size)):
            batch = default_collate([samples[int(i)] for i in idx[start : start + batch_size]])
            inputs = prepare(batch, model.config, device)
            chunks = [
                model.sample(inputs, steps, generator=torch.Generator().manual_seed(seed + k + j * 1000003))[1]
                for j in range(draws)
            ]
            mask = inputs.action_mask.double().cpu()
            truth = inputs.actions.double().cpu()
            diff = (chunks[0].double().cpu() - truth).abs() * mask
            mean = torch.stack(chunks).double().cpu().mean(0)
            point += float(((mean - truth).abs() * mask).sum())
            err += float(diff.sum())
            zero += float((truth.abs() * mask).sum())
            count += float(mask.sum())
            per_dim += diff.sum((0, 1))
            per_dim_n += mask.sum((0, 1))
    finally:
        model.train(was_training)
    if count == 0:
        raise ValueError("action_l1: the samples hold no actions (human video only?)")
    return {
        "action_l1": err / count,
        "point_l1": point / count,
        "draws": draws,
        "zero_l1": zero / count,
        # of one draw, as action_l1; None: the dimension is never set
        "per_dim_l1": [float(e / c) if c else None for e, c in zip(per_dim, per_dim_n)],
        "samples": int(len(idx)),
        "elements": int(count),
        "sample_steps": steps,
    }
