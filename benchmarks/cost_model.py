"""Cost model: what a run of the paper's size costs, from throughputs measured here and prices you give.

    .venv/bin/python benchmarks/cost_model.py                                   # the paper's data, defaults
    .venv/bin/python benchmarks/cost_model.py --human-clip-frames 90 --cpu-hour 0.05 --gpu-hour 2.5
    .venv/bin/python benchmarks/cost_model.py --rates rates.json     # rates measured elsewhere, as JSON
    .venv/bin/python benchmarks/cost_model.py --results benchmarks/results --cpu-nodes 16 --cores-per-node 32 --gpus 8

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

``--results DIR`` takes the per-core rates from the JSON files ``benchmarks/run_all.py`` writes
(``details.per_core`` of each), labelling on CPUs included: the ``small`` LAM's measured frames per
CPU-second of ``villax label``, scaled by FLOPs per labelled frame to the paper's IDM (exact mode,
what the actor computes: benchmarks/idm.py counts them). Wall time per stage is the core-hours over
the cluster's cores (``--cpu-nodes`` x ``--cores-per-node``) or the GPU-hours over ``--gpus``. With
``--results`` it also checks itself: for each labelling run of the benchmark (1x and 10x) it
predicts the wall time from the start-up and the per-frame costs of the parts (model-only and
decode-only, per CPU-second, over the machine's cores) and prints it beside the measured one.

Every number printed is a model: a rate x a size x a price. Where a default is an assumption rather
than a measurement, its flag's help says so.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

PAPER = dict(robot_frames=223.5e6, robot_episodes=1.6e6, human_clips=3.6e6, lam_gpu_hours=4 * 24 * 128)
# GFLOP per labelled frame in exact mode, as the actor computes it (shared frame features, only the kept
# transition's tail): FlopCounterMode over IdmEncoder.frame_features + from_frame_features(keep_from=d_t-2).
GFLOP_PER_LABEL = dict(tiny=0.00459, small=2.080, paper=442.1)
# --results: benchmark file -> (its per_core key, our rate flag)
MEASURED = [
    ("ingest.json", "ingest_robot_frames", "ingest_fps"),
    ("ingest.json", "ingest_probe_clips", "probe_clips_per_s"),
    ("quality.json", "quality_frames", "quality_fps"),
    ("shards.json", "shard_clips", "shard_clips_per_s"),
    ("label_small.json", "label_frames", "label_small_fps"),
]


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
            f"labeling on CPUs ({a.mode} mode)",
            windows * GFLOP_PER_LABEL["paper"] / GFLOP_PER_LABEL["small"] / a.label_small_fps / 3600,
            0,
            f"{windows:.3g} frames / ({a.label_small_fps:g} small-LAM frames/s/core x "
            f"{GFLOP_PER_LABEL['small']:g}/{GFLOP_PER_LABEL['paper']:g} GFLOP)",
        ),
        (
            f"labeling on GPUs ({a.mode} mode)",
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
    ap.add_argument(
        "--label-small-fps",
        type=float,
        default=12.0,
        help="small-LAM frames per CPU-second of villax label (benchmarks/label_throughput.py --preset small)",
    )
    ap.add_argument(
        "--idm-gflop-per-window",
        type=float,
        default=GFLOP_PER_LABEL["paper"],
        help="paper IDM per labelled frame as the actor runs it (benchmarks/idm.py counts a whole window: 472)",
    )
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
    ap.add_argument("--results", help="folder of benchmark JSON files (benchmarks/run_all.py): measured rates")
    ap.add_argument("--cpu-nodes", type=int, default=16, help="CPU nodes of the cluster (wall time)")
    ap.add_argument("--cores-per-node", type=int, default=32)
    ap.add_argument("--gpus", type=int, default=8, help="GPUs of the cluster (wall time of GPU stages)")
    a = ap.parse_args()
    if a.rates:
        with open(a.rates) as f:
            for k, v in json.load(f).items():
                setattr(a, k, float(v))
    if a.results:
        for k, v in measured_rates(Path(a.results)).items():
            setattr(a, k, v)
    rows = model(a)
    cores = a.cpu_nodes * a.cores_per_node
    print(f"cluster: {a.cpu_nodes} x {a.cores_per_node} cores, {a.gpus} GPUs; wall = machine-hours / its share")
    print(f"{'stage':34s} {'CPU core-h':>11s} {'GPU-h':>9s} {'wall h':>8s} {'USD':>10s}  how")
    total, label_usd = 0.0, {}
    for what, cpu_h, gpu_h, how in rows:
        usd = cpu_h * a.cpu_hour + gpu_h * a.gpu_hour
        if what.startswith("labeling on"):
            label_usd[what.split()[2]] = usd  # the two ways to label: one of them is paid
        else:
            total += usd
        wall = cpu_h / cores + gpu_h / a.gpus
        print(f"{what:34s} {cpu_h:11,.0f} {gpu_h:9,.0f} {wall:8,.1f} {usd:10,.0f}  {how}")
    n, stored = requests(a)
    req_usd, store_usd = n / 1000 * a.per_1000_requests, stored / 1e9 * a.gb_month
    print(
        f"{'object-store requests':34s} {n:11,.3g} {'':9s} {req_usd:10,.0f}  all stages, "
        f"{a.requests_per_unit:g} per unit"
    )
    print(f"{'stored episode videos, per month':34s} {stored / 1e12:10,.1f}T {'':9s} {store_usd:10,.0f}")
    for way, usd in label_usd.items():
        print(f"{'total, labeling on ' + way:34s} {'':11s} {'':9s} {'':8s} {total + usd + req_usd + store_usd:10,.0f}")
    if a.results:
        check(Path(a.results))


def measured_rates(folder: Path) -> dict[str, float]:
    """Our rate flags from the benchmarks' ``details.per_core`` (frames or clips per CPU-second)."""
    out: dict[str, float] = {}
    for name, key, flag in MEASURED:
        f = folder / name
        if f.exists():
            v = json.loads(f.read_text()).get("details", {}).get("per_core", {}).get(key)
            if v:
                out[flag] = float(v)
                print(f"measured: {flag} = {float(v):.4g}  ({f}: per_core.{key})")
    return out


def check(folder: Path) -> None:
    """Predicted vs measured wall time of the labelling benchmark's 1x and 10x runs."""
    for f in sorted(folder.glob("label_*.json")):
        d = json.loads(f.read_text())["details"]
        pc, cores = d["per_core"], d["cores"]
        sec_per_frame = 1 / pc["label_model_frames"] + 1 / pc["label_decode_frames"]
        for k, rows in (("x1", d["rows_1x"]), ("x10", d["rows_10x"])):
            pred = d["startup_s"] + rows * sec_per_frame / cores
            got = d["wall_s"][k]
            print(
                f"check {f.name} {k}: predicted {pred:7.1f}s (start-up {d['startup_s']:.1f}s + {rows} frames x "
                f"{sec_per_frame * 1e3:.2f} CPU-ms / {cores} cores), measured {got:7.1f}s, ratio {got / pred:.2f}"
            )


if __name__ == "__main__":
    main()
