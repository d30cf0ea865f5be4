"""The LAM science experiment on the synthetic world (experiments/lam/synthetic.py): probe, proprio-FDM
and embodiment-context ablations. Prints the table and whether each of the issue's claims holds.

    .venv/bin/python experiments/lam_science.py --out /tmp/lam_science            # the full run (15-25 min, one core)
    .venv/bin/python experiments/lam_science.py --out /tmp/lam_same --same-look   # arm_b looks like arm_a
    .venv/bin/python experiments/lam_science.py --out /tmp/lam_blue --arm-b-rgb 40,70,210  # camouflaged arm_b
    .venv/bin/python experiments/lam_science.py --out /tmp/lam_dis --distractors   # texture, shake, light
    .venv/bin/python experiments/lam_science.py --out /tmp/lam_smoke --smoke      # seconds-scale version (as the test)
    .venv/bin/python experiments/lam_science.py --out /tmp/x --steps 1000 --variants full,no_proprio --ray

Rows: the controls, the mean-action baseline (per-dataset mean of the probe-train targets), an
untrained (random init) LAM and the raw pixels of the transition (frame t and the difference), probed
the same way; then the trained variants: ``full`` (proprio-FDM + embodiment context),
``no_proprio`` (no proprio-FDM: visual FDM + VQ only), ``no_context`` (proprio-FDM, but every clip
gets the same dataset index and Hz, so c_e carries nothing). Probe L1 is in units of each dataset's
action std (targets normalised per dataset), lower is better. Claims about a trained LAM are made
against the strongest control. The output names the CPU: results are deterministic per CPU type only.

Results (3 seeds x 3 worlds, with the commands and what holds): experiments/lam_science_results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import ray

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.hardware import hardware, hardware_line
from experiments.lam.report import comparisons, format_table
from experiments.lam.science import SMOKE, ExperimentConfig, run_experiment


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="work folder (world shards, one training folder per variant)")
    ap.add_argument("--smoke", action="store_true", help="the seconds-scale configuration of the test suite")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--variants", default=None, help="comma list of full,no_proprio,no_context")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these sizes)")
    ap.add_argument("--same-look", action="store_true", help="synth_arm_b looks like synth_arm_a (context ablation)")
    ap.add_argument("--arm-b-rgb", default=None, help="R,G,B body colour of synth_arm_b (e.g. 230,230,40)")
    ap.add_argument(
        "--distractors", action="store_true", help="whole-frame distractor motion: background texture, shake, light"
    )
    ap.add_argument("--ray", action="store_true", help="train through Ray Train (1 worker) instead of in-process")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    kw = dict(SMOKE) if args.smoke else {}
    kw.update(
        out=args.out,
        seed=args.seed,
        threads=args.threads,
        use_ray=args.ray,
        same_look=args.same_look,
        distractors=args.distractors,
        arm_b_rgb=tuple(int(c) for c in args.arm_b_rgb.split(",")) if args.arm_b_rgb else None,
    )
    if args.steps:
        kw["steps"] = args.steps
    if args.variants:
        kw["variants"] = tuple(args.variants.split(","))
    cfg = ExperimentConfig(**kw)
    if cfg.use_ray:
        ray.init(num_cpus=max(2, os.cpu_count() or 1), include_dashboard=False, log_to_driver=False)
    t0 = time.monotonic()
    results = run_experiment(cfg, log=lambda m: print(m, flush=True))
    print(f"\n{format_table(results)}\n")
    print(
        f"(config {cfg.preset} + {cfg.overrides}, {cfg.steps} steps x batch {cfg.batch_size}, "
        f"total {time.monotonic() - t0:.0f} s)"
    )
    print(hardware_line())
    claims = comparisons(results, distractors=cfg.distractors)
    for claim, holds, numbers in claims:
        print(f"- {'HOLDS' if holds else 'does NOT hold'}: {claim} ({numbers})")
    if args.json:
        doc = dict(
            command=" ".join(["experiments/lam_science.py", *(argv if argv is not None else sys.argv[1:])]),
            hardware=hardware(),
            config={k: v for k, v in vars(cfg).items() if k != "out"},
            results=results,
            claims=[dict(claim=c, holds=h, numbers=n) for c, h, n in claims],
        )
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, args.json)
    return results


if __name__ == "__main__":
    from pipeline.cli.console import filter_native_lines

    filter_native_lines()  # Ray's native core-worker lines off the console, as in every villax command
    main()
