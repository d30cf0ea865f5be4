"""Labelling throughput: model-only, decode-only, the ``villax label`` pipeline and the README loop, one run.

    .venv/bin/python benchmarks/label_throughput.py                       # tiny LAM, 32 / 320 episodes
    .venv/bin/python benchmarks/label_throughput.py --preset small --episodes 4 --scale 5

Store: ``--episodes`` source MP4s (``--size`` px, 10 Hz robot-like: K = 3, ``--steps`` steps each),
referenced by a dataset ``bench1`` (1x: one episode per file) and ``bench10`` (``--scale``x: every file
``--scale`` times, as distinct episodes). Model: a random-init ``LamConfig.preset(--preset)`` checkpoint
(the numbers depend only on the architecture). Every measurement labels the kept frames of ``bench10``
at phase 0 in exact mode and counts frames = label rows (one per labelled frame t):

(a) model-only: the actor's code (``IdmLabeler.label``) on pre-decoded model-resolution frames, in the
    actor's batches (``chunks_per_batch`` chunks, ``window_batch`` windows per pass), one torch thread
    (two threads are 10x slower on this shared 2-core machine; printed too with --threads2);
(b) decode-only: the decode task's code (``decode.iter_job_rows``: stream, keep every K-th frame, the
    model's resize) over every episode, in this process;
(c) ``villax label`` as a subprocess with its own embedded Ray: rows / process wall time (imports, Ray
    start, model load, actor start included) and the stage's steady-state rate (after its first output);
(d) the README loop: per segment ``read_episode_frames`` (strided indices, full resolution) ->
    ``model.idm`` -> append row dicts; one Parquet file at the end.

Peak memory: the summed PSS of the ``villax label`` process tree (driver, raylet, GCS, workers, actors;
shared memory counted once), sampled every 0.2 s, for ``bench10`` vs ``bench1``; the driver's own peak RSS
is printed too. Goals (2-core CPU): c / (1/(1/a + 1/b)) >= 0.9, c / d >= 2, peak(10x) / peak(1x) <= 1.2.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pyarrow as pa
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as a script from a checkout: the packages' imports follow

from pipeline import schema, storage, video
from pipeline.frames import read_episode_frames
from pipeline.ingest.base import RawEpisode, VideoRef
from pipeline.ingest.writer import EpisodeWriter
from pipeline.labeling.decode import ROW_SCHEMA, iter_job_rows
from pipeline.labeling.infer import IdmLabeler
from pipeline.labeling.plan import decode_jobs, plan_dataset
from pipeline.layout import StoreLayout
from pipeline.quality import kept_segments
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore
from tests.pipeline.labeling.factory import frames, write_segments
from villax_models.lam import LamConfig, LatentActionModel

BENCH = "kind: robot, source_format: video_manifest, control_hz: 10, embodiment: bench, cameras: [image]"
REGISTRY = f"""
datasets:
  - {{dataset_id: bench1, index: 9901, {BENCH}}}
  - {{dataset_id: bench10, index: 9902, {BENCH}}}
"""


def build(work: Path, episodes: int, steps: int, size: tuple[int, int], scale: int, preset: str) -> dict:
    stamp = work / "stamp.json"
    key = dict(episodes=episodes, steps=steps, size=list(size), scale=scale, preset=preset, v=2)
    info = dict(root=str(work / "root"), registry=str(work / "registry.yaml"), ckpt=str(work / f"ckpt-{preset}"))
    if stamp.exists() and json.loads(stamp.read_text()) == key:
        return info
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    Path(info["registry"]).write_text(REGISTRY)
    reg = load_registry([info["registry"]])
    src = work / "src"
    src.mkdir()
    for i in range(episodes):
        video.encode_mp4(frames(i, steps, *size), str(src / f"e{i}.mp4"), fps=10.0)
    store = EpisodeStore(info["root"])
    for ds, copies in (("bench1", 1), ("bench10", scale)):
        w = EpisodeWriter(store, reg.get(ds), f"{ds}-unit")
        segs = []
        for c in range(copies):
            for i in range(episodes):
                eid = w.add(
                    RawEpisode(
                        ds,
                        f"e{i}.mp4#{c}",
                        str(src / f"e{i}.mp4"),
                        timestamps=np.arange(steps) / 10.0,
                        fps=10.0,
                        videos={"image": VideoRef(str(src / f"e{i}.mp4"), 0.0, None)},
                    )
                )
                segs.append(
                    dict(dataset_id=ds, episode_id=eid, segment_index=0, start_step=0, end_step=steps, reason="whole")
                )
        store.commit_unit(ds, f"{ds}-unit", w.episodes, w.steps, [], {"bench": True})
        write_segments(info["root"], ds, segs)
    torch.manual_seed(0)
    LatentActionModel(LamConfig.preset(preset, use_proprio_fdm=False)).save_pretrained(info["ckpt"])
    stamp.write_text(json.dumps(key))
    return info


def jobs_for(info: dict, ds: str, resolution: int, per_unit: int):
    eps = EpisodeStore(info["root"]).episodes(ds).to_pylist()
    segs = kept_segments(info["root"], ds).to_pylist()
    plan = plan_dataset(ds, segs, eps, 3, None, per_unit)
    return plan, decode_jobs(plan, plan.units, {e["episode_id"]: e for e in eps}, None, resolution)


def bench_decode(jobs, d_t: int) -> tuple[float, int, list]:
    t0, c0 = time.perf_counter(), time.process_time()
    rows, n = [], 0
    for j in jobs:
        for r in iter_job_rows(j, "exact", d_t):
            rows.append(r)
            n += r["transitions"]
    return time.perf_counter() - t0, time.process_time() - c0, n, rows


def bench_model(
    ckpt: str, rows: list, chunks_per_batch: int, window_batch: int, threads: int
) -> tuple[float, float, int]:
    lab = IdmLabeler(ckpt, window_batch=window_batch, num_threads=threads)
    tables = [
        pa.Table.from_pylist(rows[i : i + chunks_per_batch], schema=ROW_SCHEMA)
        for i in range(0, len(rows), chunks_per_batch)
    ]
    lab.label(tables[0])  # warm-up (allocator, first-call overheads), not timed
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for t in tables:
        out = lab.label(t)
        n += sum(out["transitions"].to_pylist())
    return time.perf_counter() - t0, time.process_time() - c0, n


def bench_naive(info: dict, ds: str, out: Path) -> tuple[float, float, int]:
    """The loop a user writes from the official README."""
    t0, c0 = time.perf_counter(), time.process_time()
    model = LatentActionModel.from_pretrained(info["ckpt"])
    eps = {e["episode_id"]: e for e in EpisodeStore(info["root"]).episodes(ds).to_pylist()}
    rows = []
    for s in kept_segments(info["root"], ds).to_pylist():
        idx = list(range(s["start_step"], s["end_step"], 3))
        video = read_episode_frames(eps[s["episode_id"]], idx)
        res = model.idm(torch.from_numpy(video), return_dict=True)
        for j, codes in enumerate(res["indices"][0].tolist()):
            rows.append(
                dict(
                    label_set="naive",
                    dataset_id=ds,
                    episode_id=s["episode_id"],
                    segment_index=s["segment_index"],
                    t=idx[j],
                    t_next=idx[j + 1],
                    stride=3,
                    phase=0,
                    codes=codes,
                    checkpoint_hash="-",
                    unit="-",
                )
            )
    schema.write(schema.table_from_rows(rows, "latent_label", str(out)), str(out), "latent_label")
    return time.perf_counter() - t0, time.process_time() - c0, len(rows)


def tree_sample(pid: int, cpu: dict[int, float]) -> tuple[int, int]:
    """(summed PSS of the process tree, RSS of the root) in bytes; records each process's CPU seconds in
    ``cpu`` (last value seen). Processes that vanish are skipped."""
    try:
        root = psutil.Process(pid)
        procs = [root] + root.children(recursive=True)
    except psutil.Error:
        return 0, 0
    total, rss = 0, 0
    for p in procs:
        try:
            mi = p.memory_full_info()
            ct = p.cpu_times()
            cpu[p.pid] = ct.user + ct.system
            total += getattr(mi, "pss", mi.rss)
            if p.pid == pid:
                rss = mi.rss
        except psutil.Error:
            pass
    return total, rss


def run_cli(info: dict, ds: str, label_set: str, extra: list[str]) -> dict:
    storage.delete_tree(StoreLayout(info["root"]).label_set_dir(label_set))
    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "label",
        "--checkpoint",
        info["ckpt"],
        "--root",
        info["root"],
        "--label-set",
        label_set,
        "--datasets",
        ds,
        "--registry",
        info["registry"],
        "--quiet",
        *extra,
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak, peak_driver, stop, cpu = [0], [0], threading.Event(), {}

    def sample():
        while not stop.is_set():
            total, rss = tree_sample(proc.pid, cpu)
            peak[0], peak_driver[0] = max(peak[0], total), max(peak_driver[0], rss)
            time.sleep(0.2)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    if proc.returncode != 0:
        raise SystemExit(f"villax label failed ({proc.returncode}):\n{err[-3000:]}")
    res = json.loads(out)
    return dict(
        wall=wall, cpu=sum(cpu.values()), rows=res["count_out"], peak=peak[0], peak_driver=peak_driver[0], result=res
    )


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default="/tmp/villax-bench-label")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "small"])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--size", default="128x160", help="HxW of the stored video")
    ap.add_argument("--scale", type=int, default=10)
    ap.add_argument("--window-batch", type=int, default=64)
    ap.add_argument("--chunks-per-batch", type=int, default=8)
    ap.add_argument("--decode-tasks", type=int, default=None)
    ap.add_argument(
        "--episodes-per-unit",
        type=int,
        default=4,
        help="units of work (also decode jobs); 4 gives the 1x run several jobs, so both runs use "
        "the same number of decode workers",
    )
    ap.add_argument("--threads2", action="store_true", help="also time model-only with 2 torch threads")
    ap.add_argument("--repeat", type=int, default=2, help="interleaved rounds of (b, a, d, c); best of each")
    return ap.parse_args()


def run_rounds(args: argparse.Namespace, info: dict, d_t: int, jobs: list, extra: list[str]) -> dict[str, tuple]:
    """Interleaved rounds of (b, a, d, c), the best of each (the machine is shared): name -> (wall, cpu, rows, kw)."""
    best: dict[str, tuple] = {}

    def keep(name: str, wall: float, cpu: float, n: int, **kw) -> None:
        if name not in best or n / wall > best[name][2] / best[name][0]:
            best[name] = (wall, cpu, n, kw)
        print(
            f"  round {r + 1}: ({name}) {n:6d} rows {wall:7.2f}s wall = {n / wall:7.1f} frames/s, "
            f"{cpu:7.2f} CPU-s = {n / cpu:7.1f} frames/CPU-s",
            flush=True,
        )

    for r in range(args.repeat):
        tb, cb, nb, rows = bench_decode(jobs, d_t)
        keep("b", tb, cb, nb)
        ta, ca, na = bench_model(info["ckpt"], rows, args.chunks_per_batch, args.window_batch, 1)
        keep("a", ta, ca, na)
        if args.threads2 and r == 0:
            ta2, ca2, na2 = bench_model(info["ckpt"], rows, args.chunks_per_batch, args.window_batch, 2)
            print(f"  model-only with 2 torch threads: {na2 / ta2:.1f} frames/s")
            torch.set_num_threads(1)
        del rows
        td, cd, nd = bench_naive(info, "bench10", Path(args.workdir) / "naive.parquet")
        keep("d", td, cd, nd)
        c10 = run_cli(info, "bench10", "bench10", extra)
        keep("c", c10["wall"], c10["cpu"], c10["rows"], run=c10)
        assert nb == na == nd == c10["rows"], (nb, na, nd, c10["rows"])
    return best


def report(args: argparse.Namespace, best: dict[str, tuple], c1: dict) -> None:
    """The rates, the goals' ratios and peak memory, from the best round of each measurement."""

    def rate(k: str) -> float:
        return best[k][2] / best[k][0]

    def cpu_rate(k: str) -> float:
        return best[k][2] / best[k][1]

    a, b, c, d = rate("a"), rate("b"), rate("c"), rate("d")
    c10 = best["c"][3]["run"]
    det = c10["result"]["details"]
    steady, first = det["timing"]["steady_rows_per_s"] or 0.0, det["timing"]["first_output_s"]
    bound = 1 / (1 / a + 1 / b)
    print(f"\nbest of {args.repeat} rounds, frames = label rows ({best['c'][2]} per run):")
    print(f"(a) model-only     {a:8.1f} frames/s  ({cpu_rate('a'):7.1f} per CPU-s; 1 torch thread, actor batches)")
    print(f"(b) decode-only    {b:8.1f} frames/s  ({cpu_rate('b'):7.1f} per CPU-s)")
    print(
        f"(c) villax label   {c:8.1f} frames/s  ({cpu_rate('c'):7.1f} per CPU-s of the whole process tree; "
        f"process wall {c10['wall']:.1f}s incl. imports + Ray start)"
    )
    print(
        f"    stage run      {det['rows_per_s']:8.1f} frames/s  (Ray Data part, {det['run_s']:.1f}s; first output "
        f"after {first:.1f}s)"
    )
    print(f"    steady state   {steady:8.1f} frames/s  (after the first output)")
    print(f"(d) README loop    {d:8.1f} frames/s  ({cpu_rate('d'):7.1f} per CPU-s)")
    print(f"1/(1/a+1/b)        {bound:8.1f} frames/s  ({1 / (1 / cpu_rate('a') + 1 / cpu_rate('b')):7.1f} per CPU-s)")
    print(
        f"c / (1/(1/a+1/b)) = {c / bound:.2f}  (goal >= 0.9)   stage {det['rows_per_s'] / bound:.2f}, steady "
        f"{steady / bound:.2f}, per CPU-s {cpu_rate('c') * (1 / cpu_rate('a') + 1 / cpu_rate('b')):.2f}"
    )
    print(
        f"c / d             = {c / d:.2f}  (goal >= 2)     stage {det['rows_per_s'] / d:.2f}, "
        f"steady {steady / d:.2f}, per CPU-s {cpu_rate('c') / cpu_rate('d'):.2f}"
    )
    mib = 1 << 20
    print(
        f"peak memory 10x / 1x = {c10['peak'] / mib:.0f} MiB / {c1['peak'] / mib:.0f} MiB = "
        f"{c10['peak'] / c1['peak']:.2f}  (goal <= 1.2; summed PSS of the villax label process tree)"
    )
    print(
        f"  driver RSS 10x / 1x = {c10['peak_driver'] / mib:.0f} MiB / {c1['peak_driver'] / mib:.0f} MiB = "
        f"{c10['peak_driver'] / c1['peak_driver']:.2f}; 1x run: {c1['rows']} rows in {c1['wall']:.1f}s"
    )
    if steady:
        fixed = c10["wall"] - best["c"][2] / steady
        print(f"fixed cost of one villax label process here: ~{fixed:.0f}s (process wall - rows / steady rate)")


def main() -> None:
    args = parse_args()
    h, w = (int(x) for x in args.size.split("x"))
    torch.set_num_threads(1)
    info = build(Path(args.workdir), args.episodes, args.steps, (h, w), args.scale, args.preset)
    cfg = LatentActionModel.from_pretrained(info["ckpt"]).config
    print(
        f"# preset {args.preset} (res {cfg.resolution}, d_t {cfg.d_t}, depth {cfg.encoder_depth}, width "
        f"{cfg.encoder_embed_dim}); video {h}x{w} @10 Hz, K=3, {args.steps} steps; bench1 {args.episodes} "
        f"episodes, bench10 {args.episodes * args.scale}; {args.episodes_per_unit} episodes/unit; "
        f"os.cpu_count() {os.cpu_count()}, load {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    _, jobs = jobs_for(info, "bench10", cfg.resolution, args.episodes_per_unit)
    extra = ["--window-batch", str(args.window_batch), "--episodes-per-unit", str(args.episodes_per_unit)]
    if args.decode_tasks:
        extra += ["--decode-tasks", str(args.decode_tasks)]
    best = run_rounds(args, info, cfg.d_t, jobs, extra)
    report(args, best, run_cli(info, "bench1", "bench1", extra))


if __name__ == "__main__":
    main()
