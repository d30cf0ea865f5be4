"""The visual FDM: a ViT over the current frame's patches plus one latent-action token.

Predicts the *absolute* next frame in normalised pixel space as patches of p*p*C values in
(row-in-patch, column-in-patch, channel) order; see `preprocess.patchify` / `unpatchify`.
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import CrossAttention
from .config import LamConfig
from .layers import LayerScale, PatchEmbed, RMSNorm, SwishGLU, spatial_pe
from .preprocess import patchify


class AttnBlock(nn.Module):
    """Pre-norm block with LayerScale: x += g_a * Attn(RMS(x), RMS(x)); x += g_m * MLP(RMS(x))."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: float, qk_norm: bool):
        super().__init__()
        hidden = int(mlp_ratio * dim)
        self.pre_norm_attn = RMSNorm(dim)
        self.attn = CrossAttention(dim, n_heads, qk_norm)
        self.layer_scale_attn = LayerScale(dim)
        self.pre_norm_mlp = RMSNorm(dim)
        # Index 1 is a parameter-less Dropout(0) in the release; kept so the key is `mlp.2.*`.
        self.mlp = nn.Sequential(SwishGLU(dim, hidden), nn.Dropout(0.0), nn.Linear(hidden, dim))
        self.layer_scale_mlp = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The release applies the same norm module to q and kv; here they are the same tensor.
        y = self.pre_norm_attn(x)
        x = x + self.layer_scale_attn(self.attn(y, y))
        return x + self.layer_scale_mlp(self.mlp(self.pre_norm_mlp(x)))


class ImageFdm(nn.Module):
    def __init__(self, cfg: LamConfig):
        super().__init__()
        dim = cfg.decoder_embed_dim
        self.pe = nn.Parameter(torch.zeros(1, cfg.embed_tokens, dim), requires_grad=False)
        self.embed = PatchEmbed(cfg.patch_size, 3, dim)  # the release never passes in_channels: always RGB
        self.action_embed = nn.Linear(cfg.latent_dim, dim)
        self.layers = nn.ModuleList(
            AttnBlock(dim, cfg.decoder_n_heads, cfg.mlp_ratio, cfg.use_qk_norm) for _ in range(cfg.decoder_depth)
        )
        self.norm = RMSNorm(dim)
        self.pred_head = nn.Linear(dim, cfg.patch_size**2 * cfg.in_channels)
        self.patch_size = cfg.patch_size

    def reset_pe(self, cfg: LamConfig) -> None:
        with torch.no_grad():
            self.pe.copy_(spatial_pe(cfg.decoder_embed_dim, cfg.grid_size))

    def fdm(self, la: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """la [B, 1, n*d], images [B, C, res, res] normalised -> next-frame patches [B, N, p*p*C]."""
        x = self.embed(images) + self.pe  # [B, N, D]
        x = torch.cat([self.action_embed(la), x], dim=1)  # [B, 1+N, D]; no PE on the action token
        for layer in self.layers:
            x = layer(x)
        return self.pred_head(self.norm(x)[:, 1:])

    def forward(self, clips: torch.Tensor, la: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Training helper: clips [B, T, C, res, res], la [B*(T-1), 1, n*d] -> (pred, label) patches.

        Frames 0..T-2 are inputs, frames 1..T-1 (patchified, normalised) are the labels.
        """
        inputs = clips[:, :-1].flatten(0, 1)  # [B*(T-1), C, res, res]
        labels = patchify(clips[:, 1:].flatten(0, 1), self.patch_size)
        return self.fdm(la, inputs), labels
