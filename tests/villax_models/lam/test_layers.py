"""Known-answer tests for the building blocks (PEs, norms, MLPs, patch embedding) against the release's formulas."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from villax_models.lam.layers import PatchEmbed, RMSNorm, SwishGLU, spatial_pe, temporal_pe
from villax_models.lam.preprocess import patchify, unpatchify


def _omega(dim: int) -> np.ndarray:
    """w_i = 1 / 1e4^(i / (dim/2)), the exponent in float32 as the release computes it."""
    return (1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float32) / np.float32(dim / 2))).astype(np.float32)


def test_temporal_pe_is_float64_sincos_cast_to_float32():
    dim, length = 768, 8
    pe = temporal_pe(dim, length)
    assert pe.shape == (1, length, dim) and pe.dtype == torch.float32
    w = _omega(dim)
    ref = np.array(
        [[math.sin(p * float(x)) for x in w] + [math.cos(p * float(x)) for x in w] for p in range(length)]
    ).astype(np.float32)
    assert np.array_equal(pe[0].numpy(), ref)  # bit-exact: float64 evaluation, then cast
    # ...and the test can tell: a float32 evaluation differs in many elements.
    ref32 = np.concatenate(
        [
            np.sin(np.arange(length, dtype=np.float32)[:, None] * w),
            np.cos(np.arange(length, dtype=np.float32)[:, None] * w),
        ],
        axis=1,
    )
    assert (pe[0].numpy() != ref32).sum() > 100
    # Concatenated halves, not interleaved: position 0 is [0...0, 1...1]; pos 1 channel 0 is sin(1).
    assert torch.all(pe[0, 0, : dim // 2] == 0) and torch.all(pe[0, 0, dim // 2 :] == 1)
    assert pe[0, 1, 0].item() == np.float32(math.sin(1.0))
    assert pe[0, 1, dim // 2].item() == np.float32(math.cos(1.0))


def test_spatial_pe_column_first_half_row_second_half():
    dim, grid = 64, 4
    pe = spatial_pe(dim, grid)[0]  # [N, dim], tokens row-major
    assert pe.shape == (grid * grid, dim)
    q = dim // 4  # each half is a 1-D embedding of dim/2: q sines then q cosines
    tok_r0_c1, tok_r1_c0 = pe[0 * grid + 1], pe[1 * grid + 0]
    assert torch.all(tok_r0_c1[:q] != 0) and torch.all(tok_r0_c1[2 * q : 3 * q] == 0)
    assert torch.all(tok_r1_c0[:q] == 0) and torch.all(tok_r1_c0[2 * q : 3 * q] != 0)
    # Values in float32 throughout (grid coordinates are float32).
    w = _omega(dim // 2)
    r, c = 2, 3
    tok = pe[r * grid + c].numpy()
    assert np.array_equal(tok[:q], np.sin(np.float32(c) * w))
    assert np.array_equal(tok[q : 2 * q], np.cos(np.float32(c) * w))
    assert np.array_equal(tok[2 * q : 3 * q], np.sin(np.float32(r) * w))
    assert np.array_equal(tok[3 * q :], np.cos(np.float32(r) * w))


def test_rmsnorm_clamps_the_rms_instead_of_adding_eps():
    norm = RMSNorm(2)
    x = torch.tensor([[3.0, 4.0]])
    assert torch.allclose(norm(x), x / (5.0 / math.sqrt(2)))
    assert torch.equal(norm(torch.zeros(1, 2)), torch.zeros(1, 2))  # no NaN at zero
    tiny = torch.tensor([[3e-12, 4e-12]])  # RMS 3.5e-12 < eps 1e-8 -> divided by eps exactly
    assert torch.allclose(norm(tiny), tiny / 1e-8, rtol=1e-6, atol=0)
    added_under_root = tiny / torch.sqrt(tiny.pow(2).mean(-1, keepdim=True) + 1e-8)
    assert not torch.allclose(norm(tiny), added_under_root)
    norm.g.data = torch.tensor([2.0, -1.0])
    assert torch.allclose(norm(x), x / (5.0 / math.sqrt(2)) * torch.tensor([2.0, -1.0]))


def test_swishglu_first_half_value_second_half_gate():
    glu = SwishGLU(2, 2)
    with torch.no_grad():
        glu.project.weight.copy_(torch.cat([torch.eye(2), 2 * torch.eye(2)]))
        glu.project.bias.zero_()
    x = torch.tensor([[1.5, -0.5]])
    assert torch.allclose(glu(x), x * F.silu(2 * x))


def test_patch_embed_is_linear_over_channel_row_col_patches():
    p, c, dim = 2, 3, 5
    emb = PatchEmbed(p, c, dim)
    img = torch.randn(2, 3, c, 4, 6)  # any leading dims
    out = emb(img)
    assert out.shape == (2, 3, 2 * 3, dim)
    # Patch (row 1, col 2) is token 1*3 + 2; flattened in (channel, row, column) order.
    patch = img[0, 0, :, 2:4, 4:6].reshape(-1)
    ref = emb.proj.weight.reshape(dim, -1) @ patch + emb.proj.bias
    assert torch.allclose(out[0, 0, 5], ref, atol=1e-6)
    # contiguous like the release's torch.cat output: the strided transpose view rounds the final
    # RMSNorm / MAP projection differently (measured ~3e-6 at width 768)
    assert out.is_contiguous()


def test_patchify_order_is_row_col_channel_and_inverts():
    p = 2
    img = torch.arange(1 * 3 * 4 * 4, dtype=torch.float32).view(1, 3, 4, 4)  # value = c*16 + y*4 + x
    patches = patchify(img, p)
    assert patches.shape == (1, 4, p * p * 3)
    # Token 1 = patch (row 0, col 1): pixels (y, x) in {0,1} x {2,3}; entries ordered (y, x, c).
    expected = [c * 16 + y * 4 + x for y in (0, 1) for x in (2, 3) for c in range(3)]
    assert patches[0, 1].tolist() == expected
    assert torch.equal(unpatchify(patches, p, 3), img)
    # The conv embedding's order (c, y, x) is a different permutation of the same pixels.
    conv_order = [c * 16 + y * 4 + x for c in range(3) for y in (0, 1) for x in (2, 3)]
    assert conv_order != expected and sorted(conv_order) == sorted(expected)
