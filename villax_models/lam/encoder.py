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

    def forward(self, clips: torch.Tensor, keep_from: int = 0) -> torch.Tensor:
        """clips [B, T, C, H, W] normalised, T <= d_t -> pre-VQ latent actions [B, T-1-keep_from, 1, n*d]
        (transitions keep_from..T-2; the labeller's exact-mode windows keep only their last one).

        Temporal positions are 0..T-1 relative to the clip start (that is why windowing matters).
        """
        t = clips.shape[1]
        if t > self.d_t:
            raise ValueError(f"encoder window has {t} frames but the temporal PE holds d_t={self.d_t}")
        if t < 2:  # one frame has no transition (the release also returns an empty result)
            return clips.new_zeros(clips.shape[0], 0, 1, self.latent_dim)
        return self.from_frame_features(self.frame_features(clips), keep_from)

    def frame_features(self, frames: torch.Tensor) -> torch.Tensor:
        """[B, T, C, H, W] -> [B, T, N, D]: patch embedding, spatial PE and layer 0's spatial attention,
        all per frame (the part of a window's pass that overlapping windows can compute once)."""
        return self.layers[0].spatial(self.embed(frames) + self.pe_spatial)

    def from_frame_features(self, x: torch.Tensor, keep_from: int = 0) -> torch.Tensor:
        """:meth:`frame_features` of one window per row [B, T, N, D] -> [B, T-1-keep_from, 1, n*d].

        Transition j reads frames j and j+1 of the last layer, and the last layer's MLP is per token, so
        only frames keep_from.. go through it; every earlier layer runs on the whole window."""
        b, t = x.shape[:2]
        if not 0 <= keep_from <= t - 2:
            raise ValueError(f"keep_from={keep_from} outside 0..{t - 2} for a window of {t} frames")
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            pe = self.pe_temporal if i == 0 else None
            out_from = keep_from if i == last else 0
            x = layer.temporal_mlp(x, pe, out_from) if i == 0 else layer(x, pe, out_from)
        x = self.norm(x)
        x = (x[:, :-1] + x[:, 1:]) / 2  # [B, T-1-keep_from, N, D]: one token set per transition
        z = self.map_block(x.flatten(0, 1))  # [B*(T-1-keep_from), n, d]
        return z.reshape(b, t - 1 - keep_from, 1, -1)
