"""ST block, MAP block and decoder block against literal transcriptions of the spec (checklist 4-6).

The references below use explicit softmax attention and loops, written from the spec's wording, so
they check the *order of operations* (gate reuse, no norm before temporal attention, PE only on the
temporal attention input of layer 0, post-norm MAP with pre-projected keys, pre-norm decoder).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from villax_models.lam.decoder import AttnBlock
from villax_models.lam.encoder import MAPBlock
from villax_models.lam.layers import temporal_pe
from villax_models.lam.st import STBlock


def _heads_attn(q, k, v, n_heads, q_norm=None, k_norm=None, causal=False):
    """q [Lq, D], k/v [Lk, D] -> [Lq, D]; plain softmax attention per head."""
    d = q.shape[-1]
    h = d // n_heads
    outs = []
    for i in range(n_heads):
        qi, ki, vi = q[:, i * h : (i + 1) * h], k[:, i * h : (i + 1) * h], v[:, i * h : (i + 1) * h]
        if q_norm is not None:
            qi, ki = q_norm(qi), k_norm(ki)
        scores = qi @ ki.T / math.sqrt(h)
        if causal:
            scores = scores.masked_fill(torch.ones_like(scores, dtype=torch.bool).triu(1), float("-inf"))
        outs.append(scores.softmax(-1) @ vi)
    return torch.cat(outs, dim=-1)


def _self_attn(mod, x, n_heads, causal=False):
    q, k, v = mod.qkv(x).chunk(3, dim=-1)  # rows [0,D) q, [D,2D) k, [2D,3D) v
    return mod.proj(_heads_attn(q, k, v, n_heads, mod.q_norm, mod.k_norm, causal))


def _st_reference(blk: STBlock, x, pe, n_heads):
    """x [T, N, D] for one clip."""
    t, n, d = x.shape
    sh_a, sc_a, g_a, sh_m, sc_m, g_m = blk.scale_shift_table
    ln = lambda y: F.layer_norm(y, (d,), eps=1e-6)  # noqa: E731
    h = torch.stack([x[f] + g_a * _self_attn(blk.attn, ln(x[f]) * (1 + sc_a) + sh_a, n_heads) for f in range(t)])
    temporal = torch.zeros_like(h)
    for pos in range(n):
        seq = h[:, pos] + (pe[0, :t] if pe is not None else 0)  # PE on the attention input only
        temporal[:, pos] = _self_attn(blk.attn_temp, seq, n_heads, causal=True)
    h2 = h + g_a * temporal  # the spatial gate again
    mlp = blk.mlp.fc2(F.gelu(blk.mlp.fc1(ln(h2) * (1 + sc_m) + sh_m), approximate="tanh"))
    return h2 + g_m * mlp


def _randomise(module):
    torch.manual_seed(1)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p) * 0.3)


def test_st_block_matches_spec_transcription():
    dim, heads = 16, 2
    blk = STBlock(dim, heads, mlp_ratio=2.0, qk_norm=True)
    _randomise(blk)
    x = torch.randn(2, 5, 4, dim)  # [B, T, N, D]
    pe = temporal_pe(dim, 8)
    out = blk(x, pe)
    for b in range(2):
        assert torch.allclose(out[b], _st_reference(blk, x[b], pe, heads), atol=1e-5)
    assert torch.allclose(blk(x)[0], _st_reference(blk, x[0], None, heads), atol=1e-5)


def test_st_block_zero_spatial_gate_silences_both_attentions():
    dim = 16
    blk = STBlock(dim, 2, mlp_ratio=2.0, qk_norm=True)
    _randomise(blk)
    with torch.no_grad():
        blk.scale_shift_table[2].zero_()  # gate_a
    x = torch.randn(1, 3, 4, dim)
    out = blk(x, temporal_pe(dim, 3))
    with torch.no_grad():
        blk.attn_temp.proj.weight.mul_(5)  # temporal branch is scaled by gate_a, so no effect
    # PE never enters the residual stream: with the gate closed, PE or not gives the same output.
    assert torch.equal(out, blk(x, temporal_pe(dim, 3))) and torch.equal(out, blk(x, None))


def test_temporal_attention_is_causal():
    blk = STBlock(16, 2, mlp_ratio=2.0, qk_norm=True)
    _randomise(blk)
    x = torch.randn(1, 4, 3, 16)
    y = x.clone()
    y[:, 3] += 1.0
    assert torch.allclose(blk(x)[:, :3], blk(y)[:, :3], atol=1e-6)
    assert not torch.allclose(blk(x)[:, 3], blk(y)[:, 3])


def test_map_block_matches_spec_transcription():
    dim, n, d, heads = 16, 3, 5, 4
    blk = MAPBlock(dim, n, d, heads, mlp_ratio=2.0)
    _randomise(blk)
    x = torch.randn(2, 7, dim)
    out = blk(x)
    assert out.shape == (2, n, d)

    def rms(y, g):
        return y / (y.norm(dim=-1, keepdim=True) * dim**-0.5).clamp(min=1e-8) * g

    for b in range(2):
        kv_in = blk.pre_projection(x[b])
        k, v = blk.attn.kv(kv_in).chunk(2, dim=-1)  # k rows first, then v
        lat = blk.latents
        att = blk.attn.proj(_heads_attn(blk.attn.q(lat), k, v, heads))
        lat = rms(lat + att, blk.attn_norm.g)
        val, gate = blk.mlp[0].project(lat).chunk(2, dim=-1)
        lat = rms(lat + blk.mlp[1](val * F.silu(gate)), blk.mlp_norm.g)
        assert torch.allclose(out[b], blk.final_proj[0](lat), atol=1e-5)


def test_decoder_block_is_prenorm_with_layerscale():
    dim, heads = 16, 2
    blk = AttnBlock(dim, heads, mlp_ratio=2.0, qk_norm=True)
    _randomise(blk)
    x = torch.randn(1, 6, dim)

    def rms(y, g):
        return y / (y.norm(dim=-1, keepdim=True) * dim**-0.5).clamp(min=1e-8) * g

    y = rms(x[0], blk.pre_norm_attn.g)
    k, v = blk.attn.kv(y).chunk(2, dim=-1)
    att = blk.attn.proj(_heads_attn(blk.attn.q(y), k, v, heads, blk.attn.q_layernorm, blk.attn.k_layernorm))
    h = x[0] + blk.layer_scale_attn.gamma * att
    val, gate = blk.mlp[0].project(rms(h, blk.pre_norm_mlp.g)).chunk(2, dim=-1)
    ref = h + blk.layer_scale_mlp.gamma * blk.mlp[2](val * F.silu(gate))
    assert torch.allclose(blk(x)[0], ref, atol=1e-5)
