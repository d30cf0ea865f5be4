"""Run every benchmark (or read their JSON files) and print one table of each ratio against its goal.

    .venv/bin/python benchmarks/run_all.py                          # run them all, then the table (~1 h here)
    .venv/bin/python benchmarks/run_all.py --only label_tiny,quality
    .venv/bin/python benchmarks/run_all.py --no-run                 # the table from the JSON files already there

Each benchmark runs as its own process, one after another (they would disturb each other's timings),
with ``--json <dir>/<name>.json``; the table reads those files (``benchmarks/report.py`` describes
their shape). A goal that needs hardware this machine lacks (a GPU) is listed as pending, with why.
Exit status 1 when a goal is measured and missed, 2 when a benchmark failed or wrote no file.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.report import met

# name -> the benchmark's arguments (before --json)
BENCHMARKS: dict[str, list[str]] = {
    "label_tiny": ["benchmarks/label_throughput.py"],
    "label_small": ["benchmarks/label_throughput.py", "--preset", "small", "--episodes", "4"],
    "quality": ["benchmarks/quality.py"],
    "shards": ["benchmarks/shards.py"],
    "ingest": ["benchmarks/ingest.py"],
    "query": ["benchmarks/query.py", "--sections", "hist,join,reader", "--keep"],
    "idm": ["benchmarks/idm.py"],
}


def run(name: str, out: Path) -> tuple[bool, float]:
    cmd = [sys.executable, *BENCHMARKS[name], "--json", str(out / f"{name}.json")]
    print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=REPO)
    return proc.returncode == 0, time.monotonic() - t0


def rows(name: str, rep: dict) -> list[tuple[str, str, str, str, str]]:
    out = []
    for k, v in rep["ratios"].items():
        goal = rep["goals"].get(k)
        ok = met(rep, k)
        if goal is None:
            status, g = ("pending" if k in rep.get("pending", {}) else ""), ""
        else:
            g = f"{'<=' if k in rep.get('at_most', ()) else '>='} {goal:g}"
            status = "pending" if ok is None else ("met" if ok else "MISSED")
        val = "-" if v is None else f"{v:.3g}"
        out.append((name, k, val, g, status + (f" ({rep['pending'][k]})" if k in rep.get("pending", {}) else "")))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results"), help="folder of the JSON files")
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    ap.add_argument("--no-run", action="store_true", help="only read the JSON files already in --out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.only.split(",") if args.only else list(BENCHMARKS)
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; choose from {sorted(BENCHMARKS)}")
    failed = []
    if not args.no_run:
        for n in names:
            ok, secs = run(n, out)
            print(f"== {n}: {'done' if ok else 'FAILED'} in {secs:.0f}s", flush=True)
            if not ok:
                failed.append(n)
    table, missing = [], []
    for n in names:
        f = out / f"{n}.json"
        if not f.exists():
            missing.append(n)
            continue
        rep = json.loads(f.read_text())
        table += rows(n, rep)
        m = rep.get("machine", {})
        print(f"{n}: {f} ({m.get('cpu')}, {m.get('cores')} cores, load {m.get('load_1min')}, gpu {m.get('gpu')})")
    widths = [max(len(r[i]) for r in table + [("benchmark", "ratio", "value", "goal", "status")]) for i in range(5)]
    line = "  ".join
    print()
    print(line(h.ljust(w) for h, w in zip(("benchmark", "ratio", "value", "goal", "status"), widths)))
    for r in table:
        print(line(c.ljust(w) for c, w in zip(r, widths)))
    for n in sorted(set(failed) | set(missing)):
        print(f"{n}: {'failed' if n in failed else 'no JSON file'}")
    if failed or missing:
        return 2
    return 1 if any(r[4].startswith("MISSED") for r in table) else 0


if __name__ == "__main__":
    sys.exit(main())
