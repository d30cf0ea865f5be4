"""Cost model: what a run of the paper's size costs, from throughputs measured here and prices you give.

    .venv/bin/python benchmarks/cost_model.py                                   # the paper's data, defaults
    .venv/bin/python benchmarks/cost_model.py --human-clip-frames 90 --cpu-hour 0.05 --gpu-hour 2.5
    .venv/bin/python benchmarks/cost_model.py --rates rates.json     # rates measured elsewhere, as JSON

Sizes (villa-X, appendix "Data Mixture"): 1.6M robot trajectories with 223.5M frames; 3.6M human
clips (the paper gives no clip length: ``--human-clip-frames``, default 120 = 4 s at 30 fps). LAM
training is the paper's own figure (about 4 days on 128 A100s); it is quoted, not modelled.

Per-stage rates are items per second per CPU core (ingest: robot frames decoded and re-encoded;
human clips are probed and referenced, not decoded; quality: frames measured; mixture: shard clips
written), the defaults being what ``benchmarks/storage.py --in-process --rates-json F`` measured on
this machine's 2-core Xeon (one unit at a time in one process: a per-core rate; docs/cluster.md has
the run). Labeling is FLOP-bound: FLOPs per IDM window from benchmarks/idm.py (paper config),
windows = labelled frames (exact mode: one window per transition; fast mode: one per d_t - 1), at a
GPU utilisation you choose. Object-store requests
come from the requests per unit the storage benchmark counts.

Every number printed is a model: a rate x a size x a price. Where a default is an assumption rather
than a measurement, its flag's help says so.
"""

from __future__ import annotations

import argparse
import json

PAPER = dict(robot_frames=223.5e6, robot_episodes=1.6e6, human_clips=3.6e6, lam_gpu_hours=4 * 24 * 128)


def model(a: argparse.Namespace) -> list[tuple[str, float, float, str]]:
    """Rows (what, CPU core-hours, GPU-hours, how)."""
    human_frames = PAPER["human_clips"] * a.human_clip_frames
    frames = PAPER["robot_frames"] + human_frames
    clips = frames / (a.stride * (a.d_t - 1)) * a.mixture_passes
    windows = frames / a.stride * (1.0 if a.mode == "exact" else 1.0 / (a.d_t - 1))
    gpu_flops = a.gpu_peak_tflops * 1e12 * a.gpu_utilisation
    return [
        (
            "ingest (robot frames re-encoded)",
            PAPER["robot_frames"] / a.ingest_fps / 3600,
            0,
            f"{PAPER['robot_frames']:.3g} frames / {a.ingest_fps:g} frames/s/core",
        ),
        (
            "ingest (human clips referenced)",
            PAPER["human_clips"] / a.probe_clips_per_s / 3600,
            0,
            f"{PAPER['human_clips']:.3g} clips / {a.probe_clips_per_s:g} clips/s/core",
        ),
        (
            "quality (every frame measured)",
            frames / a.quality_fps / 3600,
            0,
            f"{frames:.3g} frames / {a.quality_fps:g} frames/s/core",
        ),
        (
            "mixture shards",
            clips / a.shard_clips_per_s / 3600,
            0,
            f"{clips:.3g} clips / {a.shard_clips_per_s:g} clips/s/core",
        ),
        ("LAM training (paper's figure)", 0, PAPER["lam_gpu_hours"], "4 days x 128 A100, quoted"),
        (
            f"labeling ({a.mode} mode)",
            0,
            windows * a.idm_gflop_per_window * 1e9 / gpu_flops / 3600,
            f"{windows:.3g} windows x {a.idm_gflop_per_window:g} GFLOP / ({a.gpu_peak_tflops:g} TFLOP/s x "
            f"{a.gpu_utilisation:.0%})",
        ),
    ]


def requests(a: argparse.Namespace) -> tuple[float, float]:
    """(object-store requests, bytes stored) of the whole run, roughly."""
    robot_units = PAPER["robot_episodes"] / a.episodes_per_ingest_unit
    human_units = PAPER["human_clips"] / a.clips_per_source_video
    units = (robot_units + human_units) * (1 + 2 + 1)  # ingest, two quality passes, labels (per unit)
    shards = PAPER["robot_frames"] / (a.stride * (a.d_t - 1)) / a.shard_samples
    n = units * a.requests_per_unit + shards * a.requests_per_unit
    stored = PAPER["robot_frames"] * a.bytes_per_encoded_frame
    return n, stored


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", help="JSON of per-stage rates (keys as the flags below), e.g. from storage.py --json")
    ap.add_argument("--human-clip-frames", type=float, default=120, help="ASSUMED mean frames per human clip")
    ap.add_argument("--stride", type=float, default=3, help="mean frame stride K (registry: round(hz / 3))")
    ap.add_argument("--d-t", dest="d_t", type=int, default=8, help="frames per LAM clip (paper: 8)")
    ap.add_argument("--mixture-passes", type=float, default=1, help="shard clips per stride-window of data")
    ap.add_argument("--mode", choices=["exact", "fast"], default="exact")
    ap.add_argument(
        "--ingest-fps",
        type=float,
        default=700,
        help="robot frames/s per core, ingest (storage.py --in-process, 256 px)",
    )
    ap.add_argument(
        "--probe-clips-per-s", type=float, default=50, help="human clips/s per core, ingest (storage.py --in-process)"
    )
    ap.add_argument(
        "--quality-fps", type=float, default=2200, help="frames/s per core, quality (storage.py --in-process)"
    )
    ap.add_argument(
        "--shard-clips-per-s",
        type=float,
        default=79,
        help="clips/s per core, shards (storage.py --in-process, 224 px JPEG)",
    )
    ap.add_argument("--idm-gflop-per-window", type=float, default=464, help="paper IDM, benchmarks/idm.py")
    ap.add_argument("--gpu-peak-tflops", type=float, default=312, help="A100 bf16 dense peak (datasheet)")
    ap.add_argument("--gpu-utilisation", type=float, default=0.4, help="ASSUMED share of peak the IDM reaches")
    ap.add_argument("--episodes-per-ingest-unit", type=float, default=100, help="ASSUMED: RLDS shards hold ~100")
    ap.add_argument("--clips-per-source-video", type=float, default=10, help="ASSUMED")
    ap.add_argument("--shard-samples", type=float, default=1000, help="samples per shard")
    ap.add_argument(
        "--requests-per-unit", type=float, default=56, help="the most of any stage, benchmarks/storage.py (measured)"
    )
    ap.add_argument("--bytes-per-encoded-frame", type=float, default=12e3, help="ASSUMED: 224px H.264 crf 18")
    ap.add_argument("--cpu-hour", type=float, default=0.04, help="ASSUMED price of a CPU core-hour, USD")
    ap.add_argument("--gpu-hour", type=float, default=2.0, help="ASSUMED price of an A100-hour, USD")
    ap.add_argument("--per-1000-requests", type=float, default=0.005, help="ASSUMED (S3 PUT price), USD")
    ap.add_argument("--gb-month", type=float, default=0.023, help="ASSUMED object storage, USD per GB-month")
    a = ap.parse_args()
    if a.rates:
        with open(a.rates) as f:
            for k, v in json.load(f).items():
                setattr(a, k, float(v))
    rows = model(a)
    print(f"{'stage':34s} {'CPU core-h':>11s} {'GPU-h':>9s} {'USD':>10s}  how")
    total = 0.0
    for what, cpu_h, gpu_h, how in rows:
        usd = cpu_h * a.cpu_hour + gpu_h * a.gpu_hour
        total += usd
        print(f"{what:34s} {cpu_h:11,.0f} {gpu_h:9,.0f} {usd:10,.0f}  {how}")
    n, stored = requests(a)
    req_usd, store_usd = n / 1000 * a.per_1000_requests, stored / 1e9 * a.gb_month
    print(
        f"{'object-store requests':34s} {n:11,.3g} {'':9s} {req_usd:10,.0f}  all stages, "
        f"{a.requests_per_unit:g} per unit"
    )
    print(f"{'stored episode videos, per month':34s} {stored / 1e12:10,.1f}T {'':9s} {store_usd:10,.0f}")
    print(f"{'total':34s} {'':11s} {'':9s} {total + req_usd + store_usd:10,.0f}")


if __name__ == "__main__":
    main()
