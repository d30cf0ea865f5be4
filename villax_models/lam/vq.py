"""Nearest-neighbour vector quantiser (taming-transformers `VectorQuantizer2`, legacy=False, beta 0.25).

Each of the n latent tokens (rows of length d) is quantised independently against one shared codebook.
The returned vector is the straight-through expression z + sg(e - z): numerically it differs from the
codebook row e by float rounding (<= ~6e-8), which the release keeps and so do we.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn


class VectorQuantizer(nn.Module):
    def __init__(self, n_codes: int, code_dim: int, beta: float = 0.25):
        super().__init__()
        self.n_codes = n_codes
        self.code_dim = code_dim
        self.beta = beta
        self.embedding = nn.Embedding(n_codes, code_dim)
        # Training-time usage statistics for dead-code restarts. Plain attributes, not buffers: they
        # must not enter state_dict (the official loader is strict) nor be broadcast by DDP.
        self.recent_rows = 4096
        self._usage: torch.Tensor | None = None  # [K] counts since the last restart
        self._recent: torch.Tensor | None = None  # [<=recent_rows, d] latest pre-VQ rows

    def codes(self, z: torch.Tensor) -> torch.Tensor:
        """z [..., m*d] -> flat code ids [rows] (first index wins on ties)."""
        flat = z.reshape(-1, self.code_dim)  # [M, d]
        weight = self.embedding.weight  # [K, d]
        # Expanded squared distance ||z||^2 + ||e||^2 - 2 z.e, as released (not torch.cdist).
        dist = flat.pow(2).sum(1, keepdim=True) + weight.pow(2).sum(1) - 2 * torch.einsum("bd,dn->bn", flat, weight.t())
        return torch.argmin(dist, dim=1)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z [..., m*d] float32 -> (z_q same shape, VQ loss scalar, flat indices [rows] int64).

        Runs in float32 even under autocast, like the release's custom_fwd(cast_inputs=float32).
        """
        with torch.autocast(device_type=z.device.type, enabled=False):
            z = z.float()
            indices = self.codes(z)
            e = self.embedding(indices).view(z.shape)
            loss = self.beta * torch.mean((e.detach() - z) ** 2) + torch.mean((e - z.detach()) ** 2)
            z_q = z + (e - z).detach()  # straight-through: forward ~ e, gradient to z is identity
        return z_q, loss, indices

    @torch.no_grad()
    def observe(self, indices: torch.Tensor, z: torch.Tensor) -> None:
        """Accumulate code usage and keep the latest pre-VQ rows (called by `training_losses`)."""
        counts = torch.bincount(indices.detach().flatten(), minlength=self.n_codes).float()
        rows = z.detach().reshape(-1, self.code_dim).float()
        self._usage = counts if self._usage is None else self._usage.to(counts.device) + counts
        recent = rows if self._recent is None else torch.cat([self._recent.to(rows.device), rows])
        self._recent = recent[-self.recent_rows :]

    @torch.no_grad()
    def restart_dead_codes(
        self,
        z_rows: torch.Tensor | None = None,
        usage: torch.Tensor | None = None,
        threshold: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> int:
        """Re-seed codes whose usage <= threshold with random pre-VQ rows; returns how many were reset.

        z_rows: [M, d] (or [..., m*d]) pre-VQ vectors; usage: [K] counts. Either defaults to what
        `observe` accumulated since the last restart (which is then cleared). Under torch.distributed
        the usage is summed over ranks and rank 0's new codebook is broadcast, so replicas stay equal.
        Not in the release (which has no reset/EMA); a standard remedy for codebook collapse.
        """
        internal = usage is None
        usage = self._usage if usage is None else usage
        z_rows = self._recent if z_rows is None else z_rows
        if internal:
            self._usage = None
        weight = self.embedding.weight
        if usage is None or z_rows is None:
            return 0
        usage = usage.to(weight.device, torch.float32).clone()
        distributed = dist.is_available() and dist.is_initialized()
        if distributed:
            dist.all_reduce(usage)
        dead = (usage <= threshold).nonzero().flatten()
        if dead.numel() == 0:
            return 0
        rows = z_rows.detach().reshape(-1, self.code_dim).to(weight)
        if rows.shape[0]:
            pick = torch.randint(
                rows.shape[0],
                (dead.numel(),),
                generator=generator,
                device=generator.device if generator is not None else "cpu",
            )
            weight[dead] = rows[pick.to(rows.device)]
        if distributed:
            dist.broadcast(weight, src=0)
        return int(dead.numel())


def code_statistics(indices: torch.Tensor, n_codes: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat ids -> (counts [K], perplexity exp(H(p)), number of codes used), all without grad."""
    counts = torch.bincount(indices.detach().flatten(), minlength=n_codes).float()
    p = counts / counts.sum().clamp(min=1)
    entropy = -(p * torch.log(p.clamp(min=1e-12))).sum()
    return counts, torch.exp(entropy), (counts > 0).sum()
