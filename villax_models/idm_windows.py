"""The villa-X release's IDM windowing rule as plain data, with no torch import, so that
planning (the labelling driver, decode tasks) and the model (``villax_models.lam.windows``) share
one definition. The rule itself is documented in ``villax_models.lam.windows``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class IdmWindow:
    start: int  # first frame of the window in the segment
    length: int  # frames in the window (d_t, or T when T <= d_t)
    keep_from: int  # first of the window's length-1 output transitions that is kept
    first_transition: int  # segment index of that first kept transition

    @property
    def stop(self) -> int:
        return self.start + self.length

    @property
    def count(self) -> int:
        """How many transitions this window contributes."""
        return self.length - 1 - self.keep_from

    @property
    def transitions(self) -> range:
        return range(self.first_transition, self.first_transition + self.count)


def idm_window_plan(num_frames: int, d_t: int) -> list[IdmWindow]:
    """Windows the release's `idm` runs on a T-frame segment, in order; empty for T < 2."""
    if num_frames < 2:
        return []
    if num_frames <= d_t:
        return [IdmWindow(0, num_frames, 0, 0)]
    plan = [IdmWindow(0, d_t, 0, 0)]
    plan += [IdmWindow(s, d_t, d_t - 2, s + d_t - 2) for s in range(1, num_frames - d_t + 1)]
    return plan
