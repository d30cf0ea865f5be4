"""The machine a run's numbers came from: printed beside every table and stored in every results JSON.

Training and probing are deterministic for a given CPU *type* (same seeds, same thread count), not across
types: floating-point kernels differ between CPU models (vector widths, fused multiply-adds, the BLAS
path torch picks). A rerun of lam_science seed 0 on another x86 CPU gave probe 0.576 where the reported
run gave 0.541. Hardware is therefore one more source of variance, like the seed.
"""

from __future__ import annotations

import os
import platform

import torch

DETERMINISM = (
    "deterministic per CPU type only (same seed and threads): another CPU model gives other numbers "
    "(lam_science seed 0: probe 0.576 on another x86 CPU vs 0.541 reported), so treat hardware as variance"
)


def cpu_model() -> str:
    """The CPU's "model name" from /proc/cpuinfo (Linux), else what the platform says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def hardware() -> dict[str, object]:
    return dict(
        cpu=cpu_model(),
        cores=os.cpu_count(),
        torch=torch.__version__,
        torch_threads=torch.get_num_threads(),
        machine=platform.machine(),
    )


def hardware_line(h: dict[str, object] | None = None) -> str:
    """The line printed beside a table: of this process, or ``h`` (a run's saved ``hardware()``)."""
    h = h or hardware()
    return (
        f"hardware: {h['cpu']} ({h['cores']} cores, {h['machine']}), torch {h['torch']} with "
        f"{h['torch_threads']} thread(s); results are {DETERMINISM}"
    )
