"""Video decoders for the labelling decode path: PyAV (as the project uses it) vs decord vs torchcodec.

    .venv/bin/python benchmarks/decoders.py                          # 6 rounds (8 took ~8 min at load 20)
    .venv/bin/python benchmarks/decoders.py --rounds 7 --json out.json
    .venv/bin/python benchmarks/decoders.py --torchcodec-cuda-stubs   # see "torchcodec" below

Clips: ``pipeline.video.encode_mp4`` (the store's encoder: H.264 yuv420p, crf 18, gop = 1 s, no
B-frames) of the labelling tests' synthetic frames (``tests/pipeline/labeling/factory.py`` ``frames()``:
a blurred noise texture panning diagonally plus a moving block), 150 frames at 30 fps, at 128x160 and
480x640. Strides 1 and 3: every frame, or every 3rd frame (K = 3), is needed, as
``pipeline/labeling/decode.py`` streams an episode's clip once and keeps every K-th frame.

What is timed: one "episode" = open the file, decode, and hand over each needed frame as a uint8
[H, W, 3] RGB numpy array (what ``resize_frame`` consumes); the model resize is the same for every
decoder and is not timed. Methods:

* ``pyav_project``: ``pipeline.video.iter_frames(path, every=K)`` -- the project's path (PyAV,
  ``thread_type="AUTO"``, RGB conversion of the kept frames only);
* ``pyav_slice`` / ``pyav_frame`` / ``pyav_1thread``: the same loop on raw PyAV with PyAV's default
  threading (SLICE, auto count), ``thread_type="FRAME"``, and one thread (``thread_count=1``);
* ``decord_batch``: ``VideoReader.get_batch`` of the needed indices in chunks of 32 (as
  ``pipeline/video/decode.py`` ``_read_decord`` does); ``decord_seq``: ``next()`` for each needed
  frame and ``skip_frames`` over the rest (decord's default threads);
* ``torchcodec_at``: ``VideoDecoder(..., dimension_order="NHWC").get_frames_at(indices)``
  (``num_ffmpeg_threads=1``, its default; seek_mode "exact", so the open scans the file);
  ``torchcodec_at_auto``: the same with ``num_ffmpeg_threads=0`` (FFmpeg chooses);
  ``torchcodec_range``: ``get_frames_in_range(0, n, K)``; ``torchcodec_iter``: ``get_frame_at(i)``
  one needed frame at a time in order (streaming, like ``iter_frames``). CPU only: CUDA (NVDEC)
  decode is not measurable on a machine without a GPU and is reported as such.

Rounds are interleaved (round r runs every method on every clip, in a rotated order); the first
round only collects frames for the pixel check and is not timed; each figure is the best of the
others, because the machine is shared: wall seconds (``time.perf_counter``) and CPU seconds of the
whole process, all threads (``time.process_time``), each minimised separately.
"frames/s" = needed frames / wall s; "frames/CPU-s" = needed frames / CPU s.

Pixels: each method's frames are compared with ``pyav_project``'s (the frames ``model.idm`` labels
are computed from): max and mean abs difference and the fraction of differing values, at full
resolution and after ``villax_models.lam.preprocess.resize`` to ``--res`` (the model's input).

Import cost: ``import X`` in a fresh interpreter that has already imported torch and numpy (the
labelling worker has), best of 3, wall and CPU seconds, and the RSS it adds.

torchcodec: the PyPI wheels for Linux x86-64 (1.0.0 is ``+cu132``) are CUDA builds: their libraries
need ``libtorch_cuda.so``, ``libc10_cuda.so``, ``libcudart.so.13`` and ``libnvrtc.so.13``, which a
CPU-only torch does not have, so ``import torchcodec`` fails here; the CPU-only wheels are on the
PyTorch package index only. ``--torchcodec-cuda-stubs`` compiles (with ``cc``) and preloads empty
stand-ins for those four libraries so the CPU decode path can be measured; CUDA code is never run.
A measurement device only: nothing in the pipeline may rely on it. It also needs FFmpeg 4-8
shared libraries (Debian bookworm: ``apt-get install libavcodec59 libavformat59 libavutil57
libswscale6 libswresample4 libavdevice59 libavfilter8``, FFmpeg 5.1). Without torchcodec the
benchmark measures the other decoders and says why torchcodec was skipped.

Measured (2-core shared machine, load 16-23, ``--rounds 8 --torchcodec-cuda-stubs``, two runs; the
absolute rates moved ~30 % between runs, the per-CPU-s ratios by <= 0.14, the wall ratios by up to 0.85,
so read the CPU figures): frames per CPU-s, run 1 / run 2

    clip     K  pyav_project  pyav_slice   pyav_1thread  decord_batch  torchcodec_at  torchcodec_iter
    128x160  1  9061 / 5665  10433 / 6911  9949 / 6992   6975 / 4648  11711 / 8090   11600 / 7861
    128x160  3  2991 / 2096   4132 / 2830  4411 / 2774   2588 / 1524   4313 / 2890    4480 / 2877
    480x640  1  1177 /  775   1281 /  862  1285 /  845    891 /  593    920 /  599    1281 /  841
    480x640  3   446 /  286    480 /  324   481 /  308    347 /  233    488 /  320     490 /  321

Every method gave pixels identical to ``pyav_project`` (max abs difference 0, at full size and at
224 px). torchcodec beats the project's path by 1.3-1.4x per CPU-s only on 128x160 clips, and most of
that is PyAV's ``thread_type="AUTO"`` (frame threads) costing CPU on tiny frames: against PyAV with
its default slice threads or one thread it is 1.12-1.18x at K = 1 and 0.98-1.04x at K = 3; at
480x640 it is 1.09-1.12x the project's path (``torchcodec_iter`` at K = 1, ``torchcodec_at`` at
K = 3) and equal to PyAV's slice / one-thread figures (``get_frames_at``/``get_frames_in_range`` of
all 150 frames: 0.77x, the 138 MB output batch).
decord is 0.7-0.9x everywhere. Import after torch: av 0.06-0.09 s, decord 0.02 s, torchcodec
0.25-0.44 s wall (0.16-0.27 CPU-s, +43 MiB RSS).

``--json PATH`` writes ``benchmarks/report.py``'s shape: ratios ``{torchcodec,decord}_over_pyav_<clip>_s<K>_
{cpu,wall}`` (frames/CPU-s or frames/s of ``torchcodec_at`` / ``decord_batch`` over ``pyav_project``),
informative only (no goals); every method's figures, the pixel differences and the import costs in
``details``.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import av  # noqa: E402  (before decord, always: see pipeline/video/decode.py _decord())
import torch  # noqa: E402

from benchmarks.report import write_json  # noqa: E402
from pipeline import video  # noqa: E402
from tests.pipeline.labeling.factory import frames as test_frames  # noqa: E402
from villax_models.lam.preprocess import resize  # noqa: E402

CLIPS = {"128x160": (128, 160), "480x640": (480, 640)}
STRIDES = (1, 3)
N_FRAMES = 150
FPS = 30.0
DECORD_CHUNK = 32

# Symbols the torchcodec 1.0.0+cu132 libraries take from the CUDA runtime / libtorch_cuda (found with
# ``ldd -r`` against a CPU-only torch). Stand-ins: registration calls succeed, everything else is never
# reached on the CPU path (and would return 0 / "cuda stub" if it were).
_STUB_C = r"""
static void* fatbin[16];
void** __cudaRegisterFatBinary(void* p) { (void)p; return fatbin; }
const char* cudaGetErrorString(int e) { (void)e; return "cuda stub"; }
"""
_STUB_ZERO = (
    "__cudaGetKernel __cudaLaunchKernel __cudaPopCallConfiguration __cudaPushCallConfiguration "
    "__cudaRegisterFatBinaryEnd __cudaRegisterFunction __cudaRegisterVar __cudaUnregisterFatBinary "
    "aoti_torch_get_current_cuda_stream cudaEventCreateWithFlags cudaEventDestroy cudaEventRecord "
    "cudaEventSynchronize cudaFree cudaGetDevice cudaMemcpy2DAsync cudaMemcpyAsync cudaSetDevice "
    "cudaStreamSynchronize cudaStreamWaitEvent"
).split()
_STUB_LIBS = ("libcudart.so.13", "libnvrtc.so.13", "libc10_cuda.so", "libtorch_cuda.so")


def build_cuda_stubs(folder: str) -> list[str]:
    """Compile the stand-in CUDA libraries into ``folder``; returns their paths (libcudart first)."""
    src = Path(folder, "cudastub.c")
    src.write_text(_STUB_C + "".join(f"long {s}(void) {{ return 0; }}\n" for s in _STUB_ZERO))
    Path(folder, "v.map").write_text("libcudart.so.13 { global: *; };\n")  # torchcodec asks for cuda*@libcudart.so.13
    empty = Path(folder, "empty.c")
    empty.write_text("int torchcodec_cpu_stub;\n")
    paths = []
    for lib in _STUB_LIBS:
        out = str(Path(folder, lib))
        if lib == "libcudart.so.13":
            args = [str(src), f"-Wl,--version-script={folder}/v.map"]
        else:
            args = [str(empty)]
        subprocess.run(["cc", "-shared", "-fPIC", "-O1", *args, "-o", out, f"-Wl,-soname,{lib}"], check=True)
        paths.append(out)
    return paths


def preload(paths: list[str]) -> None:
    """Load the stand-ins globally: the loader then matches torchcodec's NEEDED entries by soname."""
    for p in paths:
        ctypes.CDLL(p, mode=ctypes.RTLD_GLOBAL)


def load_torchcodec(stub_paths: list[str] | None):
    """(VideoDecoder class or None, why not, version, FFmpeg major version it bound)."""
    try:
        import decord  # noqa: F401  (the project's import order: av, decord, then anything else)

        if stub_paths:
            preload(stub_paths)
        import torchcodec
        from torchcodec._core import ops
        from torchcodec.decoders import VideoDecoder
    except Exception as exc:  # OSError: a library it links cannot be loaded; ImportError: not installed
        cause = exc.__cause__ or exc
        return None, f"{type(exc).__name__}: {str(exc)[:200]} (cause: {str(cause)[:200]})", None, None
    return VideoDecoder, None, torchcodec.__version__, getattr(ops, "ffmpeg_major_version", None)


# ---------------------------------------------------------------------------------------------- methods


def _pyav(path: str, every: int, thread_type: str | None, thread_count: int | None) -> Iterator[np.ndarray]:
    container = av.open(path)
    try:
        stream = container.streams.video[0]
        if thread_type:
            stream.thread_type = thread_type
        if thread_count is not None:
            stream.thread_count = thread_count
        for i, frame in enumerate(container.decode(stream)):
            if i % every == 0:
                yield frame.to_ndarray(format="rgb24")
    finally:
        container.close()


def pyav_project(path: str, n: int, every: int) -> Iterator[np.ndarray]:
    with video.iter_frames(path, every=every) as stream:
        for _, f in stream:
            yield f


def decord_batch(path: str, n: int, every: int) -> Iterator[np.ndarray]:
    import decord

    vr = decord.VideoReader(path, ctx=decord.cpu(0))
    idx = list(range(0, n, every))
    for i in range(0, len(idx), DECORD_CHUNK):
        yield from vr.get_batch(idx[i : i + DECORD_CHUNK]).asnumpy()
    del vr


def decord_seq(path: str, n: int, every: int) -> Iterator[np.ndarray]:
    import decord

    vr = decord.VideoReader(path, ctx=decord.cpu(0))
    for i in range(0, n, every):
        yield vr.next().asnumpy()
        if every > 1 and i + every < n:
            vr.skip_frames(every - 1)
    del vr


def make_methods(tc) -> dict[str, Callable[[str, int, int], Iterator[np.ndarray]]]:
    m: dict[str, Callable[[str, int, int], Iterator[np.ndarray]]] = {
        "pyav_project": pyav_project,
        "pyav_slice": lambda p, n, k: _pyav(p, k, None, None),
        "pyav_frame": lambda p, n, k: _pyav(p, k, "FRAME", None),
        "pyav_1thread": lambda p, n, k: _pyav(p, k, None, 1),
        "decord_batch": decord_batch,
        "decord_seq": decord_seq,
    }
    if tc is None:
        return m

    def tc_at(path, n, every, threads=1):
        dec = tc(path, dimension_order="NHWC", num_ffmpeg_threads=threads, device="cpu")
        yield from dec.get_frames_at(list(range(0, n, every))).data.numpy()

    def tc_range(path, n, every):
        dec = tc(path, dimension_order="NHWC", device="cpu")
        yield from dec.get_frames_in_range(0, n, every).data.numpy()

    def tc_iter(path, n, every):
        dec = tc(path, dimension_order="NHWC", device="cpu")
        for i in range(0, n, every):
            yield dec.get_frame_at(i).data.numpy()

    m["torchcodec_at"] = tc_at
    m["torchcodec_at_auto"] = lambda p, n, k: tc_at(p, n, k, threads=0)
    m["torchcodec_range"] = tc_range
    m["torchcodec_iter"] = tc_iter
    return m


# -------------------------------------------------------------------------------------------- measuring


def run_once(fn, path: str, n: int, every: int, keep: bool) -> tuple[float, float, int, list[np.ndarray]]:
    kept: list[np.ndarray] = []
    count = 0
    c0, t0 = time.process_time(), time.perf_counter()
    for f in fn(path, n, every):
        count += 1
        if keep:
            kept.append(np.array(f, copy=True))
    return time.perf_counter() - t0, time.process_time() - c0, count, kept


def pixel_diff(ref: list[np.ndarray], got: list[np.ndarray], res: int) -> dict:
    if len(ref) != len(got):
        return {"error": f"{len(got)} frames, the reference {len(ref)}"}
    a, b = np.stack(ref).astype(np.int16), np.stack(got).astype(np.int16)
    if a.shape != b.shape:
        return {"error": f"shape {b.shape}, the reference {a.shape}"}
    d = np.abs(a - b)
    ra = resize(torch.from_numpy(np.stack(ref)).permute(0, 3, 1, 2), res).to(torch.int16)
    rb = resize(torch.from_numpy(np.stack(got)).permute(0, 3, 1, 2), res).to(torch.int16)
    dr = (ra - rb).abs()
    return {
        "max_abs": int(d.max()),
        "mean_abs": round(float(d.mean()), 4),
        "frac_differ": round(float((d > 0).mean()), 4),
        "max_abs_at_res": int(dr.max()),
        "mean_abs_at_res": round(float(dr.float().mean()), 4),
    }


def import_cost(module: str, stub_paths: list[str] | None, tries: int = 3) -> dict:
    """Best of ``tries`` fresh interpreters: wall/CPU s and RSS (MiB) that ``import module`` adds after torch."""
    pre = f"import ctypes\nfor p in {stub_paths!r}: ctypes.CDLL(p, mode=ctypes.RTLD_GLOBAL)\n" if stub_paths else ""
    code = (
        "import time, numpy, torch, av\n"
        + ("import decord\n" if module == "torchcodec" else "")
        + pre
        + "def rss(): return int(open('/proc/self/statm').read().split()[1]) * 4096 / 2**20\n"
        + "r0 = rss()\n"
        + "c0, t0 = time.process_time(), time.perf_counter()\n"
        + (f"import {module}\n" if module != "torchcodec" else "import torchcodec.decoders\n")
        + "print(time.perf_counter() - t0, time.process_time() - c0,"
        + " rss() - r0)\n"
    )
    if module == "av":  # av is in the preamble (the labelling worker imports it anyway): time it first instead
        code = code.replace("import time, numpy, torch, av\n", "import time, numpy, torch\n")
    best = None
    for _ in range(tries):
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if p.returncode != 0:
            return {"error": (p.stderr.strip().splitlines() or ["?"])[-1][:300]}
        wall, cpu, rss = map(float, p.stdout.split())
        if best is None or wall < best["wall_s"]:
            best = {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "rss_mib": round(rss, 1)}
    return best


def make_clips(folder: str) -> dict[str, str]:
    out = {}
    for name, (h, w) in CLIPS.items():
        path = os.path.join(folder, f"clip_{name}.mp4")
        video.encode_mp4(test_frames(7, N_FRAMES, h, w), path, fps=FPS)
        out[name] = path
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=6, help="interleaved rounds (the first checks pixels, untimed)")
    ap.add_argument("--res", type=int, default=224, help="model resolution for the resized-pixel comparison")
    ap.add_argument("--methods", default=None, help="comma-separated subset of the methods")
    ap.add_argument(
        "--torchcodec-cuda-stubs",
        action="store_true",
        help="preload stand-ins for the CUDA libraries the PyPI torchcodec wheel links (measurement only)",
    )
    ap.add_argument("--json", default=None, help="write the report here (benchmarks/report.py shape)")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_decoders_") as tmp:
        stubs = build_cuda_stubs(tmp) if args.torchcodec_cuda_stubs else None
        tc, tc_why, tc_version, tc_ffmpeg = load_torchcodec(stubs)
        methods = make_methods(tc)
        if args.methods:
            methods = {k: v for k, v in methods.items() if k in args.methods.split(",")}
        clips = make_clips(tmp)
        settings = [(c, k) for c in CLIPS for k in STRIDES]
        print(f"torch {torch.__version__}, av {av.__version__} (FFmpeg {av.ffmpeg_version_info})", flush=True)
        if tc is None:
            print(f"torchcodec: skipped ({tc_why})", flush=True)
        else:
            print(f"torchcodec {tc_version} (FFmpeg {tc_ffmpeg}.x shared libraries)", flush=True)
        print("torchcodec CUDA decode: not measurable here, no GPU", flush=True)

        best: dict[tuple[str, int, str], dict] = {}
        pixels: dict[str, dict] = {}
        names = list(methods)
        loads: list[float] = []
        for r in range(args.rounds):
            for si, (clip, k) in enumerate(settings):
                order = names[(r + si) % len(names) :] + names[: (r + si) % len(names)]
                ref = None
                if r == 0:
                    _, _, _, ref = run_once(pyav_project, clips[clip], N_FRAMES, k, keep=True)
                for name in order:
                    wall, cpu, count, kept = run_once(methods[name], clips[clip], N_FRAMES, k, keep=r == 0)
                    if r == 0:
                        pixels[f"{clip}_s{k}/{name}"] = pixel_diff(ref, kept, args.res)
                        kept.clear()
                        continue  # round 0 copies every frame for the comparison: not timed
                    b = best.setdefault((clip, k, name), {"frames": count, "wall_s": wall, "cpu_s": cpu, "runs": []})
                    b["wall_s"], b["cpu_s"] = min(b["wall_s"], wall), min(b["cpu_s"], cpu)
                    b["runs"].append([round(wall, 5), round(cpu, 5)])
            loads.append(round(os.getloadavg()[0], 1))
            print(f"round {r + 1}/{args.rounds} done (load {loads[-1]})", flush=True)

        imports = {m: import_cost(m, stubs) for m in ("av", "decord", "torchcodec")}

    rows, ratios = {}, {}
    hdr = f"{'clip':8} {'K':>2} {'method':19} {'frames':>6} {'wall ms':>8} {'CPU ms':>8} {'fr/s':>7} {'fr/CPU-s':>8}"
    hdr += "  max|d| (mean) full / at res"
    print("\n" + hdr)
    for clip, k in settings:
        for name in names:
            b = best.get((clip, k, name))
            if b is None:
                continue
            px = pixels[f"{clip}_s{k}/{name}"]
            fps_w, fps_c = b["frames"] / b["wall_s"], b["frames"] / b["cpu_s"]
            rows[f"{clip}_s{k}/{name}"] = dict(
                b,
                wall_s=round(b["wall_s"], 5),
                cpu_s=round(b["cpu_s"], 5),
                fps=round(fps_w, 1),
                fps_cpu=round(fps_c, 1),
            )
            pxs = px.get("error") or (
                f"{px['max_abs']} ({px['mean_abs']:.3f}) / {px['max_abs_at_res']} ({px['mean_abs_at_res']:.3f})"
            )
            print(
                f"{clip:8} {k:>2} {name:19} {b['frames']:>6} {b['wall_s'] * 1e3:>8.1f} {b['cpu_s'] * 1e3:>8.1f} "
                f"{fps_w:>7.0f} {fps_c:>8.0f}  {pxs}"
            )
        base = rows[f"{clip}_s{k}/pyav_project"]
        for lib, method in (("torchcodec", "torchcodec_at"), ("decord", "decord_batch")):
            row = rows.get(f"{clip}_s{k}/{method}")
            for unit, key in (("cpu", "fps_cpu"), ("wall", "fps")):
                ratios[f"{lib}_over_pyav_{clip}_s{k}_{unit}"] = None if row is None else row[key] / base[key]
    print("\nimport cost after torch (best of 3 fresh interpreters):")
    for m, c in imports.items():
        print(
            f"  {m:11} " + (c.get("error") or f"{c['wall_s']:.3f} s wall, {c['cpu_s']:.3f} s CPU, +{c['rss_mib']} MiB")
        )
    print("\nratios (frames per CPU-s or per s, over pyav_project):")
    for key, v in ratios.items():
        print(f"  {key:42} {'n/a' if v is None else f'{v:.2f}'}")
    details = dict(
        clips={c: dict(height=h, width=w, frames=N_FRAMES, fps=FPS) for c, (h, w) in CLIPS.items()},
        strides=list(STRIDES),
        rounds=args.rounds,
        timed_rounds=args.rounds - 1,
        load_1min_per_round=loads,
        methods=rows,
        pixels_vs_pyav_project=pixels,
        import_cost=imports,
        versions=dict(av=av.__version__, torch=torch.__version__, torchcodec=tc_version, torchcodec_ffmpeg=tc_ffmpeg),
        torchcodec_skipped=tc_why,
        torchcodec_cuda_stubs=bool(args.torchcodec_cuda_stubs),
        torchcodec_cuda="not measurable here, no GPU",
    )
    why = {"torchcodec": f"torchcodec not importable here ({tc_why})" if tc is None else "torchcodec_at not run"}
    pending = {k: why.get(k.split("_")[0], "decord_batch not run") for k, v in ratios.items() if v is None}
    return write_json(args.json, "decoders", ratios, goals={}, pending=pending, details=details)


if __name__ == "__main__":
    main()
