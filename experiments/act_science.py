"""The ACT science experiment on the synthetic world: does pretraining the ACT on latent-action labels lower
the held-out action error of a small finetune? Prints the table and whether each claim holds.

    .venv/bin/python experiments/act_science.py --out /tmp/act_science --seeds 0,1,2   # the full run (not yet run)
    .venv/bin/python experiments/act_science.py --out /tmp/act_dis --seeds 0,1,2 --distractors
    .venv/bin/python experiments/act_science.py --out /tmp/act_smoke --smoke           # seconds-scale (as the test)

Per seed: the world written into a store under ``--out`` (synth_arm_a, synth_arm_b, synth_human and the small
robot set synth_arm_c), one mixture of the first three, three LAMs (trained on the mixture, untrained, and
"none": constant latents) each labelling the store through the labelling stage on an embedded Ray, then the
ACT per condition: pretrained on the mixture with that label set or not, finetuned on synth_arm_c's train
split, and evaluated on its held-out episodes (pipeline.act.training.evaluate: held-out action L1). Code in
experiments/act/; results and commands: experiments/act_science_results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from experiments.act.report import comparisons, format_table, learns
from experiments.act.science import SMOKE, ActExperimentConfig, run_experiment, saved_results
from experiments.hardware import hardware, hardware_line
from pipeline.ray_env import ensure_ray


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="work folder (per seed: the store, the LAMs, the ACT runs)")
    ap.add_argument("--smoke", action="store_true", help="the seconds-scale configuration of the test suite")
    ap.add_argument("--seeds", default=None, help="comma list of seeds (default 0,1,2; --smoke: 0)")
    ap.add_argument("--distractors", action="store_true", help="whole-frame distractors: texture, shake, light")
    ap.add_argument("--hidden-goal", action="store_true", help="the first full run's world: waypoints not drawn")
    ap.add_argument("--lam-steps", type=int, default=None)
    ap.add_argument("--pretrain-steps", type=int, default=None)
    ap.add_argument("--finetune-steps", type=int, default=None)
    ap.add_argument("--conditions", default=None, help="comma list of rows (experiments/act/science.py CONDITIONS)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the in-process training loops")
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument(
        "--from-results",
        action="store_true",
        help="run nothing: the table and claims of the seeds' saved <out>/seed-<s>/result.json (seeds run apart)",
    )
    args = ap.parse_args(argv)
    kw = dict(SMOKE) if args.smoke else {}
    kw.update(out=args.out, threads=args.threads, distractors=args.distractors, show_goal=not args.hidden_goal)
    if args.seeds:
        kw["seeds"] = tuple(int(s) for s in args.seeds.split(","))
    for name in ("lam_steps", "pretrain_steps", "finetune_steps"):
        if getattr(args, name):
            kw[name] = getattr(args, name)
    if args.conditions:
        kw["conditions"] = tuple(args.conditions.split(","))
    cfg = ActExperimentConfig(**kw)
    t0 = time.monotonic()
    machines: dict[int, dict | None] = {}
    if args.from_results:
        cfg, results, machines = saved_results(cfg)
    else:
        ensure_ray()
        results = run_experiment(cfg, log=lambda m: print(m, flush=True))
    print(f"\n{format_table(results)}\n\n{format_table(results, 'action_l1')}\n")
    print(
        f"(ACT {cfg.act_preset} + {cfg.act_overrides}: pretrain {cfg.pretrain_steps} / finetune {cfg.finetune_steps} "
        f"steps x batch {cfg.act_batch}; LAM {cfg.lam_steps} steps x {cfg.lam_batch}; finetune set "
        f"{cfg.finetune_dataset}, {1 - cfg.finetune_val_ratio:.0%} of {cfg.episodes[cfg.finetune_dataset]} episodes; "
        f"distractors {cfg.distractors}; goal shown {cfg.show_goal}; point estimate of {cfg.eval_draws} draws; "
        + ("from the seeds' saved results)" if args.from_results else f"total {time.monotonic() - t0:.0f} s)")
    )
    if args.from_results:  # where each seed ran, as it saved it
        for seed, h in machines.items():
            print(f"seed {seed}: " + (hardware_line(h) if h else "hardware not saved with this seed's result"))
    else:
        print(hardware_line())
    claims = comparisons(results)
    first = learns(results)
    if first:  # printed first: where it fails, no claim below says anything about the labels
        claims.insert(0, first)
    for claim, holds, numbers in claims:
        print(f"- {'HOLDS' if holds else 'does NOT hold'}: {claim} ({numbers})")
    if args.json:
        doc = dict(
            command=" ".join(["experiments/act_science.py", *(argv if argv is not None else sys.argv[1:])]),
            hardware={str(k): v for k, v in machines.items()} if args.from_results else hardware(),
            config={k: v for k, v in vars(cfg).items() if k != "out"},
            results={str(s): r for s, r in results.items()},
            claims=[dict(claim=c, holds=h, numbers=n) for c, h, n in claims],
        )
        with open(args.json + ".tmp", "w") as f:
            json.dump(doc, f, indent=1, default=str)
        os.replace(args.json + ".tmp", args.json)
    return results


if __name__ == "__main__":
    from pipeline.cli.console import filter_native_lines

    filter_native_lines()  # Ray's native core-worker lines off the console, as in every villax command
    main()
