"""Ingest benchmark (issue 3): per source format, episodes/s and frames/s of ingest against the raw
read-and-decode of the same files, measured in the same run.

    .venv/bin/python benchmarks/ingest.py                    # defaults below, ~3-5 min on 2 busy cores
    .venv/bin/python benchmarks/ingest.py --size 256 --repeats 3 --ray
    .venv/bin/python benchmarks/ingest.py --size 32 --repeats 1 --scale 0.1     # smoke run, ~1 min

Fixtures (written once into a temp dir by the project's fixture writers, ``--size`` px square frames):
* rlds     ``demo_rlds``: 16 episodes x 50 steps, 4 shards (registry camera ``image_0``; the first step is
  dropped by the registry) -> JPEG in TFRecord, **encoded to H.264 by ingest**;
* agibot   ``agibot_world_beta``: 6 episodes of 100..105 steps, 3 camera MP4s each (VideoRef, no re-encode);
* mcap     ``mcap_robot``: 6 ROS 2 logs x 10 s, CompressedImage camera at 10 Hz + joint states at 50 Hz,
  **encoded to H.264 by ingest**;
* lerobot  ``lerobot_dataset``: v3.0, 8 episodes x 100 frames, 2 cameras (VideoRef into shared MP4s);
* video_manifest ``demo_ego``: 4 videos x 20 s at 10 fps, 5 clips each (VideoRef).

Measured per format, repeats interleaved (format order reversed on odd repeats), median reported:
* raw: ``reader.read_unit`` over all units, and every frame they refer to fully decoded: ``frames``
  arrays are already decoded by the reader; ``videos`` refs are decoded with ``video.read_frames``
  over the clip's time range;
* ingest: each unit's ``pipeline.ingest.job.IngestWork`` committed with ``pipeline.engine.commit_unit``
  (old marker removed, parts + MP4s written, marker written last: what a Ray task does per unit) into a
  fresh store, in this process (no Ray: same cores, so the ratio is the pipeline's own cost);
  ratio = raw time / ingest time (= ingest frames/s / raw frames/s for the same frames);
* for rlds and mcap extra ingest rows with ``preset=ultrafast`` and ``crf=28`` (the trade for encoding),
  and ``enc-only``: ``video.encode_mp4`` of the same decoded frames at that setting, its share of
  the ingest time shown in the last column;
* ``--ray``: the whole ``IngestStage`` on a local Ray (one task per unit, 2 CPUs), one run per format.

Frames = camera-frames (steps x cameras), as the ingest markers count them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from pipeline import video  # noqa: E402  (after the sys.path line: run as a script from a checkout)
from pipeline.engine import RunContext, WorkUnit, commit_unit  # noqa: E402
from pipeline.errors import BadInput  # noqa: E402
from pipeline.fixtures.agibot import write_agibot  # noqa: E402
from pipeline.fixtures.lerobot import write_lerobot_v3  # noqa: E402
from pipeline.fixtures.mcap_logs import write_mcap  # noqa: E402
from pipeline.fixtures.rlds import write_rlds  # noqa: E402
from pipeline.fixtures.video import write_egocentric_dataset  # noqa: E402
from pipeline.ingest import reader_for  # noqa: E402
from pipeline.ingest.job import IngestWork  # noqa: E402
from pipeline.registry import load_registry  # noqa: E402
from pipeline.stages.ingest import IngestConfig, IngestStage  # noqa: E402
from pipeline.store import EpisodeStore, unit_id_for  # noqa: E402

DATASETS = {
    "rlds": "demo_rlds",
    "agibot": "agibot_world_beta",
    "mcap": "mcap_robot",
    "lerobot": "lerobot_dataset",
    "video_manifest": "demo_ego",
}
ENCODING = ("rlds", "mcap")
VARIANTS = [("veryfast", 18), ("ultrafast", 18), ("veryfast", 28), ("ultrafast", 28)]  # (preset, crf)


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


def raw_pass(spec, fmt: str, units: list[str], keep: list | None = None) -> tuple[float, int, int]:
    """Read every unit and decode every frame; returns (seconds, episodes, camera-frames)."""
    t0 = time.perf_counter()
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
                frames += len(video.read_frames(ref.uri, start_s=ref.start_s, end_s=ref.end_s).frames)
    return time.perf_counter() - t0, eps, frames


def ingest_pass(spec, fmt: str, units: list[str], root: str, preset: str, crf: int) -> tuple[float, int, int]:
    """Every unit through IngestWork + commit_unit (the work of one ingest Ray task); (seconds, episodes, frames)."""
    work = IngestWork(root, spec.model_dump_json(), fmt, crf, preset)
    ledger = EpisodeStore(root).ledger(spec.dataset_id)
    t0 = time.perf_counter()
    eps = frames = quarantined = 0
    for key in units:
        m = commit_unit(ledger, work, WorkUnit(unit_id_for(key), key, "bench"))
        c = m["counts"]
        eps, frames, quarantined = eps + c["written"], frames + int(m["items"]), quarantined + c["quarantined"]
    dt = time.perf_counter() - t0
    if quarantined:
        raise RuntimeError(f"{fmt}: {quarantined} quarantined episode(s) in the benchmark fixture")
    return dt, eps, frames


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
    args = ap.parse_args()
    formats = [f for f in args.formats.split(",") if f]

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
        for f in clips:  # warm-up + the decoded frames for enc-only
            raw_pass(specs[f], f, units[f], keep=clips[f])
        times: dict[tuple, list[float]] = {}
        counts: dict[tuple, tuple[int, int]] = {}
        n = 0
        for rep in range(args.repeats):
            for f in formats if rep % 2 == 0 else formats[::-1]:
                dt, e, fr = raw_pass(specs[f], f, units[f])
                times.setdefault((f, "raw"), []).append(dt)
                counts[(f, "raw")] = (e, fr)
                for preset, crf in VARIANTS if f in ENCODING else VARIANTS[:1]:
                    n += 1
                    root = os.path.join(base, f"store{n}")
                    dt, e, fr = ingest_pass(specs[f], f, units[f], root, preset, crf)
                    shutil.rmtree(root, ignore_errors=True)
                    times.setdefault((f, "ingest", preset, crf), []).append(dt)
                    counts[(f, "ingest", preset, crf)] = (e, fr)
                    if f in ENCODING:
                        enc_dir = os.path.join(base, f"enc{n}")
                        os.makedirs(enc_dir)
                        enc = encode_pass(clips[f], enc_dir, preset, crf)
                        times.setdefault((f, "enc", preset, crf), []).append(enc)
                        shutil.rmtree(enc_dir, ignore_errors=True)
            print(f"repeat {rep + 1}/{args.repeats} done", flush=True)

        med = {k: statistics.median(v) for k, v in times.items()}
        hdr = (
            f"{'format':<15}{'row':<22}{'units':>6}{'episodes':>9}{'frames':>8}{'raw eps/s':>10}{'raw fr/s':>10}"
            f"{'ing eps/s':>10}{'ing fr/s':>10}{'ratio':>7}{'enc share':>10}"
        )
        print()
        print(
            f"ingest vs raw read+decode, {args.size}x{args.size}, median of {args.repeats} interleaved repeats, "
            f"in-process (no Ray), {os.cpu_count()} CPUs"
        )
        print(hdr)
        print("-" * len(hdr))
        for f in formats:
            e, fr = counts[(f, "raw")]
            traw = med[(f, "raw")]
            for preset, crf in VARIANTS if f in ENCODING else VARIANTS[:1]:
                ie, ifr = counts[(f, "ingest", preset, crf)]
                ting = med[(f, "ingest", preset, crf)]
                share = f"{med[(f, 'enc', preset, crf)] / ting:>9.0%}" if f in ENCODING else f"{'-':>9}"
                label = f"ingest {preset} crf{crf}" if f in ENCODING else "ingest (VideoRef)"
                print(
                    f"{f:<15}{label:<22}{len(units[f]):>6}{ie:>9}{ifr:>8}{e / traw:>10.1f}{fr / traw:>10.0f}"
                    f"{ie / ting:>10.1f}{ifr / ting:>10.0f}{traw / ting:>7.2f} {share}"
                )
        print("ratio = raw time / ingest time (goal >= 0.5); enc share = encode_mp4 of the same frames / ingest time")

        if args.ray:
            print("\nfull IngestStage on local Ray (one run per format, includes Ray task start-up):")
            for f in formats:
                root = os.path.join(base, f"ray_{f}")
                dt, e, thr = ray_pass(DATASETS[f], sources[f], root)
                fr = counts[(f, "raw")][1]
                print(
                    f"{f:<15} episodes {e:>4}  wall {dt:6.2f}s  {e / dt:7.1f} eps/s  {fr / dt:7.0f} frames/s  "
                    f"(stage-reported {thr or 0:.0f} frames/s)  ratio {med[(f, 'raw')] / dt:.2f}"
                )
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    main()
