"""The LAM experiment over seeds: one table and one claim tally from the runs' ``--json`` files.

    .venv/bin/python experiments/lam_seeds.py experiments/results/lam_default_seed*.json

Each file is one run of ``lam_science.py --seed S --json ...``. The runs must share every setting but the
seed (the same world, the same training): a table over different worlds would compare nothing. Prints, per
probe column, a row per LAM and control with a column per seed and the mean, then each claim as "HOLDS" when
it held in every seed, with the count, and the CPU models the runs came from.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.lam.report import CONTROL_ROWS

PROBES = [
    ("probe_seen_pre_vq", "probe L1 seen (pre-VQ)"),
    ("probe_seen_post_vq", "probe L1 seen (post-VQ)"),
    ("probe_unseen_pre_vq", "probe L1 unseen C (pre-VQ)"),
]
BASELINE = {"probe_seen_pre_vq": "probe_seen_baseline", "probe_seen_post_vq": "probe_seen_baseline"}
NOT_COMPARED = ("seed", "threads")  # what may differ between the runs of one table


def load_runs(paths: list[str]) -> list[dict]:
    """The runs, ordered by seed; refuses a duplicate seed or runs whose settings differ but for the seed."""
    runs = []
    for path in paths:
        with open(path) as f:
            doc = json.load(f)
        doc["path"] = path
        runs.append(doc)
    runs.sort(key=lambda d: d["config"]["seed"])
    first = {k: v for k, v in runs[0]["config"].items() if k not in NOT_COMPARED}
    for d in runs[1:]:
        other = {k: v for k, v in d["config"].items() if k not in NOT_COMPARED}
        diff = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
        if diff:
            raise ValueError(f"{d['path']}: settings differ from {runs[0]['path']}'s in {diff}")
    seeds = [d["config"]["seed"] for d in runs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"two runs of the same seed among {paths}: seeds {seeds}")
    return runs


def format_tables(runs: list[dict]) -> str:
    seeds = [d["config"]["seed"] for d in runs]
    out = []
    for key, title in PROBES:
        lines = [
            f"| {title} | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |",
            "|---" * (len(seeds) + 2) + "|",
        ]
        base_key = BASELINE.get(key, "probe_unseen_baseline")
        rows = {"mean-action baseline": [d["results"]["full"][base_key] for d in runs]}
        names = [*CONTROL_ROWS, *(n for n in runs[0]["results"] if n not in CONTROL_ROWS)]
        for name in names:
            vals = [d["results"].get(name, {}).get(key) for d in runs]
            if any(v is not None for v in vals):
                rows[CONTROL_ROWS.get(name, name)] = vals
        for label, vals in rows.items():
            cells = [f"{v:.4f}" if v is not None else "-" for v in vals]
            known = [v for v in vals if v is not None]
            mean = f"{sum(known) / len(known):.4f}" if len(known) == len(vals) else "-"
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {mean} |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def claim_tally(runs: list[dict]) -> list[str]:
    """One line per claim: HOLDS when it held in every seed, the count and each seed's numbers."""
    claims: dict[str, list[tuple[int, bool, str]]] = {}
    for d in runs:
        for c in d["claims"]:
            claims.setdefault(c["claim"], []).append((d["config"]["seed"], c["holds"], c["numbers"]))
    lines = []
    for claim, per in claims.items():
        held = sum(h for _, h, _ in per)
        verdict = "HOLDS" if held == len(runs) else "does NOT hold"
        numbers = "; ".join(f"seed {s}: {n}" for s, _, n in per)
        lines.append(f"- {verdict}: {claim} ({held}/{len(runs)} seeds; {numbers})")
    return lines


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", nargs="+", help="lam_science.py --json files of one world, one per seed")
    args = ap.parse_args(argv)
    runs = load_runs(args.json)
    cpus = sorted({d["hardware"]["cpu"] for d in runs})
    text = "\n".join(
        [
            format_tables(runs),
            "",
            *claim_tally(runs),
            f"hardware: {', '.join(cpus)}; commands: " + "; ".join(d["command"] for d in runs),
        ]
    )
    print(text)
    return text


if __name__ == "__main__":
    main()
