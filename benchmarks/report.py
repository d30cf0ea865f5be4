"""The one JSON shape every benchmark writes with ``--json PATH``, read back by ``benchmarks/run_all.py``.

    {"benchmark": "label_throughput",
     "ratios": {"c_over_d": 1.7, ...},            # measured in this run
     "goals":  {"c_over_d": 1.5, ...},            # the goal of each ratio that has one
     "at_most": ["memory_10x_over_1x"],           # goals that are upper bounds (the rest are lower bounds)
     "machine": {"cpu": ..., "cores": 2, ...},
     "command": "benchmarks/label_throughput.py --preset small ...",
     "details": {...}}                            # anything else the benchmark prints (rates, seconds)

A ratio with no goal is informative only; a goal whose ratio could not be measured here (a GPU goal
on a CPU machine) is written with the ratio ``null`` and a ``pending`` reason.
"""

from __future__ import annotations

import json
import os
import platform
import re
import sys
from pathlib import Path
from typing import Any


def machine() -> dict[str, Any]:
    """What the figures were measured on: CPU model, cores, memory, load, GPU, library versions."""
    cpu = platform.processor() or platform.machine()
    try:
        m = re.search(r"^model name\s*:\s*(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
        cpu = m.group(1).strip() if m else cpu
    except OSError:
        pass
    out: dict[str, Any] = dict(
        cpu=cpu,
        cores=os.cpu_count(),
        load_1min=round(os.getloadavg()[0], 2),
        python=platform.python_version(),
        host=platform.node(),
    )
    try:
        import psutil

        out["memory_gib"] = round(psutil.virtual_memory().total / 2**30, 1)
    except ImportError:
        pass
    try:
        import torch

        out["torch"] = torch.__version__
        out["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        pass
    return out


def write_json(
    path: str | None,
    benchmark: str,
    ratios: dict[str, float | None],
    goals: dict[str, float],
    *,
    at_most: tuple[str, ...] | list[str] = (),
    pending: dict[str, str] | None = None,
    details: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Build the report; write it to ``path`` (temp name, then rename) when given. Returns it."""
    unknown = sorted(set(goals) - set(ratios))
    if unknown:
        raise ValueError(f"{benchmark}: goals without a ratio: {unknown}")
    rep = dict(
        benchmark=benchmark,
        ratios={k: (None if v is None else round(float(v), 4)) for k, v in ratios.items()},
        goals=dict(goals),
        at_most=sorted(at_most),
        pending=dict(pending or {}),
        machine=machine(),
        command=" ".join([os.path.relpath(sys.argv[0])] + sys.argv[1:]),
        details=details or {},
    )
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(rep, indent=1, default=str))
        tmp.replace(p)
    return rep


def met(rep: dict[str, Any], name: str) -> bool | None:
    """Whether ratio ``name`` meets its goal (None: no goal, or not measured here)."""
    goal, value = rep["goals"].get(name), rep["ratios"].get(name)
    if goal is None or value is None:
        return None
    return value <= goal if name in rep.get("at_most", ()) else value >= goal
