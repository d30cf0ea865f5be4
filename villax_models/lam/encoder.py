"""The IDM: patch embedding -> ST blocks -> RMSNorm -> mean of adjacent frames -> MAP pooling.

One encoder pass over a clip of T frames yields T-1 latent actions (pre-VQ); the windowing rule for
long videos lives in `windows.py`, the model-level API in `model.py`.
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import CrossAttention
from .config import LamConfig
from .layers import PatchEmbed, RMSNorm, SwishGLU, spatial_pe, temporal_pe
from .st import STBlock


class MAPBlock(nn.Module):
    """Multi-head attention pooling, post-norm: n learned queries attend to pre-projected tokens."""

    def __init__(self, dim: int, n_latents: int, out_dim: int, n_heads: int, mlp_ratio: float):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(n_latents, dim) * 0.02)
        self.pre_projection = nn.Linear(dim, dim)
        self.attn_norm = RMSNorm(dim)
        self.attn = CrossAttention(dim, n_heads, qk_norm=False)
        self.mlp_norm = RMSNorm(dim)
        hidden = int(mlp_ratio * dim)
        self.mlp = nn.Sequential(SwishGLU(dim, hidden), nn.Linear(hidden, dim))
        self.final_proj = nn.Sequential(nn.Linear(dim, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [M, N, D] -> [M, n, d]."""
        latents = self.latents.unsqueeze(0).expand(x.shape[0], -1, -1)  # [M, n, D]
        # Raw latents are the queries (no norm, no qk-norm); keys/values are pre-projected tokens.
        latents = self.attn_norm(latents + self.attn(latents, self.pre_projection(x)))
        latents = self.mlp_norm(latents + self.mlp(latents))
        return self.final_proj(latents)


class IdmEncoder(nn.Module):
    def __init__(self, cfg: LamConfig):
        super().__init__()
        dim = cfg.encoder_embed_dim
        # Fixed sin-cos tables; they are parameters (requires_grad=False) in the release, so they are
        # saved in and loaded from the checkpoint. Values are written by `initialization.py`.
        self.pe_spatial = nn.Parameter(torch.zeros(1, cfg.embed_tokens, dim), requires_grad=False)
        self.pe_temporal = nn.Parameter(torch.zeros(1, cfg.d_t, dim), requires_grad=False)
        self.embed = PatchEmbed(cfg.patch_size, 3, dim)  # the release never passes in_channels: always RGB
        self.layers = nn.ModuleList(
            STBlock(dim, cfg.encoder_n_heads, cfg.mlp_ratio, cfg.st_use_qk_norm) for _ in range(cfg.encoder_depth)
        )
        self.norm = RMSNorm(dim)
        self.map_block = MAPBlock(dim, cfg.num_learned_tokens, cfg.action_latent_dim, cfg.map_heads, cfg.mlp_ratio)
        self.d_t = cfg.d_t
        self.latent_dim = cfg.latent_dim

    def reset_pe(self, cfg: LamConfig) -> None:
        with torch.no_grad():
            self.pe_spatial.copy_(spatial_pe(cfg.encoder_embed_dim, cfg.grid_size))
            self.pe_temporal.copy_(temporal_pe(cfg.encoder_embed_dim, cfg.d_t))

    def forward(self, clips: torch.Tensor) -> torch.Tensor:
        """clips [B, T, C, H, W] normalised, T <= d_t -> pre-VQ latent actions [B, T-1, 1, n*d].

        Temporal positions are 0..T-1 relative to the clip start (that is why windowing matters).
        """
        b, t = clips.shape[:2]
        if t > self.d_t:
            raise ValueError(f"encoder window has {t} frames but the temporal PE holds d_t={self.d_t}")
        if t < 2:  # one frame has no transition (the release also returns an empty result)
            return clips.new_zeros(b, 0, 1, self.latent_dim)
        x = self.embed(clips) + self.pe_spatial  # [B, T, N, D]
        for i, layer in enumerate(self.layers):
            x = layer(x, self.pe_temporal if i == 0 else None)
        x = self.norm(x)
        x = (x[:, :-1] + x[:, 1:]) / 2  # [B, T-1, N, D]: one token set per transition
        z = self.map_block(x.flatten(0, 1))  # [B*(T-1), n, d]
        return z.reshape(b, t - 1, 1, -1)
