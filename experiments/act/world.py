"""The synthetic world (experiments/lam/synthetic.py) written into an episode store, as ingest writes one.

    write_world(root, cfg, seed)   every dataset of ``cfg.episodes``: episodes simulated with a frame at every
                                   native step (a video at the control rate), written through the store's
                                   writer (pipeline.ingest.writer.EpisodeWriter: one MP4 per episode, the
                                   step table, one ingest unit per dataset); then every episode kept whole,
                                   committed as the quality stage commits its results (pipeline.quality.results):
                                   the world has no defect for the quality filters to find
    build_world_mixture(root, ...) the mixture the LAM trains on and the ACT pretrains on (the LAM's datasets),
                                   built by the mixture builder in this process (pipeline.mixture.build)

The datasets are the packaged registry's ``synth_*`` entries (pipeline/data/registry.yaml), with the strides
and rates of experiments/lam/synthetic.py's EMBODIMENTS. The episodes' draws are their own (a stream of
their own per (seed, dataset, episode)), not the LAM experiment's clips.
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import yaml

from experiments.lam.distractors import Distractors
from experiments.lam.synthetic import EMBODIMENTS, simulate
from pipeline.ingest.base import RawEpisode
from pipeline.ingest.writer import EpisodeWriter
from pipeline.mixture.build import build_mixture
from pipeline.mixture.spec import parse_spec
from pipeline.quality.results import commit_result, write_done
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore

STORE_STREAM = 0xAC7  # the store's episodes draw from streams of their own (not the LAM experiment's)
CAMERA = "top"
MIXTURE = "synth_world"


def _episode(
    dataset_id: str, seed: int, e: int, frames: int, size: int, distractors: bool, show_goal: bool
) -> RawEpisode:
    emb = EMBODIMENTS[dataset_id]
    rng = np.random.default_rng(np.random.SeedSequence([seed, emb.dataset_index, e, STORE_STREAM]))
    nuisance = None
    if distractors:
        nrng = np.random.default_rng(np.random.SeedSequence([seed, emb.dataset_index, e, STORE_STREAM, 7]))
        nuisance = Distractors.random(size, nrng)
    ep = simulate(emb, frames, rng, size, nuisance=nuisance, every_step=True, show_goal=show_goal)
    n = len(ep["action"])  # native steps; the last state (after the last action) is not a step
    robot = emb.has_proprio
    return RawEpisode(
        dataset_id=dataset_id,
        source_key=f"s{seed}-e{e:05d}",
        source_uri=f"synthetic://{dataset_id}/s{seed}/e{e}",
        states=ep["state"][:n] if robot else None,
        actions=ep["action"] if robot else None,
        frames={CAMERA: ep["frames"][:n]},
    )


def write_world(
    root: str,
    episodes: dict[str, int],
    seed: int,
    frames: int,
    size: int,
    distractors: bool,
    show_goal: bool = True,
) -> dict:
    """Write the world into the store at ``root`` (once: a rerun with the same settings returns its record).
    ``show_goal``: every frame shows the waypoint the motion heads to (synthetic.simulate)."""
    record = dict(episodes=episodes, seed=seed, frames=frames, size=size, distractors=distractors)
    if show_goal:  # absent when off: a store written before the option existed still matches its record
        record["show_goal"] = True
    marker = os.path.join(root, "synthetic_world.json")
    if os.path.exists(marker) and json.load(open(marker))["settings"] == record:
        return json.load(open(marker))
    reg, store = load_registry(), EpisodeStore(root)
    counts = {}
    for ds, count in episodes.items():
        unit = f"{ds}/s{seed}"
        writer = EpisodeWriter(store, reg.get(ds), unit)
        for e in range(count):
            writer.add(_episode(ds, seed, e, frames, size, distractors, show_goal))
        store.commit_unit(ds, unit, writer.episodes, writer.steps, [], dict(written=count), videos=writer.videos)
        scores = [
            dict(dataset_id=ds, episode_id=ep["episode_id"], num_steps=ep["num_steps"], decision="keep", reason="")
            for ep in writer.episodes
        ]
        segments = [
            dict(
                dataset_id=ds,
                episode_id=ep["episode_id"],
                segment_index=0,
                start_step=0,
                end_step=ep["num_steps"],
                reason="whole",
            )
            for ep in writer.episodes
        ]
        commit_result(root, ds, unit, scores, segments, fingerprint="synthetic-world")
        write_done(root, ds, dict(fingerprint="synthetic-world", episodes=count, decisions={"keep": count}))
        counts[ds] = dict(episodes=count, steps=sum(ep["num_steps"] for ep in writer.episodes))
    doc = dict(settings=record, datasets=counts)
    tmp = marker + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, marker)
    return doc


def build_world_mixture(root: str, datasets: list[str], size: int, clip_frames: int, seed: int) -> dict[str, Any]:
    """The equal-weight mixture of ``datasets`` (every episode in train): LAM clips of ``clip_frames`` frames
    at each dataset's K (PNG, no loss), the ACT pretraining reader's datasets, weights and statistics."""
    doc = dict(
        name=MIXTURE,
        description="the synthetic world (experiments/act): LAM training and ACT pretraining",
        seed=seed,
        clip_frames=clip_frames,
        weighting="explicit",
        total_clips="auto",
        shard_samples=256,
        segments="quality",
        image=dict(size=[size, size], encoding="png"),
        split=dict(train=1.0, val=0.0),
        datasets=[dict(dataset_id=d, weight=1) for d in datasets],
    )
    reg = load_registry()
    spec = parse_spec(yaml.safe_dump(doc), f"{MIXTURE}.yaml", reg)
    report = build_mixture(spec, reg, root, quiet=True, log=lambda m: None)
    return dict(samples=report.samples_written, manifest=report.manifest_uri, notes=report.notes)
