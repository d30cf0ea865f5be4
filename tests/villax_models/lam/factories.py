"""Factories for the LAM tests: a tiny model, synthetic uint8 videos and training batches."""

from __future__ import annotations

import torch

from villax_models.lam import LamConfig, LatentActionModel


def make_model(seed: int = 0, **overrides) -> LatentActionModel:
    torch.manual_seed(seed)
    return LatentActionModel(LamConfig.preset("tiny", **overrides)).eval()


def make_video(*shape: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)


def make_batch(cfg: LamConfig, seed: int = 0, hw: int = 36) -> dict[str, torch.Tensor]:
    """Three samples: stride 1 / K_max / 2, partial dims, the last one without proprio (human video)."""
    g = torch.Generator().manual_seed(seed)
    b, s = 3, cfg.proprio_steps
    return {
        "video": torch.randint(0, 256, (b, cfg.d_t, hw, hw, 3), dtype=torch.uint8, generator=g),
        "states": torch.randn(b, s, cfg.proprio_state_dim, generator=g),
        "actions": torch.randn(b, s - 1, cfg.proprio_action_dim, generator=g),
        "state_dim": torch.tensor([3, cfg.proprio_state_dim, 5]),
        "action_dim": torch.tensor([2, cfg.proprio_action_dim - 1, 4]),
        "stride": torch.tensor([1, cfg.max_stride, 2]),
        "has_proprio": torch.tensor([True, True, False]),
        "dataset_index": torch.tensor([0, 3, cfg.num_datasets - 1]),
        "control_hz": torch.tensor([5.0, 10.0, 30.0]),
    }


class ClipList:
    """A ClipSource over clips in memory (villax_models.lam.data.ClipSource): what the library needs of
    a data source, without shards (the pipeline's shard reader is tested in tests/pipeline/lam)."""

    def __init__(self, samples: list[dict]):
        self.samples = list(samples)

    def __len__(self) -> int:
        return len(self.samples)

    def read(self, i: int) -> dict:
        return {k: self.samples[i][k] for k in ("frames", "state", "action", "meta", "key")}
