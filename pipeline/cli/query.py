"""``villax query --root ROOT "SQL"``: one SQL statement over the root's views (pipeline.query.views).

    villax query --root /data/store "SELECT dataset_id, count(*) AS labels FROM labels GROUP BY ALL"
    villax query --root /data/store --format csv "SELECT * FROM label_codes WHERE code = 7" > hits.csv
    villax query --root s3://bucket/store --format json "SELECT * FROM mixtures"

``--format table`` prints at most ``--max-rows`` rows (and says how many there were); csv and json
print every row. json is one array of objects (lists and structs as JSON arrays/objects).
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from typing import Annotated, Any, Literal

import typer
from rich.console import Console
from rich.table import Table

from pipeline import storage
from pipeline.errors import VillaxError
from pipeline.query import run_query

Format = Literal["table", "csv", "json"]


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "isoformat"):
        return v.isoformat()
    return v


def _cell(v: Any) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, dict)):
        s = json.dumps(_jsonable(v))
        return s if len(s) <= 60 else s[:57] + "..."
    return str(v)


def write_result(table, fmt: str, out=None, max_rows: int = 100) -> None:
    """Print an Arrow table as a rich table, CSV or a JSON array."""
    out = out or sys.stdout
    rows = table.to_pylist()
    if fmt == "json":
        json.dump([_jsonable(r) for r in rows], out, indent=1, default=str)
        out.write("\n")
    elif fmt == "csv":
        w = csv.writer(out, lineterminator="\n")
        w.writerow(table.column_names)
        for r in rows:
            w.writerow(
                [
                    "" if v is None else (json.dumps(_jsonable(v)) if isinstance(v, (list, dict)) else v)
                    for v in r.values()
                ]
            )
    elif fmt == "table":
        t = Table(show_header=True, header_style="bold")
        for name, typ in zip(table.column_names, table.schema.types):
            numeric = str(typ).startswith(("int", "uint", "float", "double"))
            t.add_column(f"{name}\n{typ}", justify="right" if numeric else "left")
        for r in rows[:max_rows]:
            t.add_row(*[_cell(v) for v in r.values()])
        console = Console(file=out, width=max(Console(file=out).width, 120))
        console.print(t)
        more = f" (showing {max_rows}; use --format csv/json for all)" if len(rows) > max_rows else ""
        console.print(f"{len(rows)} row(s){more}")
    else:
        raise VillaxError(f"--format '{fmt}': choose one of table, csv, json")


def command(
    root: Annotated[str, typer.Option("--root", help="store root (local path or URI, e.g. s3://bucket/store)")],
    sql: Annotated[
        str,
        typer.Argument(
            help="one SQL statement over the views: labels, label_codes, episodes, "
            "steps, quality, segments, mixtures, mixture_shards, mixture_stats, "
            "label_sets, codebook"
        ),
    ],
    format: Annotated[Format, typer.Option("--format", "-f", help="output format")] = "table",
    max_rows: Annotated[int, typer.Option("--max-rows", help="rows printed by --format table")] = 100,
    threads: Annotated[int, typer.Option("--threads", help="DuckDB threads (0: all cores)")] = 0,
) -> None:
    """Run SQL (DuckDB) over the tables under a root; print a table, CSV or JSON.

    Example: villax query --root /data/store "SELECT dataset_id, pos, code, count(*) n FROM label_codes GROUP BY ALL"
    """
    if not storage.is_remote(root) and not os.path.isdir(root):
        raise VillaxError(f"--root {root}: no such folder")
    write_result(run_query(root, sql, threads or None), format, max_rows=max_rows)
