"""Spatial-temporal (ST) block of the IDM, adapted in the release from Open-Sora's STDiT block.

Quirks of the release that change numbers and are reproduced on purpose:
* the six rows of `scale_shift_table` are the whole modulation (there is no timestep input);
* temporal attention runs on the *un-normalised, un-modulated* residual stream;
* the temporal branch is scaled by the *spatial* gate (there is no temporal gate);
* the temporal PE is added only in layer 0 and only to the temporal attention's input, never to the
  residual stream.
"""

from __future__ import annotations

import torch
from torch import nn

from .attention import SelfAttention
from .layers import Mlp


class STBlock(nn.Module):
    def __init__(self, dim: int, n_heads: int, mlp_ratio: float, qk_norm: bool):
        super().__init__()
        # Rows: shift_a, scale_a, gate_a, shift_m, scale_m, gate_m.
        self.scale_shift_table = nn.Parameter(torch.randn(6, dim) / dim**0.5)
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.attn = SelfAttention(dim, n_heads, qk_norm)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.attn_temp = SelfAttention(dim, n_heads, qk_norm, causal=True)

    def spatial(self, x: torch.Tensor) -> torch.Tensor:
        """The spatial half: full attention among the N tokens of each frame, frame by frame. In layer 0
        a frame's result does not depend on the window it is in, so windows sharing frames can share it."""
        b, t, n, d = x.shape
        shift_a, scale_a, gate_a = self.scale_shift_table[:3].chunk(3, dim=0)
        y = self.norm1(x) * (1 + scale_a) + shift_a
        return x + gate_a * self.attn(y.reshape(b * t, n, d)).view(b, t, n, d)

    def temporal_mlp(self, x: torch.Tensor, temporal_pe: torch.Tensor | None = None, out_from: int = 0) -> torch.Tensor:
        """The rest of the block on the spatial half's output; only frames ``out_from``.. are returned
        (their values are those of the whole block: the MLP is per token, so frames nobody reads skip it)."""
        b, t, n, d = x.shape
        gate_a = self.scale_shift_table[2]
        shift_m, scale_m, gate_m = self.scale_shift_table[3:].chunk(3, dim=0)
        # Temporal: causal attention along time for each spatial position separately.
        y = x.permute(0, 2, 1, 3).reshape(b * n, t, d)  # [B*N, T, D]
        if temporal_pe is not None:
            y = y + temporal_pe[:, :t]
        y = self.attn_temp(y).view(b, n, t, d).permute(0, 2, 1, 3)  # [B, T, N, D]
        x = x + gate_a * y
        if out_from:
            x = x[:, out_from:]
        y = self.norm2(x) * (1 + scale_m) + shift_m
        return x + gate_m * self.mlp(y)

    def forward(self, x: torch.Tensor, temporal_pe: torch.Tensor | None = None, out_from: int = 0) -> torch.Tensor:
        """x [B, T, N, D]; temporal_pe [1, T, D] (layer 0 only) -> [B, T - out_from, N, D]."""
        return self.temporal_mlp(self.spatial(x), temporal_pe, out_from)
