"""VQ semantics as released (nearest code, straight-through, beta 0.25), usage statistics, dead-code restarts."""

from __future__ import annotations

import torch

from villax_models.lam.vq import VectorQuantizer, code_statistics


def _vq(codebook: torch.Tensor) -> VectorQuantizer:
    vq = VectorQuantizer(codebook.shape[0], codebook.shape[1])
    with torch.no_grad():
        vq.embedding.weight.copy_(codebook)
    return vq


def test_rows_of_length_d_and_first_index_on_ties():
    # Codes 1 and 2 are identical, so the tie goes to the first (1).
    vq = _vq(torch.tensor([[10.0, 10.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    z = torch.tensor([[[0.9, 0.1, 0.1, 0.8]]])  # one transition, n=2 tokens of d=2
    z_q, _, idx = vq(z)
    assert idx.tolist() == [1, 3]  # flat, (row, token) order
    assert z_q.shape == z.shape


def test_returns_straight_through_z_plus_e_minus_z():
    torch.manual_seed(0)
    vq = _vq(torch.randn(8, 4))
    z = torch.randn(5, 1, 8, requires_grad=True)
    z_q, _, idx = vq(z)
    e = vq.embedding.weight[idx].view(z.shape)
    assert torch.equal(z_q, z.detach() + (e - z.detach()))  # the expression, bit for bit
    assert torch.allclose(z_q, e, atol=1e-6)
    z_q.sum().backward()
    assert torch.equal(z.grad, torch.ones_like(z))  # identity gradient to z


def test_loss_is_beta_commitment_plus_codebook_term():
    torch.manual_seed(0)
    vq = _vq(torch.randn(8, 4))
    z = torch.randn(6, 8, requires_grad=True)
    _, loss, idx = vq(z)
    e = vq.embedding.weight[idx].view(z.shape).detach()
    mse = ((e - z.detach()) ** 2).mean()
    assert torch.allclose(loss, 1.25 * mse)
    loss.backward()
    # d/dz only through the beta term; the codebook gets the unscaled term.
    assert torch.allclose(z.grad, 0.25 * 2 * (z.detach() - e) / z.numel(), atol=1e-7)
    assert vq.embedding.weight.grad.abs().sum() > 0


def test_distance_uses_expanded_form():
    torch.manual_seed(0)
    vq = _vq(torch.randn(16, 3))
    z = torch.randn(50, 3)
    brute = torch.cdist(z, vq.embedding.weight).argmin(1)
    assert torch.equal(vq.codes(z), brute)  # same answer away from float ties


def test_code_statistics_and_dead_code_restart():
    counts, ppl, used = code_statistics(torch.tensor([0, 1, 2, 3, 0, 1, 2, 3]), 8)
    assert counts.tolist() == [2, 2, 2, 2, 0, 0, 0, 0] and used.item() == 4
    assert abs(ppl.item() - 4.0) < 1e-5
    vq = _vq(torch.zeros(8, 2))
    rows = torch.arange(20, dtype=torch.float32).view(10, 2) + 1
    n = vq.restart_dead_codes(rows, counts, generator=torch.Generator().manual_seed(0))
    assert n == 4
    w = vq.embedding.weight
    assert torch.all(w[:4] == 0)  # live codes untouched
    assert all(any(torch.equal(w[i], r) for r in rows) for i in range(4, 8))
