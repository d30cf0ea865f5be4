"""A tiny store for labelling tests, written exactly as ingest writes it (EpisodeWriter + commit_unit), with
kept segments written as the quality stage writes them (schema segment + ``_done.json``).

Datasets (registry below):
  lab_robot  10 Hz -> K = 3 (derived), 48x64 encoded frames (not the model's 32 px: the resize is exercised)
  lab_human  stride 2, 40x56 clips of one source MP4 (start_s > 0: clip timing is exercised)

Segments per robot episode: the whole episode, except ``split`` ([0, 13) + [16, 30)) and ``short``
([0, 3): one frame at K = 3, not eligible for phase 0). ``broken`` gets its MP4 overwritten with junk after
ingest (quarantined at labelling time).

``root`` may be a URI (``s3://...``): the store is then written there exactly as ingest writes it (videos
encoded locally and uploaded, the human source video byte-copied under the root), so the same episodes,
segments and frames exist locally and remotely.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from pipeline import storage, video
from pipeline.ingest.base import RawEpisode, VideoRef
from pipeline.ingest.writer import EpisodeWriter
from pipeline.quality.results import commit_result, write_done
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore
from villax_models.lam import LamConfig, LatentActionModel

REGISTRY = """
datasets:
  - {dataset_id: lab_robot, index: 9801, kind: robot, source_format: rlds, control_hz: 10, embodiment: test_arm,
     cameras: [image]}
  - {dataset_id: lab_human, index: 9802, kind: human, source_format: video_manifest, control_hz: 10, stride: 2,
     embodiment: human, cameras: [ego]}
"""


def frames(seed: int, n: int, h: int, w: int) -> np.ndarray:
    """A smooth texture panning diagonally plus a moving bright block: clear motion, compressible."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.integers(0, 256, (h + 2 * n + 8, w + 2 * n + 8, 3), dtype=np.uint8), (0, 0), 2.0)
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        f = tex[i : i + h, 2 * i : 2 * i + w].copy()
        y, x = (3 * i) % (h - 8), (5 * i + seed) % (w - 8)
        f[y : y + 8, x : x + 8] = (255, 220, 40)
        out[i] = f
    return out


def write_segments(root: str, dataset_id: str, rows: list[dict]) -> None:
    """Kept segments as the quality stage commits them: one decide unit (parts + marker), then ``_done.json``."""
    commit_result(root, dataset_id, "labeltest", scores=[], segments=rows)
    write_done(root, dataset_id, {"dataset_id": dataset_id, "test": True})


def build_store(
    tmp: Path,
    n_robot: int = 4,
    robot_steps: int = 30,
    human_clips: int = 2,
    broken: bool = True,
    short: bool = True,
    split: bool = True,
    units: int = 1,
    root: str | None = None,
) -> dict:
    """Returns dict(root, registry, ids: name -> episode_id, segments: dataset -> segment rows)."""
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    reg_file = tmp / "registry.yaml"
    reg_file.write_text(REGISTRY)
    reg = load_registry([reg_file])
    root = root or str(tmp / "root")
    store = EpisodeStore(root)
    ids: dict[str, str] = {}
    segs: dict[str, list[dict]] = {"lab_robot": [], "lab_human": []}

    names = [f"ep{i}" for i in range(n_robot)]
    if split:
        names.append("split")
    if short:
        names.append("short")
    if broken:
        names.append("broken")
    spec = reg.get("lab_robot")
    writers = [EpisodeWriter(store, spec, f"robot-unit-{k}") for k in range(units)]
    for i, name in enumerate(names):
        w = writers[i % units]
        n = robot_steps
        eid = w.add(RawEpisode("lab_robot", name, f"mem://{name}", frames={"image": frames(i, n, 48, 64)}))
        ids[name] = eid
        if name == "split":
            segs["lab_robot"] += [
                dict(
                    dataset_id="lab_robot", episode_id=eid, segment_index=0, start_step=0, end_step=13, reason="split"
                ),
                dict(
                    dataset_id="lab_robot", episode_id=eid, segment_index=1, start_step=16, end_step=n, reason="split"
                ),
            ]
        elif name == "short":
            segs["lab_robot"].append(
                dict(
                    dataset_id="lab_robot", episode_id=eid, segment_index=0, start_step=0, end_step=3, reason="trimmed"
                )
            )
        else:
            segs["lab_robot"].append(
                dict(dataset_id="lab_robot", episode_id=eid, segment_index=0, start_step=0, end_step=n, reason="whole")
            )
    for k, w in enumerate(writers):
        store.commit_unit("lab_robot", f"robot-unit-{k}", w.episodes, w.steps, [], {"test": True}, videos=w.videos)
    if broken:
        ep = next(e for w in writers for e in w.episodes if e["episode_id"] == ids["broken"])
        storage.write_bytes(ep["videos"][0]["uri"], b"\x00\x00\x00\x18ftypmp42" + b"junk" * 200)
    write_segments(root, "lab_robot", segs["lab_robot"])

    if human_clips:
        hspec = reg.get("lab_human")
        src = tmp / "human_src"
        src.mkdir(exist_ok=True)
        fps = 10.0
        per = 22
        video.encode_mp4(frames(99, per * human_clips + 5, 40, 56), str(src / "long.mp4"), fps=fps)
        hw = EpisodeWriter(store, hspec, "human-unit-0")
        for c in range(human_clips):
            s0 = 0.5 + c * per / fps
            key = f"long.mp4#{c}"
            eid = hw.add(
                RawEpisode(
                    "lab_human",
                    key,
                    str(src / "long.mp4"),
                    timestamps=np.arange(per) / fps,
                    fps=fps,
                    videos={"ego": VideoRef(str(src / "long.mp4"), s0, s0 + per / fps)},
                )
            )
            ids[f"clip{c}"] = eid
            segs["lab_human"].append(
                dict(
                    dataset_id="lab_human", episode_id=eid, segment_index=0, start_step=0, end_step=per, reason="whole"
                )
            )
        store.commit_unit(
            "lab_human", "human-unit-0", hw.episodes, hw.steps, [], {"test": True}, videos=[*hw.videos, *hw.media]
        )
        write_segments(root, "lab_human", segs["lab_human"])
    return dict(root=root, registry=str(reg_file), ids=ids, segments=segs)


def tiny_checkpoint(path: Path, seed: int = 0, official: bool = False, **overrides) -> str:
    """A random-init tiny LAM saved in the official layout (official=True: only model_config.json +
    model.safetensors, i.e. a model without the proprio-FDM extensions, like the released one)."""
    torch.manual_seed(seed)
    cfg = LamConfig.preset("tiny", use_proprio_fdm=not official, **overrides)
    model = LatentActionModel(cfg)
    model.save_pretrained(path)
    return str(path)
