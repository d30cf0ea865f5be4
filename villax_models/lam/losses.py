"""One LAM training step's losses (the release has no training forward; this wires its pieces).

Batch contract (a dict of tensors; any device, moved to the model's):

| key           | dtype   | shape                        | meaning                                     |
|---------------|---------|------------------------------|---------------------------------------------|
| video         | uint8   | [B, T, H, W, 3] (or C-first) | clip of 2 <= T <= d_t frames at stride K    |
| states        | float32 | [B, S, proprio_state_dim]    | native-rate states over the clip, 0-padded  |
| actions       | float32 | [B, S-1, proprio_action_dim] | native-rate actions, 0-padded               |
| state_dim     | int64   | [B]                          | true state dims (the rest is padding)       |
| action_dim    | int64   | [B]                          | true action dims                            |
| stride        | int64   | [B]                          | K, native steps per transition, 1..K_max    |
| has_proprio   | bool    | [B]                          | False for human video: proprio masked out   |
| dataset_index | int64   | [B]                          | registry index -> embodiment embedding      |
| control_hz    | float32 | [B]                          | control Hz -> sinusoidal features + MLP     |

S must be >= (T-1)*K+1 for every sample with proprio; the default is S = (d_t-1)*K_max+1
(`LamConfig.proprio_steps`), so one layout fits every stride.
Only `video` is required when the model has no proprio-FDM or when the batch is video-only.
Transition j of sample b uses q_t = states[b, jK], targets states[b, jK+1 : jK+K+1] and
actions[b, jK : jK+K]. Losses: image MSE in normalised pixel space (the release's `loss`), masked
proprio MSE, the VQ loss (beta 0.25); total = w_img * image + w_proprio * proprio + w_vq * vq, with
w_img = w_proprio = 1 by default because the paper weights the visual and proprio FDMs equally.
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import nn

from .config import LamConfig
from .preprocess import preprocess
from .proprio import masked_proprio_mse, proprio_targets
from .vq import VectorQuantizer, code_statistics

PROPRIO_KEYS = ("states", "actions", "state_dim", "action_dim", "stride", "has_proprio", "dataset_index", "control_hz")


class LossModel(Protocol):
    """What the losses use of the model (``model.LatentActionModel``, which calls them): its parts by
    their official names, and the extensions (None without a proprio-FDM)."""

    config: LamConfig
    training: bool
    encoder: nn.Module
    vq: VectorQuantizer
    decoder: nn.Module
    embodiment: nn.Module | None
    proprio_fdm: nn.Module | None

    @property
    def device(self) -> torch.device: ...

    @property
    def has_proprio_fdm(self) -> bool: ...


def _check_proprio(batch: dict[str, torch.Tensor], b: int, t: int, cfg) -> dict[str, torch.Tensor]:
    missing = [k for k in PROPRIO_KEYS if k not in batch]
    if missing:
        raise ValueError(
            f"training batch: proprio keys {missing} missing (give all of {list(PROPRIO_KEYS)} or only 'video')"
        )
    out = {k: torch.as_tensor(batch[k]) for k in PROPRIO_KEYS}
    for k in PROPRIO_KEYS[2:]:
        if tuple(out[k].shape) != (b,):
            raise ValueError(f"training batch: {k!r} must have shape [{b}], got {tuple(out[k].shape)}")
    for k in ("state_dim", "action_dim", "stride", "dataset_index"):
        out[k] = out[k].long()
    states, actions = out["states"].float(), out["actions"].float()
    if states.ndim != 3 or states.shape[0] != b or states.shape[2] != cfg.proprio_state_dim:
        raise ValueError(
            f"training batch: 'states' must be [B={b}, S, {cfg.proprio_state_dim}], got {tuple(states.shape)}"
        )
    if tuple(actions.shape) != (b, states.shape[1] - 1, cfg.proprio_action_dim):
        raise ValueError(
            f"training batch: 'actions' must be [B={b}, S-1={states.shape[1] - 1}, "
            f"{cfg.proprio_action_dim}], got {tuple(actions.shape)}"
        )
    has = out["has_proprio"].bool()
    stride = out["stride"]
    if has.any():
        k = stride[has]
        if k.min() < 1 or k.max() > cfg.max_stride:
            raise ValueError(f"training batch: 'stride' must lie in [1, max_stride={cfg.max_stride}], got {k.tolist()}")
        if (t - 1) * int(k.max()) + 1 > states.shape[1]:
            raise ValueError(
                f"training batch: 'states' has S={states.shape[1]} steps but stride "
                f"{int(k.max())} over {t} frames needs {(t - 1) * int(k.max()) + 1}"
            )
        for key, cap in (("state_dim", cfg.proprio_state_dim), ("action_dim", cfg.proprio_action_dim)):
            if out[key][has].max() > cap or out[key][has].min() < 0:
                raise ValueError(f"training batch: {key!r} must lie in [0, {cap}], got {out[key].tolist()}")
    out.update(
        states=states,
        actions=actions,
        has_proprio=has,
        control_hz=out["control_hz"].float(),
        stride=stride.clamp(min=1),
    )  # stride of no-proprio samples is irrelevant but must index
    return out


def training_losses(
    model: LossModel, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    """-> scalars loss, image_loss, proprio_loss, proprio_state_loss, proprio_action_loss, vq_loss,
    perplexity, codes_used; and for the trainer `code_counts` [K] and `latents` [M, d] (pre-VQ rows,
    detached; feed them to `restart_dead_codes`)."""
    cfg, dev = model.config, model.device
    if "video" not in batch:
        raise ValueError("training batch: key 'video' (uint8 [B, T, H, W, 3]) is required")
    video = torch.as_tensor(batch["video"]).to(dev)
    if video.ndim != 5:
        raise ValueError(f"training batch: 'video' must be [B, T, H, W, 3], got {tuple(video.shape)}")
    b, t = video.shape[:2]
    if not 2 <= t <= cfg.d_t:
        raise ValueError(f"training batch: 'video' has T={t} frames, need 2 <= T <= d_t={cfg.d_t}")

    augment = model.training and cfg.augment_type == "resize_crop"
    with torch.autocast(device_type=dev.type, enabled=False):  # resize + rounding must stay float32
        clips = preprocess(
            video,
            cfg.resolution,
            augment=augment,
            crop_scale=tuple(cfg.random_crop_scale),
            crop_ratio=tuple(cfg.random_crop_ratio),
            level=cfg.augment_level,
            jitter=cfg.color_jitter if model.training else 0.0,
            hue=cfg.hue_jitter if model.training else 0.0,
            generator=generator,
        )
    z = model.encoder(clips)  # [B, T-1, 1, n*d] pre-VQ
    z_q, vq_loss, indices = model.vq(z)  # straight-through: the FDMs see ~codebook centres
    pred, labels = model.decoder(clips, z_q.flatten(0, 1))
    image_loss = F.mse_loss(pred, labels)

    zero = image_loss.new_zeros(())
    proprio = {"proprio_loss": zero, "proprio_state_loss": zero, "proprio_action_loss": zero}
    if model.has_proprio_fdm and any(k in batch for k in PROPRIO_KEYS):
        pb = {k: v.to(dev) for k, v in _check_proprio(batch, b, t, cfg).items()}
        targets = proprio_targets(pb, t - 1, cfg.max_stride)
        context = model.embodiment(pb["dataset_index"], pb["control_hz"])  # [B, C]
        context = context[:, None].expand(-1, t - 1, -1)  # [B, T-1, C]
        pred_s, pred_a = model.proprio_fdm(targets["q"], z_q[:, :, 0], context)
        proprio = masked_proprio_mse(pred_s, pred_a, targets)

    total = (
        cfg.loss_weight_image * image_loss
        + cfg.loss_weight_proprio * proprio["proprio_loss"]
        + cfg.loss_weight_vq * vq_loss
    )
    counts, perplexity, used = code_statistics(indices, cfg.n_codes)
    if model.training:
        model.vq.observe(indices, z)  # for restart_dead_codes() without arguments
    return {
        "loss": total,
        "image_loss": image_loss,
        **proprio,
        "vq_loss": vq_loss,
        "perplexity": perplexity,
        "codes_used": used,
        "code_counts": counts,
        "latents": z.detach().reshape(-1, cfg.action_latent_dim),
    }
