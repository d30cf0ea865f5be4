"""Quality scoring throughput vs decode-only throughput on the same files, in the same run.

    .venv/bin/python benchmarks/quality.py                 # default mix: robot-like + human-like videos
    .venv/bin/python benchmarks/quality.py --repeat 5 --stage
    .venv/bin/python benchmarks/quality.py --json /tmp/bench/quality.json   # also the report (benchmarks/report.py)

Builds a small episode store in a temporary folder (robot episodes encoded by the real ingest writer,
human clips referencing source MP4s), then, per episode and alternating to share any machine noise:

* decode-only: ``pipeline.video.iter_frames`` plus :func:`pipeline.quality.metrics.downscale` to the
  analysis size (exactly the frames the scorer consumes, made the same way), nothing else, measured two
  ways: in this thread ("plain"), and in a thread of its own (``DecodeAhead`` here: the same
  decode and downscale in a thread of its own, batches dropped unscored); the faster of the two, per
  measure, is the baseline;
* scored: ``pipeline.quality.scan.measure_episode`` (the stage's pass-1 work: same decode plus every
  metric, hashes, cut detection, low-dimensional checks; states/actions read as the stage reads them,
  from the step parts its plan takes from the ingest markers, ``pipeline.quality.job.plan_dataset``).

Both run in this one process (the decoder's own threads included); reported is frames/s of each, wall
clock and per CPU-second (``time.process_time``, all threads: steadier on a shared machine), best of
``--repeat`` rounds, and the ratio scored / decode-only (goal >= 0.8: scoring costs little beyond decoding).
``--stage`` also runs the whole quality stage under Ray on the store and reports its end-to-end frames/s.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout: the pipeline below

from benchmarks.report import write_json  # noqa: E402
from pipeline import frames as F  # noqa: E402
from pipeline import video  # noqa: E402
from pipeline.engine import RunContext  # noqa: E402
from pipeline.ingest.base import RawEpisode, VideoRef  # noqa: E402
from pipeline.ingest.writer import EpisodeWriter  # noqa: E402
from pipeline.quality.config import Analysis, QualityConfig, load_config  # noqa: E402
from pipeline.quality.job import plan_dataset  # noqa: E402
from pipeline.quality.metrics import analysis_size, downscale  # noqa: E402
from pipeline.quality.scan import SCORE_BATCH, measure_episode, read_lowdim  # noqa: E402
from pipeline.registry import load_registry  # noqa: E402
from pipeline.stages.quality import QualityStage, QualityStageConfig  # noqa: E402
from pipeline.store import EpisodeStore  # noqa: E402

REGISTRY = """
datasets:
  - {dataset_id: bench_robot, index: 9801, kind: robot, source_format: rlds, control_hz: 10, embodiment: arm,
     cameras: [image]}
  - {dataset_id: bench_human, index: 9802, kind: human, source_format: video_manifest, control_hz: 30,
     embodiment: human, cameras: [ego]}
"""


def _texture(rng, h, w):
    acc = np.zeros((h, w, 3), np.float32)
    for s, wt in ((16.0, 1.0), (5.0, 0.5), (1.2, 0.25)):
        acc += wt * s * cv2.GaussianBlur(rng.standard_normal((h, w, 3)).astype(np.float32), (0, 0), s)
    return cv2.normalize(acc, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def build(
    tmp: Path,
    robot_eps: int,
    robot_steps: int,
    robot_hw: tuple[int, int],
    human_clips: int,
    human_frames: int,
    human_hw: tuple[int, int],
) -> dict:
    rng = np.random.default_rng(0)
    reg_file = tmp / "registry.yaml"
    reg_file.write_text(REGISTRY)
    reg = load_registry([reg_file])
    store = EpisodeStore(str(tmp / "root"))
    h, w = robot_hw
    spec = reg.get("bench_robot")
    wr = EpisodeWriter(store, spec, "bench-robot")
    bg = _texture(rng, h, w)
    obj = _texture(rng, h // 4, w // 4)
    for e in range(robot_eps):
        t = np.arange(robot_steps) * 0.15 + e
        cx, cy = w / 2 + w / 4 * np.cos(t), h / 2 + h / 4 * np.sin(t)
        frames = np.empty((robot_steps, h, w, 3), np.uint8)
        for i in range(robot_steps):
            f = bg.copy()
            y0, x0 = int(cy[i] - h // 8), int(cx[i] - w // 8)
            f[y0 : y0 + h // 4, x0 : x0 + w // 4] = obj
            frames[i] = f
        xyz = np.stack([cx / w, cy / h, np.zeros(robot_steps)], 1)
        st = np.concatenate([xyz, np.zeros((robot_steps, 3)), np.ones((robot_steps, 1))], 1).astype(np.float32)
        ac = np.concatenate(
            [np.diff(xyz, axis=0, append=xyz[-1:]), np.zeros((robot_steps, 3)), np.ones((robot_steps, 1))], 1
        ).astype(np.float32)
        wr.add(
            RawEpisode(
                "bench_robot", f"ep{e}", f"mem://{e}", language="task", states=st, actions=ac, frames={"image": frames}
            )
        )
    store.commit_unit("bench_robot", "bench-robot", wr.episodes, wr.steps, [], {})
    hh, hw_ = human_hw
    hspec = reg.get("bench_human")
    hwr = EpisodeWriter(store, hspec, "bench-human")
    src = tmp / "src"
    for c in range(human_clips):
        a, b = _texture(rng, hh + 40, hw_ + 2 * human_frames), _texture(rng, hh + 40, hw_ + 2 * human_frames)
        top = [20 + int(3 * np.sin(i / 5)) for i in range(human_frames)]
        frames = np.stack(
            [
                (a if i < human_frames // 2 else b)[top[i] : top[i] + hh, 2 * i : 2 * i + hw_]
                for i in range(human_frames)
            ]
        )
        uri = str(src / f"clip{c}.mp4")
        video.encode_mp4(frames, uri, fps=30.0, crf=23)
        hwr.add(
            RawEpisode(
                "bench_human",
                f"clip{c}.mp4#0",
                uri,
                timestamps=np.arange(human_frames) / 30.0,
                fps=30.0,
                videos={"ego": VideoRef(uri, 0.0, None)},
            )
        )
    store.commit_unit("bench_human", "bench-human", hwr.episodes, hwr.steps, [], {})
    return dict(root=str(tmp / "root"), registry=str(reg_file), store=store, reg=reg)


def decode_only(ep: dict, analysis) -> int:
    """Decode-only in this thread: ``iter_frames`` + the scorer's ``downscale``, nothing else."""
    ref = F.video_ref(ep, analysis.camera)
    info = video.probe(ref["uri"], check_tail=False) if "hw" not in ep else None
    hw = ep.get("hw") or analysis_size(info.height, info.width, analysis.short_side)
    ep["hw"] = hw
    n = 0
    with video.iter_frames(ref["uri"], start_s=float(ref["start_s"]), end_s=ref["end_s"]) as it:
        for i, f in it:
            if i >= ep["num_steps"]:
                break
            downscale(f, hw)  # the same downscale the scorer does: decode-only = the frames it consumes
            n += 1
    return n


DECODE_AHEAD = 2  # batches the decoding thread may be ahead


class DecodeAhead:
    """A decode-only baseline variant, no longer the stage's path (the stage decoding in a thread of its own
    outlived its lease when the object store stopped answering): an episode's clip decoded in a thread,
    handed over as batches of frames already at the analysis size (``SCORE_BATCH`` each, at most
    ``DECODE_AHEAD`` batches waiting). A side effect, measured here: the full-size RGB
    frame of every step is allocated and freed in this thread's malloc arena; in the main thread glibc
    trims the heap after nearly every 640x480 frame, ~140 page faults per frame and ~30% more decoding CPU.

    Iterating yields the batches in order; then the error that ended decoding, if any, is raised in the
    iterating thread (every frame decoded before it has been handed over and is scored, as in a single
    thread). :meth:`close` stops the thread early (the consumer failed) and waits for it."""

    def __init__(self, ref: dict[str, Any], num_steps: int, short_side: int):
        self.native: tuple[int, int] | None = None  # (h, w) of the video, set before the first batch
        self._q: queue.Queue = queue.Queue(maxsize=DECODE_AHEAD)
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(ref, num_steps, short_side), name="quality-decode", daemon=True
        )
        self._thread.start()

    @classmethod
    def of_episode(cls, ep: dict[str, Any], analysis: Analysis) -> DecodeAhead:
        """The frames the scorer measures: the episode's first ``num_steps`` frames of ``analysis.camera``."""
        return cls(F.video_ref(ep, analysis.camera), int(ep["num_steps"]), analysis.short_side)

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, ref: dict[str, Any], num_steps: int, short_side: int) -> None:
        buf: list[np.ndarray] = []
        error: BaseException | None = None
        try:
            with video.iter_frames(ref["uri"], start_s=float(ref["start_s"]), end_s=ref["end_s"]) as stream:
                hw = None
                for i, frame in stream:
                    if i >= num_steps:
                        break
                    if hw is None:
                        self.native = (int(frame.shape[0]), int(frame.shape[1]))
                        hw = analysis_size(frame.shape[0], frame.shape[1], short_side)
                    buf.append(downscale(frame, hw))
                    if len(buf) == SCORE_BATCH:
                        if not self._put(buf):
                            return
                        buf = []
        except BaseException as exc:  # handed to the scoring thread, which raises it
            error = exc
        if buf and not self._put(buf):  # frames decoded before an error are scored too
            return
        self._put(_Ended(error))

    def __iter__(self) -> Iterator[list[np.ndarray]]:
        while True:
            item = self._q.get()
            if isinstance(item, _Ended):
                if item.error is not None:
                    raise item.error
                return
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


@dataclass(frozen=True)
class _Ended:
    error: BaseException | None


def decode_reader(ep: dict, analysis) -> int:
    """Decode-only through the stage's own reader (:class:`DecodeAhead`: the same
    decoding and downscale in a thread of its own), every batch taken and dropped unscored."""
    feed = DecodeAhead.of_episode(ep, analysis)
    n = 0
    try:
        for batch in feed:
            n += len(batch)
    finally:
        feed.close()
    return n


def _analysis(cfg: QualityConfig, ds: str, kind: str, overrides: list[str]) -> Analysis:
    analysis = cfg.resolve(ds, kind).analysis
    if not overrides:
        return analysis
    over = {k: yaml.safe_load(v) for k, v in (a.split("=", 1) for a in overrides)}
    return type(analysis).model_validate({**analysis.model_dump(), **over})


def bench_dataset(b: dict, ds: str, cfg: QualityConfig, args: argparse.Namespace) -> dict:
    """Decode-only vs scored frames/s of one dataset's episodes, best of ``args.repeat`` rounds."""
    spec = b["reg"].get(ds)
    analysis = _analysis(cfg, ds, spec.kind, args.analysis)
    eps = b["store"].episodes(ds).to_pylist()
    plan = plan_dataset(b["root"], spec, cfg, per_unit=32)
    lowdim = {}
    for iu in sorted({e["ingest_unit"] for e in eps}):
        lowdim.update(read_lowdim(plan.steps.get(iu, []), [e["episode_id"] for e in eps if e["has_state"]]))
    for e in eps:  # warm-up: file cache, imports (scipy for phash, scenedetect), decoder init
        decode_only(e, analysis)
        decode_reader(e, analysis)
    measure_episode(eps[0], analysis, lowdim.get(eps[0]["episode_id"], (None, None)))
    best = dict(plain=[0.0, 0.0], reader=[0.0, 0.0], scored=[0.0, 0.0])  # frames/s: wall, per CPU-second
    frames = 0
    for _ in range(args.repeat):
        spent = {k: [0.0, 0.0] for k in best}
        frames = 0
        for e in eps:  # alternate per episode so machine noise hits all three alike
            for k in best:
                t, c = time.perf_counter(), time.process_time()
                if k == "plain":
                    frames += decode_only(e, analysis)
                elif k == "reader":
                    decode_reader(e, analysis)
                else:
                    rec = measure_episode(e, analysis, lowdim.get(e["episode_id"], (None, None)))
                    assert rec["error"] is None, rec["error"]
                spent[k][0] += time.perf_counter() - t
                spent[k][1] += time.process_time() - c
        for k, (wall, cpu) in spent.items():
            best[k] = [max(best[k][0], frames / wall), max(best[k][1], frames / cpu)]
    # decode-only = the faster of the two ways to decode the same frames (per measure): the baseline is
    # never the slower one, whichever a machine (or its malloc) favours
    best_dec, best_cdec = max(best["plain"][0], best["reader"][0]), max(best["plain"][1], best["reader"][1])
    best_sc, best_csc = best["scored"]
    size = args.robot_size if ds == "bench_robot" else args.human_size
    return dict(
        episodes=len(eps),
        frames=frames,
        size=list(size),
        analysis_short_side=analysis.short_side,
        cuts=analysis.detect_cuts,
        decode_fps=round(best_dec, 1),
        scored_fps=round(best_sc, 1),
        ratio=round(best_sc / best_dec, 3),
        decode_fps_per_cpu_s=round(best_cdec, 1),
        scored_fps_per_cpu_s=round(best_csc, 1),
        cpu_ratio=round(best_csc / best_cdec, 3),
        decode_plain_fps=round(best["plain"][0], 1),
        decode_reader_fps=round(best["reader"][0], 1),
        decode_plain_fps_per_cpu_s=round(best["plain"][1], 1),
        decode_reader_fps_per_cpu_s=round(best["reader"][1], 1),
    )


def _all(results: dict) -> dict:
    tot_frames = sum(r["frames"] for r in results.values())
    dec_s = sum(r["frames"] / r["decode_fps"] for r in results.values())
    sc_s = sum(r["frames"] / r["scored_fps"] for r in results.values())
    cdec_s = sum(r["frames"] / r["decode_fps_per_cpu_s"] for r in results.values())
    csc_s = sum(r["frames"] / r["scored_fps_per_cpu_s"] for r in results.values())
    return dict(
        frames=tot_frames,
        decode_fps=round(tot_frames / dec_s, 1),
        scored_fps=round(tot_frames / sc_s, 1),
        ratio=round(dec_s / sc_s, 3),
        decode_fps_per_cpu_s=round(tot_frames / cdec_s, 1),
        scored_fps_per_cpu_s=round(tot_frames / csc_s, 1),
        cpu_ratio=round(cdec_s / csc_s, 3),
    )


def run_stage(b: dict, workdir: str, frames: int) -> dict:
    """The whole quality stage under Ray on the store (both passes, units of 4 episodes)."""
    ctx = RunContext(workdir=workdir, registry_files=(b["registry"],), quiet=True)
    ctx.ensure_ray()
    t = time.perf_counter()
    res = QualityStage().run(QualityStageConfig(root=b["root"], episodes_per_unit=4), ctx)
    wall = time.perf_counter() - t
    return dict(
        wall_s=round(wall, 2),
        episodes=res.count_in,
        decisions=res.details["decisions"],
        frames_per_s_end_to_end=round(frames / wall, 1),
        measure_frames_per_s=round(res.throughput or 0, 1),
    )


def _print(results: dict) -> None:
    print(
        f"{'dataset':<12} {'frames':>7} {'size':>9} {'decode fr/s':>12} {'scored fr/s':>12} {'ratio':>6}"
        f" {'decode fr/cpu-s':>16} {'scored fr/cpu-s':>16} {'cpu ratio':>9}"
    )
    for ds in ("bench_robot", "bench_human", "all"):
        r = results[ds]
        size = "x".join(map(str, r.get("size", []))) or "-"
        print(
            f"{ds:<12} {r['frames']:>7} {size:>9} {r['decode_fps']:>12} {r['scored_fps']:>12} {r['ratio']:>6}"
            f" {r['decode_fps_per_cpu_s']:>16} {r['scored_fps_per_cpu_s']:>16} {r['cpu_ratio']:>9}"
        )
    print(
        f"ratio scored/decode-only (all files, wall clock): {results['all']['ratio']}  (goal >= 0.8); "
        f"per CPU-second: {results['all']['cpu_ratio']}"
    )
    for ds in ("bench_robot", "bench_human"):
        r = results[ds]
        print(
            f"{ds}: decode-only fr/s in this thread {r['decode_plain_fps']}"
            f" ({r['decode_plain_fps_per_cpu_s']} per CPU-s), through a reader thread"
            f" {r['decode_reader_fps']} ({r['decode_reader_fps_per_cpu_s']} per CPU-s)"
        )
    if "stage" in results:
        print("stage under Ray:", json.dumps(results["stage"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot-episodes", type=int, default=12)
    ap.add_argument("--robot-steps", type=int, default=120)
    ap.add_argument("--robot-size", type=int, nargs=2, default=[256, 320], metavar=("H", "W"))
    ap.add_argument("--human-clips", type=int, default=3)
    ap.add_argument("--human-frames", type=int, default=240)
    ap.add_argument("--human-size", type=int, nargs=2, default=[480, 640], metavar=("H", "W"))
    ap.add_argument("--repeat", type=int, default=3, help="rounds; best round is reported")
    ap.add_argument("--stage", action="store_true", help="also run the quality stage under Ray")
    ap.add_argument(
        "--json", metavar="PATH", default=None, help="also write the report here (benchmarks/report.py's shape)"
    )
    ap.add_argument(
        "--analysis",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an analysis setting for both datasets (e.g. cut_every=2, cut_detector=content)",
    )
    args = ap.parse_args()
    cv2.setNumThreads(1)  # as the stage's tasks do (pipeline.quality.scan.MeasureWork); same for both paths
    with tempfile.TemporaryDirectory(prefix="villax-bench-quality-") as d:
        t0 = time.perf_counter()
        b = build(
            Path(d),
            args.robot_episodes,
            args.robot_steps,
            tuple(args.robot_size),
            args.human_clips,
            args.human_frames,
            tuple(args.human_size),
        )
        build_s = time.perf_counter() - t0
        cfg = load_config()
        results = {ds: bench_dataset(b, ds, cfg, args) for ds in ("bench_robot", "bench_human")}
        results["all"] = _all(results)
        if args.stage:
            results["stage"] = run_stage(b, d, results["all"]["frames"])
        results["build_s"] = round(build_s, 1)
    _print(results)
    write_json(
        args.json,
        "quality",
        {"scored_over_decode": results["all"]["ratio"], "scored_over_decode_cpu": results["all"]["cpu_ratio"]},
        {"scored_over_decode": 0.8},
        details=results,
    )


if __name__ == "__main__":
    main()
