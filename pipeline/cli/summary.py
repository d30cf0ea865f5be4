"""The end-of-demo summary: what ran, what it produced, where each output lives."""

from __future__ import annotations

import json
from typing import Any

from rich.console import Console
from rich.table import Table


def print_summary(workdir: str, rows: list[dict[str, Any]], wall_s: float) -> None:
    console = Console()
    t = Table(title=f"villax demo: {len(rows)} nodes in {wall_s:.0f} s (workdir {workdir})")
    for col in ("node", "status", "in", "out", "dropped", "quarantined", "wall s", "output"):
        t.add_column(col, overflow="fold")
    for r in rows:
        d = json.loads(r["details_json"])
        out = (
            d.get("store")
            or d.get("out")
            or (d.get("manifest") if r["stage"] == "label" else None)
            or d.get("checkpoint")
            or d.get("manifest")
            or d.get("rlds")
            or ""
        )
        t.add_row(
            r["node"],
            r["status"],
            str(r["count_in"]),
            str(r["count_out"]),
            str(r["count_dropped"]),
            str(r["count_quarantined"]),
            f"{r['wall_s']:.1f}",
            str(out),
        )
    console.print(t)
    console.print(f"run record: villax dag status --workdir {workdir} --json")
    console.print(
        f'query the labels: villax query --root {workdir}/root "SELECT dataset_id, count(*) FROM labels GROUP BY 1"'
    )
