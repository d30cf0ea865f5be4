"""Tiny episode stores with known answers, written exactly as ingest writes them (EpisodeWriter + commit_unit).

Robot dataset ``q_robot`` (10 Hz, 64x80, one fixed camera, requires language), 40 steps each:
  clean      a textured object circling over a static scene; actions = its motion  -> keep whole
  static     the same, but steps [15, 27) frozen (same frame) with zero actions     -> trim to [0,15) + [27,40)
  blurred    a Gaussian-blurred copy of ``clean`` (same actions and states)          -> drop: blur (and duplicate)
  nan_state  another trajectory with NaN in the state of step 9 (bypassing ingest)   -> drop: nonfinite_lowdim
  no_lang    another trajectory with empty language                                 -> drop: missing_language
Human dataset ``q_human`` (15 fps, 120x160, clips of source MP4s), 60 frames each:
  pan        a smooth camera pan                                                    -> keep whole
  cut        pan over scene A for 30 frames, then a hard cut to scene B             -> split [0,30) + [30,60)
  orig / exact / reenc   one clip, a byte copy of its file, and a re-encode at crf 38 -> two found as duplicates
  dark       a nearly black clip                                                    -> drop: dark
  shaky      a pan with +-16 px random jitter per frame                              -> drop: shake
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from pipeline import video
from pipeline.ingest.base import RawEpisode, VideoRef
from pipeline.ingest.writer import EpisodeWriter
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore, episode_id_for

REGISTRY = """
datasets:
  - {dataset_id: q_robot, index: 9701, kind: robot, source_format: rlds, control_hz: 10, embodiment: test_arm,
     cameras: [image], requires_language: true}
  - {dataset_id: q_human, index: 9702, kind: human, source_format: video_manifest, control_hz: 15, embodiment: human,
     cameras: [ego]}
"""

N_ROBOT, N_HUMAN = 40, 60
STATIC = (15, 27)
CUT = 30


def texture(seed: int, h: int, w: int, sigma: float = 1.2, octaves: bool = False) -> np.ndarray:
    """Random RGB texture; ``octaves``: natural-image-like (large blobs plus fine detail)."""
    rng = np.random.default_rng(seed)
    if octaves:
        acc = np.zeros((h, w, 3), np.float32)
        for s, wt in ((12.0, 1.0), (4.0, 0.5), (1.0, 0.2)):
            acc += wt * cv2.GaussianBlur(rng.standard_normal((h, w, 3)).astype(np.float32), (0, 0), s) * s
        x = acc
    else:
        x = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), sigma).astype(np.float32)
    x = cv2.normalize(x, None, 0, 255, cv2.NORM_MINMAX)
    return x.astype(np.uint8)


def circle_path(n: int, phase: float = 0.0, radius: float = 14.0, speed: float = 0.25) -> np.ndarray:
    t = np.arange(n) * speed + phase
    return np.stack([40 + radius * np.cos(t), 32 + radius * np.sin(t) * 0.6], axis=1)  # (x, y) px


def robot_frames(path: np.ndarray, bg: np.ndarray, obj: np.ndarray) -> np.ndarray:
    out = np.empty((len(path),) + bg.shape, np.uint8)
    oh, ow = obj.shape[:2]
    for i, (x, y) in enumerate(path):
        f = bg.copy()
        x0 = min(max(int(round(x - ow / 2)), 0), bg.shape[1] - ow)
        y0 = min(max(int(round(y - oh / 2)), 0), bg.shape[0] - oh)
        f[y0 : y0 + oh, x0 : x0 + ow] = obj
        out[i] = f
    return out


def robot_lowdim(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """states [T, 7] (x, y, z, r, p, y, gripper), actions [T, 7] (delta of the next step, gripper)."""
    n = len(path)
    xyz = np.concatenate([path / 100.0, np.zeros((n, 1))], axis=1)
    states = np.concatenate([xyz, np.zeros((n, 3)), np.ones((n, 1))], axis=1).astype(np.float32)
    d = np.diff(xyz, axis=0, append=xyz[-1:] + (xyz[-1:] - xyz[-2:-1]))
    actions = np.concatenate([d, np.zeros((n, 3)), np.ones((n, 1))], axis=1).astype(np.float32)
    return states, actions


def human_pan(
    tex: np.ndarray, n: int, h: int = 120, w: int = 160, speed: float = 2.0, jitter: float = 0.0, seed: int = 0
) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        x = int(round(20 + speed * i + (rng.uniform(-jitter, jitter) if jitter else 0)))
        y = int(round(20 + (rng.uniform(-jitter, jitter) if jitter else 0)))
        out[i] = tex[y : y + h, x : x + w]
    return out


def build_store(tmp: Path, root: str | None = None) -> dict:
    """Write both datasets under ``root`` (default ``tmp/root``; a URI such as ``s3://...`` works too: the
    source videos stay in ``tmp`` and ingest's writer copies them under the root); returns root,
    registry file and source_key -> episode_id."""
    tmp = Path(tmp)
    reg_file = tmp / "registry.yaml"
    reg_file.write_text(REGISTRY)
    reg = load_registry([reg_file])
    root = root or str(tmp / "root")
    store = EpisodeStore(root)

    # --- robot
    spec = reg.get("q_robot")
    bg, obj = texture(1, 64, 80), texture(2, 20, 20, sigma=0.8)
    w = EpisodeWriter(store, spec, "robot-unit-0")
    clean_path = circle_path(N_ROBOT)
    clean = robot_frames(clean_path, bg, obj)
    st, ac = robot_lowdim(clean_path)
    w.add(
        RawEpisode(
            "q_robot",
            "clean",
            "mem://clean",
            language="stack the block",
            states=st,
            actions=ac,
            frames={"image": clean},
        )
    )
    s, e = STATIC
    p = circle_path(N_ROBOT, phase=1.0)
    sp = np.concatenate([p[:s], np.repeat(p[s : s + 1], e - s, axis=0), p[s + 1 : s + 1 + N_ROBOT - e]])
    st2, ac2 = robot_lowdim(sp)
    ac2[s:e, :6] = 0.0
    w.add(
        RawEpisode(
            "q_robot",
            "static",
            "mem://static",
            language="stack the block",
            states=st2,
            actions=ac2,
            frames={"image": robot_frames(sp, bg, obj)},
        )
    )
    blurred = np.stack([cv2.GaussianBlur(f, (0, 0), 2.5) for f in clean])
    w.add(
        RawEpisode(
            "q_robot",
            "blurred",
            "mem://blurred",
            language="stack the block",
            states=st,
            actions=ac,
            frames={"image": blurred},
        )
    )
    st3, ac3 = robot_lowdim(circle_path(N_ROBOT, 3.0))
    w.add(
        RawEpisode(
            "q_robot",
            "no_lang",
            "mem://no_lang",
            language="",
            states=st3,
            actions=ac3,
            frames={"image": robot_frames(circle_path(N_ROBOT, 3.0), bg, obj)},
        )
    )
    store.commit_unit("q_robot", "robot-unit-0", w.episodes, w.steps, [], {"test": True})
    # NaN states cannot pass ingest's check: write that episode's steps by hand (a second unit)
    w2 = EpisodeWriter(store, spec, "robot-unit-1")
    pn = circle_path(N_ROBOT, 2.0)
    stn, acn = robot_lowdim(pn)
    eid_nan = w2.add(
        RawEpisode(
            "q_robot",
            "nan_state",
            "mem://nan",
            language="stack the block",
            states=stn,
            actions=acn,
            frames={"image": robot_frames(pn, bg, obj)},
        )
    )
    for row in w2.steps:
        if row["episode_id"] == eid_nan and row["step_index"] == 9:
            row["state"] = [float("nan")] + row["state"][1:]
    store.commit_unit("q_robot", "robot-unit-1", w2.episodes, w2.steps, [], {"test": True})

    # --- human: source videos + clips referencing them
    hspec = reg.get("q_human")
    src = tmp / "human_src"
    src.mkdir(parents=True, exist_ok=True)
    fps = 15.0
    clips = {
        "pan": human_pan(texture(10, 160, 320, octaves=True), N_HUMAN),
        "cut": np.concatenate(
            [
                human_pan(texture(11, 160, 320, octaves=True), CUT),
                human_pan(texture(12, 160, 320, octaves=True), N_HUMAN - CUT),
            ]
        ),
        "orig": human_pan(texture(13, 160, 320, octaves=True), N_HUMAN, speed=1.0),
        "dark": (human_pan(texture(14, 160, 320, octaves=True), N_HUMAN).astype(np.float32) * 0.06).astype(np.uint8),
        "shaky": human_pan(texture(15, 160, 320, octaves=True), N_HUMAN, jitter=16.0, seed=3),
    }
    for name, frames in clips.items():
        video.encode_mp4(frames, str(src / f"{name}.mp4"), fps=fps)
    shutil.copy(src / "orig.mp4", src / "exact.mp4")
    decoded = video.read_frames(str(src / "orig.mp4")).frames
    video.encode_mp4(decoded, str(src / "reenc.mp4"), fps=fps, crf=38)
    hw = EpisodeWriter(store, hspec, "human-unit-0")
    for name in ("pan", "cut", "orig", "exact", "reenc", "dark", "shaky"):
        hw.add(
            RawEpisode(
                "q_human",
                f"{name}.mp4#0",
                str(src / f"{name}.mp4"),
                language="",
                timestamps=np.arange(N_HUMAN) / fps,
                fps=fps,
                videos={"ego": VideoRef(str(src / f"{name}.mp4"), 0.0, None)},
            )
        )
    store.commit_unit("q_human", "human-unit-0", hw.episodes, hw.steps, [], {"test": True})
    ids = {k: episode_id_for("q_robot", k) for k in ("clean", "static", "blurred", "nan_state", "no_lang")}
    ids.update(
        {k: episode_id_for("q_human", f"{k}.mp4#0") for k in ("pan", "cut", "orig", "exact", "reenc", "dark", "shaky")}
    )
    return dict(root=root, registry=str(reg_file), ids=ids)
