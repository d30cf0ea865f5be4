"""Ingest benchmark (issues 3, 14): per source format, episodes/s and frames/s of ingest against a raw
read of the same files that gets the same facts, measured in the same run.

    .venv/bin/python benchmarks/ingest.py --json /tmp/bench/ingest.json   # defaults below, ~1-3 min on 2 busy cores
    .venv/bin/python benchmarks/ingest.py --size 256 --repeats 3 --ray
    .venv/bin/python benchmarks/ingest.py --size 32 --repeats 1 --scale 0.1     # smoke run, ~30 s

Fixtures (written once into a temp dir by the project's fixture writers, ``--size`` px square frames):
* rlds     ``demo_rlds``: 16 episodes x 50 steps, 4 shards (registry camera ``image_0``; the first step is
  dropped by the registry) -> JPEG in TFRecord, **encoded to H.264 by ingest**;
* agibot   ``agibot_world_beta``: 6 episodes of 100..105 steps, 3 camera MP4s each (VideoRef, no re-encode);
* mcap     ``mcap_robot``: 6 ROS 2 logs x 10 s, CompressedImage camera at 10 Hz + joint states at 50 Hz,
  **encoded to H.264 by ingest**;
* lerobot  ``lerobot_dataset``: v3.0, 8 episodes x 100 frames, 2 cameras (VideoRef into shared MP4s);
* video_manifest ``demo_ego``: 4 videos x 20 s at 10 fps, 5 clips each (VideoRef).

Measured per format, repeats interleaved (format order reversed on odd repeats), median reported; every
pass starts with the readers' per-process caches empty (parsed metadata, manifests, probes), as a fresh
worker would, and wall and process CPU seconds are both recorded (the CPU ratio is steadier on a shared
machine):
* baseline of the encoding formats (rlds, mcap), ``raw``: ``reader.read_unit`` over all units, which
  decodes every frame (JPEG -> RGB arrays) and every other message it needs;
* baseline of the reference-only formats (agibot, lerobot, video_manifest: ingest decodes no frame, it
  probes each video and records a reference), ``probe``: ``reader.read_unit`` over all units, i.e. the
  metadata (HDF5, Parquet, manifests) and each video's header and packet index, what a user needs to get
  the same facts. The former baseline, every referenced frame decoded with ``video.read_frames``, is
  printed below as ``(full decode, n/c)``: not comparable, because it does work ingest never does;
* ingest: each unit's ``pipeline.ingest.job.IngestWork`` committed with ``pipeline.engine.commit_unit``
  (old marker removed, parts + MP4s written, marker written last: what a Ray task does per unit) into a
  fresh store, in this process (no Ray: same cores, so the ratio is the pipeline's own cost);
  ratio = baseline time / ingest time (= ingest frames/s / baseline frames/s for the same frames);
* for rlds and mcap the first row is the default settings of ``villax ingest`` (the goal's row: >= 0.5),
  then rows with ``preset=ultrafast`` and ``crf=28`` (the trade for encoding), and ``enc share``:
  ``video.encode_mp4`` of the same decoded frames at that setting over the ingest time;
* ``--ray``: the whole ``IngestStage`` on a local Ray (one task per unit, 2 CPUs), one run per format.

``--json PATH`` (:mod:`benchmarks.report`): ratios ``rlds_over_raw`` and ``mcap_over_raw`` (wall, goal 0.5
each) and ``agibot_over_probe``, ``lerobot_over_probe``, ``video_manifest_over_probe`` (no goal), each with a
``_cpu`` twin (the same in CPU seconds, no goal); ``details`` has every row (wall and CPU seconds, ratios,
encode share) and the full-decode ratios marked not comparable.

Frames = camera-frames (steps x cameras), as the ingest markers count them.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from benchmarks.report import write_json  # noqa: E402  (after the sys.path line: run as a script from a checkout)
from pipeline import video  # noqa: E402
from pipeline.engine import RunContext, WorkUnit, commit_unit  # noqa: E402
from pipeline.errors import BadInput  # noqa: E402
from pipeline.fixtures.agibot import write_agibot  # noqa: E402
from pipeline.fixtures.lerobot import write_lerobot_v3  # noqa: E402
from pipeline.fixtures.mcap_logs import write_mcap  # noqa: E402
from pipeline.fixtures.rlds import write_rlds  # noqa: E402
from pipeline.fixtures.video import write_egocentric_dataset  # noqa: E402
from pipeline.ingest import clear_caches, reader_for  # noqa: E402
from pipeline.ingest.job import IngestWork  # noqa: E402
from pipeline.registry import load_registry  # noqa: E402
from pipeline.stages.ingest import IngestConfig, IngestStage  # noqa: E402
from pipeline.store import EpisodeStore, unit_id_for  # noqa: E402
from pipeline.video.encode import STORE_X264_ANALYSIS  # noqa: E402

DATASETS = {
    "rlds": "demo_rlds",
    "agibot": "agibot_world_beta",
    "mcap": "mcap_robot",
    "lerobot": "lerobot_dataset",
    "video_manifest": "demo_ego",
}
ENCODING = ("rlds", "mcap")
DEFAULT_CRF = IngestConfig.model_fields["crf"].default  # what `villax ingest` encodes with
DEFAULT_PRESET = IngestConfig.model_fields["preset"].default
VARIANTS = [(DEFAULT_PRESET, DEFAULT_CRF), ("ultrafast", 18), ("veryfast", 28), ("ultrafast", 28)]  # (preset, crf)
GOAL = 0.5  # issue 14: rlds and mcap ingest >= 0.5x the raw read + decode


def make_fixtures(base: str, size: int, scale: float = 1.0) -> dict[str, str]:
    """The benchmark's sources; ``scale`` < 1 shrinks episode and video lengths (smoke runs)."""

    def n(x: float) -> int:
        return max(2, int(round(x * scale)))

    src = {}
    src["rlds"] = str(
        write_rlds(
            "demo_rlds",
            os.path.join(base, "rlds"),
            num_episodes=16,
            steps_per_episode=n(50),
            image_size=size,
            seed=1,
            episodes_per_shard=4,
        )
    )
    src["agibot"] = os.path.join(base, "agibot")
    write_agibot(src["agibot"], seed=2, episodes={327: [648640 + i for i in range(6)]}, num_steps=n(100), size=size)
    src["mcap"] = os.path.join(base, "mcap")
    for i in range(6):
        write_mcap(
            os.path.join(src["mcap"], f"run{i}.mcap"),
            seed=10 + i,
            duration_s=max(1.0, 10.0 * scale),
            camera_hz=10.0,
            wrist_hz=None,
            size=size,
        )
    src["lerobot"] = os.path.join(base, "lerobot")
    write_lerobot_v3(src["lerobot"], seed=4, lengths=(n(100),) * 8, size=size)
    src["video_manifest"] = os.path.join(base, "ego")
    write_egocentric_dataset(
        src["video_manifest"],
        "video_manifest",
        num_videos=4,
        clips_per_video=5,
        seed=5,
        size=(size, size),
        seconds=max(8.0, 20.0 * scale),
    )
    return src


def cold_caches() -> None:
    """Each pass starts as a fresh worker would: no parsed metadata, manifest or probe cached in the process."""
    clear_caches()
    times = getattr(importlib.import_module("pipeline.video.probe"), "_times_cache", None)  # per file version
    if times is not None:
        times.clear()


def raw_pass(
    spec, fmt: str, units: list[str], keep: list | None = None, decode: bool = True
) -> tuple[float, float, int, int]:
    """Read every unit; with ``decode``, also decode every frame of the videos the episodes refer to.

    ``frames`` arrays (rlds, mcap) are decoded by the reader in any case. Returns (wall s, CPU s, episodes,
    camera-frames)."""
    cold_caches()
    t0, c0 = time.perf_counter(), time.process_time()
    reader = reader_for(spec, fmt)
    eps = frames = 0
    for unit in units:
        for item in reader.read_unit(unit):
            if isinstance(item, BadInput):
                continue
            eps += 1
            for arr in item.frames.values():
                frames += len(arr)
                if keep is not None:
                    keep.append((arr, float(item.control_hz or spec.control_hz)))
            for ref in item.videos.values():
                if decode:
                    frames += len(video.read_frames(ref.uri, start_s=ref.start_s, end_s=ref.end_s).frames)
                else:
                    frames += item.num_steps
    return time.perf_counter() - t0, time.process_time() - c0, eps, frames


def ingest_pass(spec, fmt: str, units: list[str], root: str, preset: str, crf: int) -> tuple[float, float, int, int]:
    """Every unit through IngestWork + commit_unit (the work of one ingest Ray task); (wall s, CPU s, episodes,
    frames)."""
    work = IngestWork(root, spec.model_dump_json(), fmt, crf, preset)
    ledger = EpisodeStore(root).ledger(spec.dataset_id)
    cold_caches()
    t0, c0 = time.perf_counter(), time.process_time()
    eps = frames = quarantined = 0
    for key in units:
        m = commit_unit(ledger, work, WorkUnit(unit_id_for(key), key, "bench"))
        c = m["counts"]
        eps, frames, quarantined = eps + c["written"], frames + int(m["items"]), quarantined + c["quarantined"]
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    if quarantined:
        raise RuntimeError(f"{fmt}: {quarantined} quarantined episode(s) in the benchmark fixture")
    return dt, cpu, eps, frames


def encode_pass(clips: list, out_dir: str, preset: str, crf: int) -> float:
    t0 = time.perf_counter()
    for i, (arr, hz) in enumerate(clips):
        video.encode_mp4(arr, os.path.join(out_dir, f"e{i}.mp4"), fps=hz, crf=crf, preset=preset)
    return time.perf_counter() - t0


def ray_pass(dataset: str, source: str, root: str) -> tuple[float, int, float | None]:
    t0 = time.perf_counter()
    r = IngestStage().run(IngestConfig(dataset=dataset, source=source, root=root), RunContext(workdir=root, quiet=True))
    return time.perf_counter() - t0, r.count_out, r.throughput


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128, help="frame height = width (px)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--formats", default=",".join(DATASETS))
    ap.add_argument("--ray", action="store_true", help="also run the full IngestStage on a local Ray")
    ap.add_argument("--scale", type=float, default=1.0, help="episode/video length factor (e.g. 0.1 for a smoke run)")
    ap.add_argument("--json", default=None, help="write the ratios and goals to this JSON file (benchmarks/report.py)")
    args = ap.parse_args()
    formats = [f for f in args.formats.split(",") if f]
    unknown = sorted(set(formats) - set(DATASETS))
    if unknown:
        ap.error(f"unknown formats {unknown} (known: {', '.join(DATASETS)})")

    reg = load_registry()
    base = tempfile.mkdtemp(prefix="bench_ingest_")
    try:
        t0 = time.perf_counter()
        sources = make_fixtures(base, args.size, args.scale)
        print(
            f"fixtures written in {time.perf_counter() - t0:.1f}s under {base} ({args.size}x{args.size} frames)",
            flush=True,
        )
        specs = {f: reg.get(DATASETS[f]) for f in formats}
        units = {f: reader_for(specs[f], f).list_units(sources[f]) for f in formats}
        clips: dict[str, list] = {f: [] for f in formats if f in ENCODING}
        for f in formats:  # warm-up (imports, file cache) + the decoded frames for enc-only
            raw_pass(specs[f], f, units[f], keep=clips.get(f))
        times: dict[tuple, list[float]] = {}  # (format, row...) -> wall seconds per repeat; (..., "cpu") CPU seconds
        counts: dict[tuple, tuple[int, int]] = {}
        n = 0

        def record(key: tuple, wall: float, cpu: float) -> None:
            times.setdefault(key, []).append(wall)
            times.setdefault((*key, "cpu"), []).append(cpu)

        for rep in range(args.repeats):
            for f in formats if rep % 2 == 0 else formats[::-1]:
                baselines = ("raw",) if f in ENCODING else ("probe", "decode")
                for b in baselines:
                    dt, cpu, e, fr = raw_pass(specs[f], f, units[f], decode=b != "probe")
                    record((f, b), dt, cpu)
                    counts[(f, b)] = (e, fr)
                for preset, crf in VARIANTS if f in ENCODING else VARIANTS[:1]:
                    n += 1
                    root = os.path.join(base, f"store{n}")
                    dt, cpu, e, fr = ingest_pass(specs[f], f, units[f], root, preset, crf)
                    shutil.rmtree(root, ignore_errors=True)
                    record((f, "ingest", preset, crf), dt, cpu)
                    counts[(f, "ingest", preset, crf)] = (e, fr)
                    if f in ENCODING:
                        enc_dir = os.path.join(base, f"enc{n}")
                        os.makedirs(enc_dir)
                        times.setdefault((f, "enc", preset, crf), []).append(
                            encode_pass(clips[f], enc_dir, preset, crf)
                        )
                        shutil.rmtree(enc_dir, ignore_errors=True)
            print(f"repeat {rep + 1}/{args.repeats} done", flush=True)

        med = {k: statistics.median(v) for k, v in times.items()}
        hdr = (
            f"{'format':<15}{'row':<24}{'units':>6}{'episodes':>9}{'frames':>8}{'base eps/s':>11}{'base fr/s':>10}"
            f"{'ing eps/s':>10}{'ing fr/s':>10}{'ratio':>7}{'cpu ratio':>10}{'enc share':>10}"
        )
        print()
        print(
            f"ingest vs the raw baseline, {args.size}x{args.size}, median of {args.repeats} interleaved repeats, "
            f"in-process (no Ray), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
        )
        print(hdr)
        print("-" * len(hdr))
        ratios: dict[str, float | None] = {}
        goals: dict[str, float] = {}
        pending: dict[str, str] = {}
        details: dict = dict(
            size=args.size,
            repeats=args.repeats,
            scale=args.scale,
            default_crf=DEFAULT_CRF,
            default_preset=DEFAULT_PRESET,
            x264_analysis=STORE_X264_ANALYSIS,
            formats={},
        )
        for f in formats:
            base_row = "raw" if f in ENCODING else "probe"
            e, fr = counts[(f, base_row)]
            tb, cb = med[(f, base_row)], med[(f, base_row, "cpu")]
            d = details["formats"][f] = dict(
                units=len(units[f]),
                episodes=e,
                frames=fr,
                baseline=base_row,
                baseline_s=round(tb, 4),
                baseline_cpu_s=round(cb, 4),
                rows={},
            )
            for preset, crf in VARIANTS if f in ENCODING else VARIANTS[:1]:
                key = (f, "ingest", preset, crf)
                ie, ifr = counts[key]
                ting, cing = med[key], med[(*key, "cpu")]
                share = med[(f, "enc", preset, crf)] / ting if f in ENCODING else None
                label = f"ingest {preset} crf{crf}" if f in ENCODING else "ingest (VideoRef)"
                print(
                    f"{f:<15}{label:<24}{len(units[f]):>6}{ie:>9}{ifr:>8}{e / tb:>11.1f}{fr / tb:>10.0f}"
                    f"{ie / ting:>10.1f}{ifr / ting:>10.0f}{tb / ting:>7.2f}{cb / cing:>10.2f} "
                    + (f"{share:>9.0%}" if share is not None else f"{'-':>9}")
                )
                d["rows"][f"{preset}_crf{crf}"] = dict(
                    ingest_s=round(ting, 4),
                    ingest_cpu_s=round(cing, 4),
                    ratio=round(tb / ting, 4),
                    cpu_ratio=round(cb / cing, 4),
                    enc_share=None if share is None else round(share, 4),
                    frames_per_s=round(ifr / ting, 1),
                )
            dkey = (f, "ingest", DEFAULT_PRESET, DEFAULT_CRF) if f in ENCODING else (f, "ingest", *VARIANTS[0])
            if f in ENCODING:
                ratios[f"{f}_over_raw"] = tb / med[dkey]
                goals[f"{f}_over_raw"] = GOAL
                ratios[f"{f}_over_raw_cpu"] = cb / med[(*dkey, "cpu")]  # no goal: the steadier twin
            else:
                ratios[f"{f}_over_probe"] = tb / med[dkey]
                ratios[f"{f}_over_probe_cpu"] = cb / med[(*dkey, "cpu")]
                td = med[(f, "decode")]
                d["full_decode_s"] = round(td, 4)
                d["over_full_decode"] = dict(
                    ratio=round(td / med[dkey], 4),
                    comparable=False,
                    why="decodes every frame, which reference-only ingest never does",
                )
                print(
                    f"{'':<15}{'(full decode, n/c)':<24}{'':>6}{'':>9}{'':>8}{e / td:>11.1f}{fr / td:>10.0f}"
                    f"{'':>10}{'':>10}{td / med[dkey]:>7.2f}"
                )
        for f in ENCODING:
            if f not in formats:
                ratios[f"{f}_over_raw"], goals[f"{f}_over_raw"] = None, GOAL
                pending[f"{f}_over_raw"] = "format not run (--formats)"
        print(
            f"ratio = baseline time / ingest time (wall, medians); cpu ratio = the same in process CPU seconds.\n"
            f"rlds, mcap: baseline = raw read + decode of every frame (the reader), goal >= {GOAL} at the default "
            f"settings (preset {DEFAULT_PRESET}, crf {DEFAULT_CRF}); enc share = encode_mp4 of the same frames / "
            "ingest time.\nagibot, lerobot, video_manifest (reference-only: ingest decodes nothing): baseline = "
            "probe-only read (the reader: metadata, each video's header and packet index); the full-decode row "
            "is shown for reference only, not comparable."
        )

        if args.ray:
            print("\nfull IngestStage on local Ray (one run per format, includes Ray task start-up):")
            details["ray"] = {}
            for f in formats:
                root = os.path.join(base, f"ray_{f}")
                dt, e, thr = ray_pass(DATASETS[f], sources[f], root)
                base_row = "raw" if f in ENCODING else "probe"
                fr = counts[(f, base_row)][1]
                print(
                    f"{f:<15} episodes {e:>4}  wall {dt:6.2f}s  {e / dt:7.1f} eps/s  {fr / dt:7.0f} frames/s  "
                    f"(stage-reported {thr or 0:.0f} frames/s)  ratio {med[(f, base_row)] / dt:.2f}"
                )
                details["ray"][f] = dict(wall_s=round(dt, 3), episodes=e, ratio=round(med[(f, base_row)] / dt, 4))
        per_core = {}  # per CPU-second, default settings, for benchmarks/cost_model.py --results
        for f, key, what in (
            ("rlds", "ingest_robot_frames", "frames"),
            ("video_manifest", "ingest_probe_clips", "episodes"),
        ):
            row = details["formats"].get(f, {})
            cpu = (row.get("rows") or {}).get(f"{DEFAULT_PRESET}_crf{DEFAULT_CRF}", {}).get("ingest_cpu_s")
            if cpu:
                per_core[key] = round(row[what] / cpu, 2)
        details["per_core"] = per_core
        rep = write_json(args.json, "ingest", ratios, goals, pending=pending, details=details)
        if args.json:
            verdicts = []
            for k, goal in goals.items():
                v = rep["ratios"][k]
                verdict = "not measured" if v is None else ("met" if v >= goal else "not met")
                cpu = rep["ratios"].get(f"{k}_cpu")
                verdicts.append(f"{k} {v} (goal {goal}: {verdict}; CPU-time ratio {cpu})")
            print(f"\nwrote {args.json}: " + ", ".join(verdicts))
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
