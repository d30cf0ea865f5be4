"""Shard-building benchmark: clips/s of ``build_mixture`` vs decode-only on the same clips, and peak
memory with 10x the input.

    .venv/bin/python benchmarks/shards.py                 # defaults below, ~2-4 min on 2 busy cores
    .venv/bin/python benchmarks/shards.py --episodes 24 --scale 10 --ray
    .venv/bin/python benchmarks/shards.py --json /tmp/bench/shards.json   # also the report (benchmarks/report.py)

Input: two robot datasets (kuka 10 Hz -> K=3, bridge 5 Hz -> K=2) of ``--episodes`` episodes each,
``--steps`` steps, 240x320 textured moving frames (H.264, as ingest encodes them), states/actions;
clips of 8 frames; shards of 224x224 JPEG q95. Videos are shared between episodes (VideoRef, as
AgiBot/LeRobot/human video are stored), so a 10x store costs no extra encoding; decode work per clip
is the same.

Measured (each in a fresh subprocess, so RSS and caches do not leak between runs):
* decode-only: ``read_episode_frames`` of every drawn clip at the output size, in shard order
  (the exact frame reads the build does); decode and build passes alternate (4 decode, 3 build) and
  the best of each counts, because the machine is shared;
* build: the shard-writing phase of ``build_mixture`` in process (decode + resize + JPEG + steps + tar +
  sha256 + member index, through the engine's units), single process like decode-only (decoding in the
  calling thread, as decode-only does; JPEG, tar and sha256 in the writer's second thread); ratio = build
  clips/s / decode clips/s;
* paired: per shard, decode-only then ``write_shard`` of the same samples back to back, 3 rounds;
  the ratio of the sums per round (robust to other users' load, which drifts slower than a shard);
* memory: peak RSS (``VmHWM``, the child's own: see ``_rss_mb``) of a build of the 1x and the 10x store;
  goal 10x <= 1.2 x 1x.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.report import write_json  # noqa: E402  (after the path: the benchmark runs from a checkout)
from pipeline import video  # noqa: E402
from pipeline.engine import RunContext  # noqa: E402
from pipeline.frames import read_episode_frames  # noqa: E402
from pipeline.ingest.base import RawEpisode, VideoRef  # noqa: E402
from pipeline.ingest.writer import EpisodeWriter  # noqa: E402
from pipeline.layout import MixtureLayout  # noqa: E402
from pipeline.mixture.build import build_mixture, in_process  # noqa: E402
from pipeline.mixture.draws import SPLITS, SplitShards, plan_mixture  # noqa: E402
from pipeline.mixture.prepare import prepare_in_memory  # noqa: E402
from pipeline.mixture.shards import frame_indices, write_shard  # noqa: E402
from pipeline.mixture.spec import parse_spec  # noqa: E402
from pipeline.registry import load_registry  # noqa: E402
from pipeline.store import EpisodeStore  # noqa: E402

H, W = 240, 320


def _frames(n: int, seed: int):
    rng = np.random.default_rng(seed)
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    amp = 1.0 / np.maximum(np.hypot(fy, fx), 1.0 / W) ** 1.3
    tex = np.empty((H, W, 3))
    for c in range(3):
        tex[..., c] = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.random((H, W)))))
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 200 + 20
    return np.stack([np.roll(tex, (i, 2 * i), axis=(0, 1)) for i in range(n)]).astype(np.uint8)


def make_store(root: str, episodes: int, steps: int, videos: int = 6) -> None:
    reg, store = load_registry(), EpisodeStore(root)
    src = os.path.join(root, "_videos")
    os.makedirs(src, exist_ok=True)
    for ds in ("kuka", "bridge"):
        spec = reg.get(ds)
        paths = []
        for v in range(videos):
            p = os.path.join(src, f"{ds}-{v}.mp4")
            if not os.path.exists(p):
                video.encode_mp4(_frames(steps, v), p, fps=spec.control_hz)
            paths.append(p)
        per_unit = 50
        for u in range(0, episodes, per_unit):
            unit = f"{ds}/unit-{u // per_unit}"
            w = EpisodeWriter(store, spec, unit)
            for k in range(u, min(u + per_unit, episodes)):
                rng = np.random.default_rng(k)
                w.add(
                    RawEpisode(
                        dataset_id=ds,
                        source_key=f"ep{k}",
                        source_uri=f"bench#{k}",
                        language=f"task {k % 7}",
                        states=rng.normal(size=(steps, 8)).astype(np.float32),
                        actions=rng.normal(size=(steps, 7)).astype(np.float32),
                        videos={spec.cameras[0]: VideoRef(paths[k % videos])},
                        fps=spec.control_hz,
                    )
                )
            store.commit_unit(ds, unit, w.episodes, w.steps, [], dict(written=len(w.episodes)))


def spec_text(shard_samples: int) -> str:
    return f"""
name: bench
seed: 0
clip_frames: 8
segments: whole_episodes
shard_samples: {shard_samples}
image: {{size: [224, 224], encoding: jpeg, quality: 95}}
split: {{train: 0.95, val: 0.05}}
datasets:
  - {{dataset_id: kuka, weight: 60}}
  - {{dataset_id: bridge, weight: 40}}
"""


def _rss_mb() -> float:
    """Peak RSS of this process so far, MB: ``VmHWM`` where Linux has it. Not ``ru_maxrss``: on Linux a child
    inherits its parent's across fork + exec (measured: a child of a 413 MB parent reports 413 MB, VmHWM
    13 MB), so every measuring child reported the parent's peak after writing the stores, the same for 1x
    and 10x."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class _Measure:
    """The measurements one child process makes over the store at ``root``, building into ``out``."""

    def __init__(self, root: str, out: str, shard_samples: int, use_ray: bool):
        self.reg = load_registry()
        self.spec = parse_spec(spec_text(shard_samples), "bench.yaml", self.reg)
        self.root, self.out = root, out
        ctx = RunContext(workdir=out, quiet=True)
        self.executors = (lambda cpus: ctx.tasks(num_cpus=cpus, local_source=root)) if use_ray else in_process

    def split_shards(self) -> dict[str, SplitShards]:
        """The shards' samples as the build draws them (planned in memory, nothing written)."""
        prepared = prepare_in_memory(self.spec, self.reg, self.root, self.out)
        plan = plan_mixture(self.spec, self.reg, {k: p.inputs() for k, p in prepared.items()})
        episodes = {k: p.episodes for k, p in prepared.items() if p.episodes is not None}
        return {split: SplitShards(plan, split, episodes) for split in SPLITS}

    def decode(self, smp) -> None:
        read_episode_frames(
            smp["episode"],
            frame_indices(smp["t0"], smp["clip_frames"], smp["stride"]),
            camera=smp["camera"],
            size=tuple(self.spec.image.size),
        )

    def decode_pass(self) -> tuple[int, float, float]:
        shards = self.split_shards()
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        for s in shards.values():
            for k in range(len(s)):
                for smp in s.samples(k):
                    self.decode(smp)
                    n += 1
        return n, time.perf_counter() - t0, time.process_time() - c0

    def build_pass(self):
        shutil.rmtree(self.out, ignore_errors=True)
        t0 = time.perf_counter()
        rep = build_mixture(self.spec, self.reg, self.root, self.out, executors=self.executors, log=lambda m: None)
        return rep, time.perf_counter() - t0

    def paired(self, rounds: int = 3) -> list[float]:
        """Per shard, decode-only then write_shard of the same samples, back to back: the ratio of
        the sums per round. Pairs cancel most of the load other users put on a shared machine."""
        spec = self.spec
        image = dict(size=list(spec.image.size), encoding=spec.image.encoding, quality=spec.image.quality)
        layout = MixtureLayout(self.out)
        shards = self.split_shards()
        ratios = []
        for _ in range(rounds):
            td = tb = 0.0
            for split, sm in shards.items():
                for k in range(len(sm)):
                    samples = sm.samples(k)
                    t0 = time.perf_counter()
                    for smp in samples:
                        self.decode(smp)
                    t1 = time.perf_counter()
                    write_shard(
                        layout.shard("paired"),
                        layout.shard_index("paired"),
                        samples,
                        root=self.root,
                        image=image,
                        mixture="bench",
                        split=split,
                    )
                    td, tb = td + t1 - t0, tb + time.perf_counter() - t1
            ratios.append(td / tb)
        return ratios

    def throughput(self, reps: int) -> tuple[dict, object]:
        """Decode and build passes alternated on a shared machine, the best of each; (figures, a build report)."""
        dec, builds = [], []
        for _ in range(reps):
            dec.append(self.decode_pass())
            builds.append(self.build_pass())
        dec.append(self.decode_pass())
        n = dec[0][0]
        rep = builds[0][0]
        assert all(d[0] == n for d in dec) and rep.samples_written == n, (dec, rep.samples_written)
        shard_s = [b[0].shard_wall_s for b in builds]
        res: dict = dict(
            decode_s=[d[1] for d in dec], decode_clips_per_s=n / min(d[1] for d in dec), build_shard_s=shard_s
        )
        res.update(clips=n, build_clips_per_s=n / min(shard_s), build_wall_s=min(b[1] for b in builds))
        res["ratio"] = res["build_clips_per_s"] / res["decode_clips_per_s"]
        res.update(decode_cpu_s=[d[2] for d in dec], build_cpu_s=[b[0].shard_cpu_s for b in builds])
        res["ratio_cpu"] = min(res["decode_cpu_s"]) / min(res["build_cpu_s"])
        res["paired_ratios"] = self.paired()
        return res, rep


def child(mode: str, root: str, out: str, shard_samples: int, use_ray: bool, reps: int = 3) -> dict:
    """One measurement in this (fresh) process."""
    m = _Measure(root, out, shard_samples, use_ray)
    res: dict = dict(mode=mode, base_rss_mb=_rss_mb())
    if mode == "throughput":
        figures, rep = m.throughput(reps)
        res.update(figures)
    else:
        rep, wall = m.build_pass()
        res.update(
            build_wall_s=wall, clips=rep.samples_written, build_clips_per_s=rep.samples_written / rep.shard_wall_s
        )
    res.update(
        shard_wall_s=rep.shard_wall_s,
        shards=len(rep.manifest["shards"]),
        bytes=sum(s["bytes"] for s in rep.manifest["shards"]),
    )
    res["peak_rss_mb"] = _rss_mb()
    return res


def run_child(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *args], capture_output=True, text=True, check=False)
    if out.returncode:
        raise SystemExit(f"child failed:\n{out.stdout}\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=24, help="episodes per dataset in the 1x store")
    ap.add_argument("--steps", type=int, default=66, help="steps per episode")
    ap.add_argument("--scale", type=int, default=10, help="input multiple for the memory check")
    ap.add_argument("--shard-samples", type=int, default=64)
    ap.add_argument("--ray", action="store_true", help="also time a Ray build (tasks per shard)")
    ap.add_argument("--workdir", default=None, help="keep stores here (default: a temporary folder)")
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the report here (benchmarks/report.py)")
    ap.add_argument("--child", nargs=5, metavar=("MODE", "ROOT", "OUT", "SHARD_SAMPLES", "RAY"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        mode, root, out, ss, ray = a.child
        print(json.dumps(child(mode, root, out, int(ss), ray == "1")))
        return
    work = a.workdir or tempfile.mkdtemp(prefix="villax-bench-")
    r1, r10 = os.path.join(work, "x1"), os.path.join(work, f"x{a.scale}")
    t0 = time.perf_counter()
    make_store(r1, a.episodes, a.steps)
    make_store(r10, a.episodes * a.scale, a.steps)
    print(
        f"stores: {a.episodes} and {a.episodes * a.scale} episodes per dataset x 2 datasets, {a.steps} steps, "
        f"{H}x{W} ({time.perf_counter() - t0:.0f}s to write) in {work}"
    )
    tp = run_child("throughput", r1, os.path.join(work, "out-tp"), str(a.shard_samples), "0")
    m1 = run_child("memory", r1, os.path.join(work, "out-m1"), str(a.shard_samples), "0")
    m10 = run_child("memory", r10, os.path.join(work, "out-m10"), str(a.shard_samples), "0")
    print(
        f"build (1 process):  {tp['clips']} clips, best of {len(tp['build_shard_s'])} shard phases "
        f"{min(tp['build_shard_s']):.2f}s = {tp['build_clips_per_s']:.1f} clips/s "
        f"({tp['shards']} shards, {tp['bytes'] / 1e6:.1f} MB)"
    )
    print(
        f"decode-only:        {tp['decode_clips_per_s']:.1f} clips/s (best of passes "
        f"{', '.join(f'{x:.2f}s' for x in tp['decode_s'])}; "
        f"build passes {', '.join(f'{x:.2f}s' for x in tp['build_shard_s'])})"
    )
    print(
        f"ratio build/decode: {tp['ratio']:.2f} wall-clock (goal >= 0.8); {tp['ratio_cpu']:.2f} by process CPU time "
        f"(decode {min(tp['decode_cpu_s']):.2f}s, build {min(tp['build_cpu_s']):.2f}s: less sensitive to other load)"
    )
    pr = sorted(tp["paired_ratios"])
    print(
        f"paired per shard:   decode/build time ratios {', '.join(f'{x:.2f}' for x in tp['paired_ratios'])} "
        f"(median {pr[len(pr) // 2]:.2f}; each shard decoded, then written, back to back)"
    )
    print(
        f"peak RSS: 1x {m1['peak_rss_mb']:.0f} MB ({m1['clips']} clips), {a.scale}x {m10['peak_rss_mb']:.0f} MB "
        f"({m10['clips']} clips): ratio {m10['peak_rss_mb'] / m1['peak_rss_mb']:.2f} (goal <= 1.2); "
        f"above the post-import baseline: {m1['peak_rss_mb'] - m1['base_rss_mb']:.0f} MB vs "
        f"{m10['peak_rss_mb'] - m10['base_rss_mb']:.0f} MB"
    )
    if a.ray:
        rr = run_child("memory", r1, os.path.join(work, "out-ray"), str(a.shard_samples), "1")
        print(
            f"build (Ray tasks):  {rr['clips']} clips in {rr['shard_wall_s']:.2f}s = "
            f"{rr['build_clips_per_s']:.1f} clips/s"
        )
    print(json.dumps(dict(throughput=tp, memory_1x=m1, memory_scaled=m10), default=str))
    write_json(
        a.json,
        "shards",
        {
            "build_over_decode": tp["ratio"],
            "build_over_decode_cpu": tp["ratio_cpu"],
            "build_over_decode_paired": pr[len(pr) // 2],
            "memory_10x_over_1x": m10["peak_rss_mb"] / m1["peak_rss_mb"],
        },
        {"build_over_decode": 0.8, "memory_10x_over_1x": 1.2},
        at_most=["memory_10x_over_1x"],
        details=dict(
            scale=a.scale,
            episodes=a.episodes,
            steps=a.steps,
            shard_samples=a.shard_samples,
            throughput=tp,
            memory_1x=m1,
            memory_scaled=m10,
            ray=rr if a.ray else None,
        ),
    )


if __name__ == "__main__":
    main()
