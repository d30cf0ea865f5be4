"""Storage benchmark: each stage with its root on a loopback S3 server vs on local disk, same data, one run.

    .venv/bin/python benchmarks/storage.py                       # ~4-8 min on 2 cores
    .venv/bin/python benchmarks/storage.py --episodes 8 --steps 20 --scale 3

What runs: the quickstart's sources (an RLDS dataset written with tensorflow-datasets in two TFRecord
shards, egocentric MP4s with captions; ``--image-size`` frames), then the real stages in this process
on one embedded Ray: ingest (both datasets), quality, mixture shards (the quickstart mixture with
``--shard-samples`` 224 px JPEG samples per shard), labeling (a randomly initialised tiny LAM: labeling
cost does not depend on the weights). Work units are sized as on real data (an RLDS shard of many
episodes, shards of a hundred samples and more): with the demo's units of a few frames each, request
latency is all a stage does, which says nothing about a real run. After a warm-up pass, the same
stages run with the root on local disk and on the S3 server (moto_server on loopback: real HTTP, real
pyarrow S3 client; latency is loopback's, so the ratio is the pipeline's own object-store overhead,
not a WAN's).

Printed per stage: wall seconds local / S3 and their ratio (goal >= 0.7), the CPU seconds the S3
server process spent meanwhile (it runs on the same cores as the pipeline, which a real object store
does not: on a 2-core machine its CPU time comes out of the stage's), and object-store requests
per work unit (from the server's request log; goal: a constant that does not grow with frames or
steps). ``--scale`` repeats the S3 run with every episode ``scale`` times longer (same number of
units): requests per unit must stay put.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import uuid
from collections import Counter

import psutil

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pipeline.fixtures.s3 import LoopbackS3  # noqa: E402  (after the path insert, so it runs from a checkout)

STAGE_ORDER = ("ingest", "quality", "mixture", "label")


def make_sources(out: str, episodes: int, steps: int, ego_seconds: float, size: int) -> tuple[str, str]:
    from pipeline.fixtures.rlds import write_rlds
    from pipeline.fixtures.video import write_egocentric_dataset

    # Two TFRecord shards per split: real RLDS shards hold tens to hundreds of episodes each.
    rlds = write_rlds(
        "demo_rlds",
        os.path.join(out, "rlds"),
        num_episodes=episodes,
        steps_per_episode=steps,
        image_size=size,
        seed=0,
        episodes_per_shard=max(1, episodes // 2),
    )
    ego = os.path.join(out, "ego")
    write_egocentric_dataset(
        ego, "video_manifest", num_videos=4, clips_per_video=2, seed=0, size=(size, size), fps=10.0, seconds=ego_seconds
    )
    return str(rlds), ego


def mixture_spec(path: str, shard_samples: int) -> str:
    """The quickstart mixture with shards and images of a realistic size (the demo's are 16 samples of 64 px)."""
    import yaml

    from pipeline.mixture.spec import resolve_path

    with open(resolve_path("builtin:quickstart")) as f:
        doc = yaml.safe_load(f)
    doc.update(shard_samples=shard_samples, image=dict(size=[224, 224], encoding="jpeg", quality=90))
    with open(path, "w") as f:
        yaml.safe_dump(doc, f)
    return path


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


class InProcessContext:
    """``--in-process``: the stages' units run one after another in this process (labeling keeps its Ray
    Data pipeline), which takes Ray's scheduling and the server's share of the two cores out of the
    ratio and leaves the storage layer's own cost."""

    def __new__(cls, workdir: str):
        from pipeline.engine import InProcess, RunContext

        class Ctx(RunContext):
            def tasks(self, *args, **kwargs):
                return InProcess()

        return Ctx(workdir=workdir, quiet=True)


def run_stages(
    root: str, rlds: str, ego: str, ckpt: str, spec: str, s3: LoopbackS3 | None, in_process: bool = False
) -> dict[str, dict]:
    from pipeline.engine import RunContext
    from pipeline.stages import STAGES

    workdir = tempfile.mkdtemp(prefix="villax-bench-")
    ctx = InProcessContext(workdir) if in_process else RunContext(workdir=workdir, quiet=True)
    configs = {
        "ingest": [dict(dataset="demo_rlds", source=rlds, root=root), dict(dataset="demo_ego", source=ego, root=root)],
        "quality": [dict(root=root, datasets=["demo_rlds", "demo_ego"])],
        "mixture": [dict(spec=spec, root=root)],
        "label": [dict(root=root, checkpoint=ckpt, label_set="bench", mode="exact")],
    }
    out = {}
    server = psutil.Process(s3.proc.pid) if s3 else None
    for stage in STAGE_ORDER:
        before = len(s3.requests()) if s3 else 0
        cpu0 = sum(server.cpu_times()[:2]) if server else 0.0
        t0 = time.perf_counter()
        parts = []  # (wall s, StageResult) per config: the cost model's per-stage rates
        for params in configs[stage]:
            cls = STAGES[stage]
            t1 = time.perf_counter()
            res = cls().run(cls.Config.model_validate(params), ctx)
            parts.append((time.perf_counter() - t1, res))
        wall = time.perf_counter() - t0
        reqs = s3.requests()[before:] if s3 else []
        n = units(root, stage)
        out[stage] = dict(
            wall=wall,
            units=n,
            requests=len(reqs),
            methods=dict(Counter(m for m, _, _ in reqs)),
            per_unit=len(reqs) / n if n else None,
            server_cpu=sum(server.cpu_times()[:2]) - cpu0 if server else 0.0,
            parts=parts,
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--ego-seconds", type=float, default=6.0)
    ap.add_argument("--scale", type=int, default=3, help="episode length factor of the second S3 run")
    ap.add_argument("--image-size", type=int, default=256, help="frame side in pixels (Open X-Embodiment: 224-320)")
    ap.add_argument("--shard-samples", type=int, default=128, help="samples per mixture shard")
    ap.add_argument("--repeats", type=int, default=3, help="alternating local / S3 runs; the fastest of each counts")
    ap.add_argument(
        "--in-process", action="store_true", help="units in this process, not Ray tasks (see InProcessContext)"
    )
    ap.add_argument("--rates-json", help="write per-core rates of the local run for benchmarks/cost_model.py --rates")
    args = ap.parse_args()

    with LoopbackS3(buckets=["villax-bench"]) as s3:
        os.environ.update(s3.env())
        from pipeline.ray_env import ensure_ray

        ensure_ray()
        tmp = tempfile.mkdtemp(prefix="villax-storage-bench-")
        rlds, ego = make_sources(os.path.join(tmp, "s1"), args.episodes, args.steps, args.ego_seconds, args.image_size)
        rlds_x, ego_x = make_sources(
            os.path.join(tmp, "s2"),
            args.episodes,
            args.steps * args.scale,
            args.ego_seconds * args.scale,
            args.image_size,
        )
        ckpt_local = tiny_checkpoint(os.path.join(tmp, "ckpt"))
        spec = mixture_spec(os.path.join(tmp, "quickstart.yaml"), args.shard_samples)
        ckpt_s3 = f"s3://villax-bench/ckpt-{uuid.uuid4().hex[:6]}"
        from pipeline import storage

        for name in os.listdir(ckpt_local):
            storage.upload(os.path.join(ckpt_local, name), storage.join(ckpt_s3, name))

        # A first pass warms what both runs share (Ray workers, imports, the OS page cache of the sources).
        run_stages(os.path.join(tmp, "warmup"), rlds, ego, ckpt_local, spec, None, args.in_process)
        # Local and S3 runs alternate, each into a fresh root; per stage the fastest of each counts (the
        # machine is shared, and other load only ever slows a run down).
        runs = [
            (
                run_stages(os.path.join(tmp, f"root{r}"), rlds, ego, ckpt_local, spec, None, args.in_process),
                run_stages(f"s3://villax-bench/{uuid.uuid4().hex[:8]}", rlds, ego, ckpt_s3, spec, s3, args.in_process),
            )
            for r in range(args.repeats)
        ]
        local = {st: min((lo[st] for lo, _ in runs), key=lambda x: x["wall"]) for st in STAGE_ORDER}
        remote = {st: min((rm[st] for _, rm in runs), key=lambda x: x["wall"]) for st in STAGE_ORDER}
        longer = run_stages(
            f"s3://villax-bench/{uuid.uuid4().hex[:8]}", rlds_x, ego_x, ckpt_s3, spec, s3, args.in_process
        )

    print(
        f"\nstorage benchmark: {args.episodes} RLDS episodes x {args.steps} steps + 8 egocentric clips, "
        f"{args.image_size}x{args.image_size} frames, {args.shard_samples} samples per shard; "
        f"second S3 run with episodes {args.scale}x longer"
    )
    print(
        f"{'stage':8s} {'local s':>8s} {'s3 s':>8s} {'local/s3':>9s} {'server cpu s':>13s} {'units':>6s} "
        f"{'req/unit':>9s} {'req/unit x' + str(args.scale):>12s}  requests by method (s3 run)"
    )
    for stage in STAGE_ORDER:
        lo, s3r, lx = local[stage], remote[stage], longer[stage]
        print(
            f"{stage:8s} {lo['wall']:8.2f} {s3r['wall']:8.2f} {lo['wall'] / s3r['wall']:9.2f} "
            f"{s3r['server_cpu']:13.2f} {s3r['units']:6d} {s3r['per_unit'] or 0:9.1f} {lx['per_unit'] or 0:12.1f}  "
            f"{s3r['methods']}"
        )
    print("goals: local/s3 >= 0.7 per stage; req/unit bounded (the x-scale column close to the first)")
    print("server cpu s: CPU the S3 server itself spent on the stage's requests, on the same cores as the stage")
    if args.rates_json:
        rates = cost_rates(local, remote, in_process=args.in_process)
        with open(args.rates_json, "w") as f:
            json.dump(rates, f, indent=1)
        print(f"per-core rates for benchmarks/cost_model.py --rates {args.rates_json}: {rates}")


def cost_rates(local: dict[str, dict], remote: dict[str, dict], in_process: bool) -> dict[str, float]:
    """Items per second per core of the fastest local run, in the units cost_model.py's flags use.

    In-process, one unit runs at a time (one core, apart from the encoder's and decoder's own threads);
    on Ray the stage's throughput is shared by every core of the machine."""
    cores = 1 if in_process else os.cpu_count() or 1
    (_, rlds), (ego_wall, ego) = local["ingest"]["parts"]
    return dict(
        ingest_fps=rlds.throughput / cores,
        probe_clips_per_s=ego.count_out / ego_wall / cores,  # each egocentric clip is one episode
        quality_fps=local["quality"]["parts"][0][1].throughput / cores,
        shard_clips_per_s=local["mixture"]["parts"][0][1].throughput / cores,
        requests_per_unit=max(r["per_unit"] or 0 for r in remote.values()),
    )


if __name__ == "__main__":
    main()
