"""The release's IDM windowing rule as data, so long segments can be labelled in batched windows.

For a segment of T frames and window length d_t (the release's `IgorModel.idm`):
* T <= d_t: one pass over all T frames; it yields transitions 0..T-2.
* T >  d_t: windows of d_t frames start at s = 0, 1, ..., T - d_t. Window 0 yields transitions
  0..d_t-2; every later window s yields only its last transition, s + d_t - 2.
So transition j >= d_t - 1 sees frames j-d_t+2 .. j+1, and the temporal PE positions are relative to
each window's start. Labelling chunks independently reproduces the whole-segment result only when the
chunks follow this plan; `idm_window_plan` + `assemble_transitions` make that mechanical:

    plan = idm_window_plan(T, d_t)
    windows = [video[w.start:w.stop] for w in plan]          # batch these across segments freely
    out = model.idm_windows(torch.stack(windows))["tokens"]   # [W, L-1, 1, n*d]
    tokens = assemble_transitions(plan, out)                  # [T-1, 1, n*d] == idm(video) (1e-6)

All windows of one plan have the same length L = min(T, d_t).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..idm_windows import IdmWindow, idm_window_plan

__all__ = ["IdmWindow", "assemble_transitions", "idm_window_plan"]


def assemble_transitions(
    plan: Sequence[IdmWindow], window_outputs: Sequence[torch.Tensor] | torch.Tensor, dim: int = 0
) -> torch.Tensor:
    """Per-window outputs (each with length-1 transitions along `dim`) -> the segment's [T-1, ...].

    `window_outputs[i]` belongs to `plan[i]`; pass a stacked [W, L-1, ...] tensor or a sequence.
    """
    if len(plan) != len(window_outputs):
        raise ValueError(f"plan has {len(plan)} windows but {len(window_outputs)} outputs were given")
    if not plan:
        raise ValueError("an empty plan (T < 2) has no transitions to assemble")
    parts = [out.narrow(dim, w.keep_from, w.count) for w, out in zip(plan, window_outputs)]
    return torch.cat(parts, dim=dim)
