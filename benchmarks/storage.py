"""Storage benchmark: each stage with its root on a loopback S3 server vs on local disk, same data, one run.

    .venv/bin/python benchmarks/storage.py                       # ~4-8 min on 2 cores
    .venv/bin/python benchmarks/storage.py --episodes 8 --steps 20 --scale 3

What runs: the quickstart's sources (an RLDS dataset written with tensorflow-datasets, egocentric MP4s
with captions), then the real stages in this process on one embedded Ray: ingest (both datasets),
quality, mixture shards, labeling (a randomly initialised tiny LAM: labeling cost does not depend on
the weights). After a warm-up pass, the same stages run with the root on local disk and on the S3 server
(moto_server on loopback: real HTTP, real pyarrow S3 client; latency is loopback's, so the ratio is
the pipeline's own object-store overhead, not a WAN's).

Printed per stage: wall seconds local / S3 and their ratio (goal >= 0.7), and object-store requests
per work unit (from the server's request log; goal: a constant that does not grow with frames or
steps). ``--scale`` repeats the S3 run with every episode ``scale`` times longer (same number of
units): requests per unit must stay put.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import uuid
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.fixtures.s3 import LoopbackS3  # noqa: E402  (after the path insert, so it runs from a checkout)

STAGE_ORDER = ("ingest", "quality", "mixture", "label")


def make_sources(out: str, episodes: int, steps: int, ego_seconds: float) -> tuple[str, str]:
    from pipeline.fixtures.rlds import write_rlds
    from pipeline.fixtures.video import write_egocentric_dataset

    rlds = write_rlds("demo_rlds", os.path.join(out, "rlds"), num_episodes=episodes, steps_per_episode=steps, seed=0)
    ego = os.path.join(out, "ego")
    write_egocentric_dataset(
        ego, "video_manifest", num_videos=4, clips_per_video=2, seed=0, size=(64, 64), fps=10.0, seconds=ego_seconds
    )
    return str(rlds), ego


def tiny_checkpoint(path: str) -> str:
    import torch

    from villax_models.lam import LamConfig, LatentActionModel

    torch.manual_seed(0)
    LatentActionModel(LamConfig.preset("tiny", num_datasets=64)).save_pretrained(path)
    return path


def units(root: str, stage: str) -> int:
    from pipeline import storage
    from pipeline.layout import MixtureLayout, StoreLayout

    L = StoreLayout(root)
    if stage == "ingest":
        dirs = [L.ingest_units(d) for d in ("demo_rlds", "demo_ego")]
    elif stage == "quality":
        dirs = [f(d) for d in ("demo_rlds", "demo_ego") for f in (L.quality_units, L.measure_units)]
    elif stage == "mixture":
        m = MixtureLayout(L.mixture_dir("quickstart"))
        dirs = [m.units, m.dataset_units]
    else:
        dirs = [L.label_units("bench")]
    return sum(len(storage.list_files(d, ".json")) for d in dirs)


def run_stages(root: str, rlds: str, ego: str, ckpt: str, s3: LoopbackS3 | None) -> dict[str, dict]:
    from pipeline.engine import RunContext
    from pipeline.stages import STAGES

    ctx = RunContext(workdir=tempfile.mkdtemp(prefix="villax-bench-"), quiet=True)
    configs = {
        "ingest": [dict(dataset="demo_rlds", source=rlds, root=root), dict(dataset="demo_ego", source=ego, root=root)],
        "quality": [dict(root=root, datasets=["demo_rlds", "demo_ego"])],
        "mixture": [dict(spec="builtin:quickstart", root=root)],
        "label": [dict(root=root, checkpoint=ckpt, label_set="bench", mode="exact")],
    }
    out = {}
    for stage in STAGE_ORDER:
        before = len(s3.requests()) if s3 else 0
        t0 = time.perf_counter()
        for params in configs[stage]:
            cls = STAGES[stage]
            cls().run(cls.Config.model_validate(params), ctx)
        wall = time.perf_counter() - t0
        reqs = s3.requests()[before:] if s3 else []
        n = units(root, stage)
        out[stage] = dict(
            wall=wall,
            units=n,
            requests=len(reqs),
            methods=dict(Counter(m for m, _, _ in reqs)),
            per_unit=len(reqs) / n if n else None,
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--ego-seconds", type=float, default=6.0)
    ap.add_argument("--scale", type=int, default=3, help="episode length factor of the second S3 run")
    args = ap.parse_args()

    with LoopbackS3(buckets=["villax-bench"]) as s3:
        os.environ.update(s3.env())
        from pipeline.ray_env import ensure_ray

        ensure_ray()
        tmp = tempfile.mkdtemp(prefix="villax-storage-bench-")
        rlds, ego = make_sources(os.path.join(tmp, "s1"), args.episodes, args.steps, args.ego_seconds)
        rlds_x, ego_x = make_sources(
            os.path.join(tmp, "s2"), args.episodes, args.steps * args.scale, args.ego_seconds * args.scale
        )
        ckpt_local = tiny_checkpoint(os.path.join(tmp, "ckpt"))
        ckpt_s3 = f"s3://villax-bench/ckpt-{uuid.uuid4().hex[:6]}"
        from pipeline import storage

        for name in os.listdir(ckpt_local):
            storage.upload(os.path.join(ckpt_local, name), storage.join(ckpt_s3, name))

        # A first pass warms what both runs share (Ray workers, imports, the OS page cache of the sources).
        run_stages(os.path.join(tmp, "warmup"), rlds, ego, ckpt_local, None)
        local = run_stages(os.path.join(tmp, "root"), rlds, ego, ckpt_local, None)
        remote = run_stages(f"s3://villax-bench/{uuid.uuid4().hex[:8]}", rlds, ego, ckpt_s3, s3)
        longer = run_stages(f"s3://villax-bench/{uuid.uuid4().hex[:8]}", rlds_x, ego_x, ckpt_s3, s3)

    print(
        f"\nstorage benchmark: {args.episodes} RLDS episodes x {args.steps} steps + 8 egocentric clips; "
        f"second S3 run with episodes {args.scale}x longer"
    )
    print(
        f"{'stage':8s} {'local s':>8s} {'s3 s':>8s} {'local/s3':>9s} {'units':>6s} {'req/unit':>9s} "
        f"{'req/unit x' + str(args.scale):>12s}  requests by method (s3 run)"
    )
    for stage in STAGE_ORDER:
        lo, s3r, lx = local[stage], remote[stage], longer[stage]
        print(
            f"{stage:8s} {lo['wall']:8.2f} {s3r['wall']:8.2f} {lo['wall'] / s3r['wall']:9.2f} {s3r['units']:6d} "
            f"{s3r['per_unit'] or 0:9.1f} {lx['per_unit'] or 0:12.1f}  {s3r['methods']}"
        )
    print("goals: local/s3 >= 0.7 per stage; req/unit bounded (the x-scale column close to the first)")


if __name__ == "__main__":
    main()
