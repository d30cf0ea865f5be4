"""The ACT experiment's table and claims from ``run_experiment``'s results ({seed: run_seed's result}).

The metric is the held-out action L1 on the finetuning dataset's val split, in the units of its own
normalisation (per-dimension mean / std: predicting the mean scores ``zero_l1``), lower is better: of the
policy's point estimate (``point_l1``, the mean of several draws; the claims use it) and of one draw
(``action_l1``; villax_models/act/evaluate.py says why only the first can be held against the mean). A
claim HOLDS when it holds in every seed; the line gives the per-seed numbers. ``learns`` is the check
that comes first: a finetune from scratch beats predicting the mean, or no row says anything.
"""

from __future__ import annotations

from typing import Any

ROW_NAMES = {
    "scratch_none": "no pretraining, no labels (constant latents)",
    "scratch_untrained": "no pretraining, untrained-LAM labels",
    "scratch_trained": "no pretraining, trained-LAM labels",
    "pretrain_none": "pretrained, no labels (constant latents)",
    "pretrain_untrained": "pretrained on untrained-LAM labels",
    "pretrain_trained": "pretrained on trained-LAM labels",
}
SCRATCH = ("scratch_none", "scratch_untrained", "scratch_trained")


METRIC = "point_l1"
METRIC_NAMES = {"point_l1": "held-out action L1 (point estimate)", "action_l1": "held-out action L1 (one draw)"}


def _l1(results: dict[int, dict[str, Any]], row: str, metric: str = METRIC) -> dict[int, float]:
    return {s: r["conditions"][row][metric] for s, r in results.items() if row in r["conditions"]}


def format_table(results: dict[int, dict[str, Any]], metric: str = METRIC) -> str:
    """Markdown: a row per condition (and predict-the-mean), a column per seed and the mean."""
    seeds = list(results)
    head = f"| {METRIC_NAMES[metric]}, finetuned on the small robot set | " + " | ".join(f"seed {s}" for s in seeds)
    lines = [head + " | mean |", "|---" * (len(seeds) + 2) + "|"]
    first = next(iter(next(iter(results.values()))["conditions"]))
    zero = {s: r["conditions"][first]["zero_l1"] for s, r in results.items()}
    rows = [("predict the mean (zero_l1)", zero)]
    rows += [(ROW_NAMES[name], _l1(results, name, metric)) for name in ROW_NAMES if _l1(results, name, metric)]
    for label, vals in rows:
        cells = [f"{vals[s]:.4f}" if s in vals else "-" for s in seeds]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {sum(vals.values()) / len(vals):.4f} |")
    return "\n".join(lines)


def learns(results: dict[int, dict[str, Any]]) -> tuple[str, bool, str] | None:
    """The precondition: the finetune from scratch (no labels) beats predicting the mean, in every seed."""
    ours = _l1(results, "scratch_none")
    if not ours:
        return None
    zero = {s: results[s]["conditions"]["scratch_none"]["zero_l1"] for s in ours}
    wins = [s for s in ours if ours[s] < zero[s]]
    numbers = "; ".join(f"seed {s}: {ours[s]:.4f} vs {zero[s]:.4f}" for s in ours)
    claim = "the finetune learns: no pretraining, no labels beats predicting the mean"
    return claim, len(wins) == len(ours), f"{len(wins)}/{len(ours)} seeds; {numbers}"


def comparisons(results: dict[int, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """(claim, holds in every seed, per-seed numbers) for the claims the rows present allow."""
    ours = _l1(results, "pretrain_trained")
    if not ours:
        return []
    scratch = {s: min(r["conditions"][n][METRIC] for n in SCRATCH if n in r["conditions"]) for s, r in results.items()}
    controls = [
        ("no pretraining (the best of its rows)", scratch if any(_l1(results, n) for n in SCRATCH) else {}),
        ("pretraining on untrained-LAM labels", _l1(results, "pretrain_untrained")),
        ("pretraining without labels (constant latents)", _l1(results, "pretrain_none")),
    ]
    out = []
    for what, ref in controls:
        if not ref:
            continue
        wins = [s for s in ours if ours[s] < ref[s]]
        numbers = "; ".join(f"seed {s}: {ours[s]:.4f} vs {ref[s]:.4f}" for s in ours)
        claim = f"pretraining on trained-LAM labels lowers held-out action L1 vs {what}"
        out.append((claim, len(wins) == len(ours), f"{len(wins)}/{len(ours)} seeds; {numbers}"))
    return out
