"""How the tests run the quickstart DAG through the real CLI (a subprocess with its own Ray, or joining one)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

DAG = str(Path(__file__).parents[1] / "dags" / "quickstart.yaml")
VILLAX = [sys.executable, "-m", "pipeline.cli"]
LAM_STEPS = "24"


def quickstart_env() -> dict:
    """The extra DAG parameters and the environment every test run of the quickstart uses."""
    return dict(params=["--param", f"lam_steps={LAM_STEPS}"], env={**os.environ, "PYTHONUNBUFFERED": "1"})


def run_quickstart(workdir, *extra, timeout=900) -> subprocess.CompletedProcess:
    q = quickstart_env()
    return subprocess.run(
        [*VILLAX, "dag", "run", DAG, "--workdir", str(workdir), *q["params"], *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=q["env"],
    )
