"""Tiny episode stores for mixture tests, written exactly as ingest and quality write them, to any root
(a local folder or an object-store URI).

Frames encode their step: every pixel of step i has value (8 * i + 40) % 256 in the red channel, so a
decoded frame tells which step it shows (H.264 + JPEG keep it within a few levels). States and actions
encode (episode number, step) so the proprio round trip can be checked element by element.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import yaml

from pipeline.ingest.base import RawEpisode
from pipeline.ingest.writer import EpisodeWriter
from pipeline.quality import results as quality_results
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore

SIZE = (32, 48)


def step_value(i: int) -> int:
    return (8 * i + 40) % 256


def frames_for(n: int) -> np.ndarray:
    f = np.zeros((n, *SIZE, 3), np.uint8)
    for i in range(n):
        f[i, :, :, 0] = step_value(i)
        f[i, :, :, 1] = 90
        f[i, :, :, 2] = 160
    return f


def state_for(ep: int, n: int, dim: int = 3) -> np.ndarray:
    s = np.zeros((n, dim), np.float32)
    s[:, 0] = ep
    s[:, 1] = np.arange(n)
    s[:, 2:] = np.arange(n)[:, None] * 0.5 + np.arange(dim - 2)[None, :]
    return s


def action_for(ep: int, n: int, dim: int = 2) -> np.ndarray:
    a = np.zeros((n, dim), np.float32)
    a[:, 0] = -ep
    a[:, 1:] = -np.arange(n)[:, None] - 0.25
    return a


@dataclass
class Ds:
    dataset_id: str
    lengths: list[int]  # steps per episode
    proprio: bool = True
    state_dim: int = 3
    action_dim: int = 2


def make_store(root: str, datasets: list[Ds], units_per_dataset: int = 1) -> dict[str, list[str]]:
    """Write the datasets' episodes into the store at ``root``; returns episode ids per dataset, in
    the order of ``lengths`` (episode k goes to unit k % units_per_dataset)."""
    reg = load_registry()
    store = EpisodeStore(str(root))
    ids: dict[str, list[str]] = {}
    for ds in datasets:
        spec = reg.get(ds.dataset_id)
        cam = spec.cameras[0]
        by_k: dict[int, str] = {}
        for u in range(units_per_dataset):
            unit = f"{ds.dataset_id}/unit-{u}"
            w = EpisodeWriter(store, spec, unit)
            for k, n in enumerate(ds.lengths):
                if k % units_per_dataset != u:
                    continue
                by_k[k] = w.add(
                    RawEpisode(
                        dataset_id=ds.dataset_id,
                        source_key=f"ep{k}",
                        source_uri=f"mem://{ds.dataset_id}#{k}",
                        language=f"task {k} of {ds.dataset_id}",
                        states=state_for(k, n, ds.state_dim) if ds.proprio else None,
                        actions=action_for(k, n, ds.action_dim) if ds.proprio else None,
                        frames={cam: frames_for(n)},
                    )
                )
            store.commit_unit(ds.dataset_id, unit, w.episodes, w.steps, [], dict(written=len(w.episodes)))
        ids[ds.dataset_id] = [by_k[k] for k in sorted(by_k)]
    return ids


def write_segments(root: str, dataset_id: str, rows: list[tuple[str, int, int, int]], part: str = "a") -> None:
    """Kept segments (episode_id, segment_index, start, end) committed as the quality stage commits them:
    a decide unit's parts and marker, then the dataset's completion record."""
    recs = [
        dict(
            dataset_id=dataset_id,
            episode_id=e,
            segment_index=i,
            start_step=s,
            end_step=t,
            reason="whole" if i == 0 else "split",
        )
        for e, i, s, t in rows
    ]
    quality_results.commit_result(str(root), dataset_id, f"{dataset_id}/test-{part}", [], recs)
    quality_results.write_done(str(root), dataset_id, dict(fingerprint="test", episodes=len(rows), kept=len(rows)))


def whole_segments(root: str, dataset_id: str) -> None:
    eps = EpisodeStore(str(root)).episodes(dataset_id).to_pylist()
    write_segments(root, dataset_id, [(e["episode_id"], 0, 0, e["num_steps"]) for e in eps])


def write_spec(path, name: str, datasets: list[dict], **top) -> str:
    doc = dict(
        name=name,
        seed=top.pop("seed", 0),
        clip_frames=top.pop("clip_frames", 4),
        image=top.pop("image", dict(size=[32, 32], encoding="jpeg", quality=90)),
        **top,
        datasets=datasets,
    )
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return str(path)
