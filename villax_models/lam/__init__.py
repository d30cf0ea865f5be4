"""villa-X Latent Action Model: official-checkpoint-compatible IDM / VQ / visual FDM + proprio-FDM.

    from villax_models.lam import LatentActionModel, LamConfig

The names below load on first use (PEP 562): the model imports torch, which costs ~1.6 s and ~180 MB
per process (measured on the 2-core CI machine), while the configs (``config.py``, ``train_config.py``)
need only pydantic. Code that only declares settings, such as the ``lam_train`` DAG stage's config
that every pipeline process imports, therefore does not pay for torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .checkpoint import CheckpointError
    from .config import LamConfig
    from .model import LatentActionModel
    from .windows import IdmWindow, assemble_transitions, idm_window_plan

_HOME = {
    "CheckpointError": "checkpoint",
    "LamConfig": "config",
    "LatentActionModel": "model",
    "IdmWindow": "windows",
    "assemble_transitions": "windows",
    "idm_window_plan": "windows",
}

__all__ = ["CheckpointError", "IdmWindow", "LamConfig", "LatentActionModel", "assemble_transitions", "idm_window_plan"]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    globals()[name] = value
    return value
