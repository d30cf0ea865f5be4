"""The two attention modules of the release, both on torch SDPA with the default h^-1/2 scale.

* `SelfAttention`  - the ST block's attention: one fused biased `qkv` Linear, optional per-head
  LayerNorm on q and k (`q_norm` / `k_norm`), optionally causal (temporal attention).
* `CrossAttention` - the MAP block's and decoder's attention (called "FlashAttention" in the release,
  but it is plain SDPA): a separate `q` Linear and a fused `kv` Linear, optional per-head LayerNorm
  (`q_layernorm` / `k_layernorm`), no mask.

Fused-projection channel order (matters for loading weights): `qkv` rows are (which, head, head_dim),
i.e. [0, D) q, [D, 2D) k, [2D, 3D) v with heads as contiguous blocks; `kv` rows are k then v.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SelfAttention(nn.Module):
    def __init__(self, dim: int, n_heads: int, qk_norm: bool, causal: bool = False):
        super().__init__()
        self.n_heads = n_heads
        self.head_dim = dim // n_heads
        self.causal = causal
        self.qkv = nn.Linear(dim, 3 * dim)
        # LayerNorm over the head dim, affine, torch default eps 1e-5 (unlike the ST block's 1e-6).
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, dim = x.shape  # [B, L, D]
        qkv = self.qkv(x).view(b, length, 3, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [B, H, L, h]
        q, k = self.q_norm(q), self.k_norm(k)
        out = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal)
        return self.proj(out.transpose(1, 2).reshape(b, length, dim))


class CrossAttention(nn.Module):
    def __init__(self, dim: int, n_heads: int, qk_norm: bool):
        super().__init__()
        self.n_heads = n_heads
        self.head_dim = dim // n_heads
        self.kv = nn.Linear(dim, 2 * dim)  # registration order = the official key order
        self.q = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.q_layernorm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_layernorm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()

    def forward(self, q_in: torch.Tensor, kv_in: torch.Tensor) -> torch.Tensor:
        b, lq, dim = q_in.shape  # queries [B, Lq, D]; keys/values [B, Lk, D]
        lk = kv_in.shape[1]
        q = self.q(q_in).view(b, lq, self.n_heads, self.head_dim).transpose(1, 2)  # [B, H, Lq, h]
        kv = self.kv(kv_in).view(b, lk, 2, self.n_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        k, v = kv.unbind(0)  # each [B, H, Lk, h]
        q, k = self.q_layernorm(q), self.k_layernorm(k)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, lq, dim))
