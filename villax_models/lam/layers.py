"""Small building blocks of the released LAM: position embeddings, norms, MLPs, patch embedding.

Parameter names (`g`, `gamma`, `project`, `fc1`/`fc2`, `proj`) are the official ones, because the
checkpoint keys are derived from them.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


# ---------------------------------------------------------------------------------------------------
# Fixed sin-cos position embeddings (MAE style). Computed with numpy exactly like the release, because
# numpy's dtype promotion decides the precision: integer positions promote to float64 before sin/cos,
# float32 grid coordinates keep everything in float32.
# ---------------------------------------------------------------------------------------------------
def sincos_1d(dim: int, positions: np.ndarray) -> np.ndarray:
    """[len(positions), dim]: first half sin(p * w_i), second half cos(p * w_i), w_i = 1e4^(-i/(dim/2))."""
    if dim % 2:
        raise ValueError(f"sin-cos embedding needs an even dim, got {dim}")
    omega = np.arange(dim // 2, dtype=np.float32)
    omega /= dim / 2.0  # exponent in float32, as released
    omega = 1.0 / 10000**omega
    out = np.einsum("m,d->md", positions.reshape(-1), omega)  # int64 x float32 -> float64
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def temporal_pe(dim: int, length: int) -> torch.Tensor:
    """[1, length, dim] float32: positions 0..length-1, evaluated in float64 then cast."""
    return torch.from_numpy(sincos_1d(dim, np.arange(length, dtype=np.int64))).float().unsqueeze(0)


def spatial_pe(dim: int, grid: int) -> torch.Tensor:
    """[1, grid*grid, dim] float32, tokens row-major (r*grid + c).

    First dim/2 channels embed the token's column index, the last dim/2 its row index (MAE's
    meshgrid puts w first). Grid coordinates are float32, so all of it is float32.
    """
    if dim % 4:
        raise ValueError(f"2-D sin-cos embedding needs dim divisible by 4, got {dim}")
    coords = np.arange(grid, dtype=np.float32)
    col, row = np.meshgrid(coords, coords)  # col[r, c] = c, row[r, c] = r
    emb = np.concatenate([sincos_1d(dim // 2, col), sincos_1d(dim // 2, row)], axis=1)
    return torch.from_numpy(emb.astype(np.float32)).unsqueeze(0)


def sincos_features(values: torch.Tensor, dim: int, max_period: float = 1000.0) -> torch.Tensor:
    """[B] float -> [B, dim] sin/cos features of a scalar (used for control Hz; not in the release)."""
    half = dim // 2
    freqs = max_period ** (-torch.arange(half, dtype=torch.float32, device=values.device) / half)
    args = values.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


# ---------------------------------------------------------------------------------------------------
# Norms and MLP pieces
# ---------------------------------------------------------------------------------------------------
class RMSNorm(nn.Module):
    """y = x / max(||x||_2 * dim^-1/2, eps) * g. eps clamps the RMS; it is not added under the root."""

    def __init__(self, dim: int, eps: float = 1e-8):
        super().__init__()
        self.scale = dim**-0.5
        self.eps = eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        norm = torch.norm(x, dim=-1, keepdim=True) * self.scale
        return x / norm.clamp(min=self.eps) * self.g


class SwishGLU(nn.Module):
    """Linear(in -> 2*out); first half is the value, second half the gate: value * SiLU(gate)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.project = nn.Linear(in_dim, 2 * out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.project(x).chunk(2, dim=-1)
        return value * F.silu(gate)


class LayerScale(nn.Module):
    """Elementwise learned scale (init 0.1) on a residual branch."""

    def __init__(self, dim: int, init_value: float = 0.1):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """timm-style MLP of the ST block: fc1 -> GELU (tanh approximation) -> fc2."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class PatchEmbed(nn.Module):
    """Conv patchifier (kernel = stride = p) over any leading dims: [..., C, H, W] -> [..., N, D].

    Equivalent to a Linear on each patch flattened in (channel, row, column) order; tokens row-major.
    Rows/columns beyond the last full patch are ignored (the official T < d_t height padding relies on it).
    """

    def __init__(self, patch_size: int, in_channels: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-3]
        y = self.proj(x.reshape(-1, *x.shape[-3:]))  # [M, D, G, G]
        # contiguous() as the release's torch.cat does: the final RMSNorm and MAP projection round
        # differently on the strided view (~3e-6 at width 768), contiguous they are bit-exact.
        y = y.flatten(2).transpose(1, 2).contiguous()  # [M, N, D]
        return y.reshape(*lead, *y.shape[1:])
