"""Fresh-model initialisation as released; only matters when training from scratch.

Linear: Xavier-uniform weight, zero bias. Patch-embed conv: Xavier-uniform on the [D, C*p*p] view
(fan_in C*p*p, fan_out D; not the 4-D fans), bias left at PyTorch's default. Affine LayerNorms 1 / 0.
`scale_shift_table` ~ N(0, 1) / sqrt(D). MAP latents ~ N(0, 0.02^2). LayerScale 0.1. RMSNorm gains 1.
Codebook ~ U(-1/K, 1/K). Position embeddings: the fixed sin-cos tables.
Extensions (not in the release): their Linears as above, dataset embedding ~ N(0, 0.02^2).
"""

from __future__ import annotations

import torch
from torch import nn

from .config import LamConfig
from .encoder import MAPBlock
from .layers import LayerScale, PatchEmbed, RMSNorm
from .st import STBlock
from .vq import VectorQuantizer


@torch.no_grad()
def init_weights(model: nn.Module, cfg: LamConfig) -> None:
    patch_convs = {id(m.proj) for m in model.modules() if isinstance(m, PatchEmbed)}
    for module in model.modules():
        if isinstance(module, nn.Linear):
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Conv2d) and id(module) in patch_convs:
            w = module.weight
            nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        elif isinstance(module, nn.LayerNorm) and module.elementwise_affine:
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
        elif isinstance(module, STBlock):
            dim = module.scale_shift_table.shape[1]
            module.scale_shift_table.copy_(torch.randn_like(module.scale_shift_table) / dim**0.5)
        elif isinstance(module, MAPBlock):
            nn.init.normal_(module.latents, std=0.02)
        elif isinstance(module, LayerScale):
            nn.init.constant_(module.gamma, 0.1)
        elif isinstance(module, RMSNorm):
            nn.init.ones_(module.g)
        elif isinstance(module, nn.Embedding):  # the embodiment context's dataset table
            nn.init.normal_(module.weight, std=0.02)
    # After the loop, so the generic nn.Embedding branch cannot overwrite the codebook.
    for module in model.modules():
        if isinstance(module, VectorQuantizer):
            nn.init.uniform_(module.embedding.weight, -1.0 / module.n_codes, 1.0 / module.n_codes)
        if hasattr(module, "reset_pe"):
            module.reset_pe(cfg)
