"""The paper's proprio-FDM and embodiment context (section 3.1, appendix A). Not in the release.

    (q_{t+1..t+K}, a_{t..t+K-1}) = proprio-FDM(q_t, z_t, c_e),   c_e = f(dataset index, control Hz)

* `EmbodimentContext`: the dataset index selects a learned embedding; the control frequency goes
  through sinusoidal features and an MLP; c_e is their concatenation [B, 2 * context_dim].
* `ProprioFdm`: a 2-layer MLP over concat(q_t, z_t, c_e) with two linear heads that predict K_max
  future states and K_max actions. The state head predicts the change from q_t (residual), which is
  a design choice here (the paper does not say); the loss is on the absolute states either way.
* `proprio_targets` / `masked_proprio_mse`: cut each transition's targets out of the native-rate
  state/action streams by its true stride K and mask padded dims, steps >= K and samples without
  proprio. Masked entries are replaced by zeros *before* any arithmetic, so NaN padding is harmless.
States and actions are expected already normalised (the mixture manifest holds the statistics).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import LamConfig
from .layers import sincos_features


class EmbodimentContext(nn.Module):
    def __init__(self, cfg: LamConfig):
        super().__init__()
        self.num_datasets = cfg.num_datasets
        self.hz_feature_dim = cfg.hz_feature_dim
        self.dataset_embed = nn.Embedding(cfg.num_datasets, cfg.context_dim)
        self.hz_mlp = nn.Sequential(
            nn.Linear(cfg.hz_feature_dim, cfg.context_dim), nn.SiLU(), nn.Linear(cfg.context_dim, cfg.context_dim)
        )
        self.out_dim = 2 * cfg.context_dim

    def forward(self, dataset_index: torch.Tensor, control_hz: torch.Tensor) -> torch.Tensor:
        """dataset_index [B] int64, control_hz [B] float -> c_e [B, 2 * context_dim]."""
        if dataset_index.numel() and (dataset_index.min() < 0 or dataset_index.max() >= self.num_datasets):
            raise ValueError(
                f"dataset_index must lie in [0, {self.num_datasets}) (config num_datasets), "
                f"got values in [{int(dataset_index.min())}, {int(dataset_index.max())}]"
            )
        hz = self.hz_mlp(sincos_features(control_hz, self.hz_feature_dim))
        return torch.cat([self.dataset_embed(dataset_index), hz], dim=-1)


class ProprioFdm(nn.Module):
    def __init__(self, cfg: LamConfig, context_dim: int):
        super().__init__()
        self.k_max, self.ds, self.da = cfg.max_stride, cfg.proprio_state_dim, cfg.proprio_action_dim
        hidden = cfg.proprio_hidden_dim
        self.mlp = nn.Sequential(
            nn.Linear(self.ds + cfg.latent_dim + context_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU()
        )
        self.state_head = nn.Linear(hidden, self.k_max * self.ds)
        self.action_head = nn.Linear(hidden, self.k_max * self.da)

    def forward(self, q: torch.Tensor, z: torch.Tensor, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q [..., Ds], z [..., n*d], context [..., C] -> states [..., K_max, Ds], actions [..., K_max, Da]."""
        h = self.mlp(torch.cat([q, z, context], dim=-1))
        states = q.unsqueeze(-2) + self.state_head(h).unflatten(-1, (self.k_max, self.ds))
        actions = self.action_head(h).unflatten(-1, (self.k_max, self.da))
        return states, actions


def proprio_targets(batch: dict[str, torch.Tensor], n_transitions: int, k_max: int) -> dict[str, torch.Tensor]:
    """Inputs, targets and masks for every (sample b, transition j) at stride K = stride[b].

    q_t = states[b, jK]; state targets states[b, jK+1 : jK+K+1]; action targets actions[b, jK : jK+K].
    Returns q [B, J, Ds], states [B, J, K_max, Ds], actions [B, J, K_max, Da] (masked entries zeroed)
    and boolean masks of the same shapes (`q_mask`, `state_mask`, `action_mask`).
    """
    states, actions, stride = batch["states"], batch["actions"], batch["stride"]
    b, s, ds = states.shape
    da = actions.shape[-1]
    dev = states.device
    j = torch.arange(n_transitions, device=dev)
    i = torch.arange(k_max, device=dev)
    base = j[None] * stride[:, None]  # [B, J]
    step_ok = (i[None] < stride[:, None])[:, None, :]  # [B, 1, K_max]
    sample_ok = batch["has_proprio"].bool()[:, None, None]  # [B, 1, 1]
    s_dim_ok = torch.arange(ds, device=dev)[None] < batch["state_dim"][:, None]  # [B, Ds]
    a_dim_ok = torch.arange(da, device=dev)[None] < batch["action_dim"][:, None]  # [B, Da]

    def take(seq: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:  # seq [B, S', D], idx [B, J, K]
        flat = idx.clamp(0, seq.shape[1] - 1).reshape(b, -1, 1).expand(-1, -1, seq.shape[-1])
        return torch.gather(seq, 1, flat).view(*idx.shape, seq.shape[-1])

    q_mask = (sample_ok & s_dim_ok[:, None, :]).expand(b, n_transitions, ds)  # [B, J, Ds]
    state_mask = (sample_ok & step_ok)[..., None] & s_dim_ok[:, None, None, :]  # [B, J, K, Ds]
    action_mask = (sample_ok & step_ok)[..., None] & a_dim_ok[:, None, None, :]  # [B, J, K, Da]
    q = take(states, base[..., None])[:, :, 0]  # [B, J, Ds]
    tgt_s = take(states, base[..., None] + 1 + i)  # [B, J, K, Ds]
    tgt_a = take(actions, base[..., None] + i)  # [B, J, K, Da]
    zero = states.new_zeros(())
    return {
        "q": torch.where(q_mask, q, zero),
        "q_mask": q_mask,
        "states": torch.where(state_mask, tgt_s, zero),
        "state_mask": state_mask.expand_as(tgt_s),
        "actions": torch.where(action_mask, tgt_a, zero),
        "action_mask": action_mask.expand_as(tgt_a),
    }


def masked_proprio_mse(
    pred_states: torch.Tensor, pred_actions: torch.Tensor, targets: dict[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """MSE over all valid state and action entries (one pool); 0 when nothing is valid."""
    zero = pred_states.new_zeros(())
    err_s = torch.where(targets["state_mask"], (pred_states - targets["states"]) ** 2, zero)
    err_a = torch.where(targets["action_mask"], (pred_actions - targets["actions"]) ** 2, zero)
    n_s, n_a = targets["state_mask"].sum(), targets["action_mask"].sum()
    return {
        "proprio_loss": (err_s.sum() + err_a.sum()) / (n_s + n_a).clamp(min=1),
        "proprio_state_loss": err_s.sum() / n_s.clamp(min=1),
        "proprio_action_loss": err_a.sum() / n_a.clamp(min=1),
    }
