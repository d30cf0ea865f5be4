"""A synthetic world where the true actions are known, written as mixture shards for LAM training.

The world (``Scene.render``): a square scene seen from above, with a per-episode background
(colour gradient), two static objects, one *distractor* disc that drifts on its own (motion the
actions do not explain, like other things moving in real videos) and the end-effector, a body with
two fingers whose spacing shows the gripper aperture. With ``distractors`` (``--distractors``) the
whole frame moves too: a drifting background texture, camera shake and changing light
(distractors.py). The effector moves towards random waypoints
and the gripper opens/closes at some of them; per native control step it moves by the commanded
delta. Embodiments (``EMBODIMENTS``) differ in how this is recorded:

| dataset     | kind  | Hz | K | action convention (per native step)            | seen by LAM |
|-------------|-------|----|---|------------------------------------------------|-------------|
| synth_arm_a | robot | 10 | 2 | (dx, dy) x 100, gripper command 1 = open        | yes         |
| synth_arm_b | robot | 20 | 4 | rotated frame (dy, -dx) x 400, gripper 1 = close| yes         |
| synth_human | human | 15 | 3 | none (proprio-free video of a hand)             | yes         |
| synth_arm_c | robot | 5  | 1 | mirrored (-dx, dy) x 50, gripper 1 = open       | probe only  |

All of them show a frame every 0.2 s, so a transition covers similar motion (up to ~8 px of
effector travel per frame at 32 px), but the K native actions behind it and their units and axes
differ. States are (x, y, aperture) in the same conventions. The robots look different (body
colour: arm_a white, arm_b yellow, both far brighter than any background), so the video itself can
identify the embodiment; with ``science.ExperimentConfig.same_look`` synth_arm_b is drawn exactly
like synth_arm_a (two labs, same arm, different controllers) and only the embodiment context can
tell the proprio-FDM which convention a clip uses.

Samples are written as mixture shards (``write_shards``: the mixture's own codec,
pipeline/mixture/codec.py, PNG frames, on local disk or an object store) with a stats.json-style
``datasets`` dict (``dataset_stats``), so the experiment trains through the real training loop
(villax_models/lam/train.py) and the pipeline's shard reader (``codec.ShardIndex``).

The experiment that trains LAMs on this world is ``science.py`` here (script: experiments/lam_science.py).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline import storage
from pipeline.layout import shard_index_of
from pipeline.mixture import codec

from .distractors import Distractors

TAR_USER = "bigdata"  # the tar headers' owner (what webdataset's TarWriter wrote before: same shard bytes)

# ============================================================================================ the world


@dataclass(frozen=True)
class Embodiment:
    dataset_id: str
    dataset_index: int
    control_hz: float
    stride: int  # K: native steps per recorded frame
    has_proprio: bool
    rotate: tuple[tuple[float, float], tuple[float, float]]  # world (dx, dy) -> action axes
    scale: float  # action units per world unit
    gripper_close_is_one: bool
    body_rgb: tuple[int, int, int]
    hand: bool = False  # render as a hand (ellipse + two fingers) instead of a gripper


EMBODIMENTS: dict[str, Embodiment] = {
    e.dataset_id: e
    for e in (
        Embodiment("synth_arm_a", 0, 10.0, 2, True, ((1, 0), (0, 1)), 100.0, False, (225, 225, 225)),
        # Bodies must stand out from the backgrounds (grey level 40..140): a blue arm_b (40, 70, 210),
        # luma ~77, was camouflaged and its motion barely learned (see science.py's control run).
        Embodiment("synth_arm_b", 1, 20.0, 4, True, ((0, 1), (-1, 0)), 400.0, True, (230, 230, 40)),
        Embodiment("synth_human", 2, 15.0, 3, False, ((1, 0), (0, 1)), 1.0, False, (224, 172, 140), hand=True),
        Embodiment("synth_arm_c", 3, 5.0, 1, True, ((-1, 0), (0, 1)), 50.0, False, (240, 150, 40)),
    )
}
LAM_DATASETS = ("synth_arm_a", "synth_arm_b", "synth_human")
FRAME_DT = 0.2  # seconds between recorded frames, for every embodiment (K / Hz)
MAX_SPEED = 1.2  # world units (scene widths) per second: up to ~8 px per frame at 32 px
GOAL_RGB = (255, 40, 220)  # the waypoint marker (simulate's show_goal): a colour no body or background has


def _soft_box(xx, yy, cx, cy, hx, hy):
    return np.clip(0.5 + hx - np.abs(xx - cx), 0, 1) * np.clip(0.5 + hy - np.abs(yy - cy), 0, 1)


def _soft_disc(xx, yy, cx, cy, r, ry=None):
    ry = r if ry is None else ry
    d = np.sqrt(((xx - cx) / r) ** 2 + ((yy - cy) / ry) ** 2)
    return np.clip((1 - d) * min(r, ry) + 0.5, 0, 1)


@dataclass
class Scene:
    """Per-episode static appearance and the distractor's own motion."""

    size: int
    background: np.ndarray  # float32 [H, W, 3]
    distractor_rgb: np.ndarray
    distractor_r: float
    distractor: bool = True

    @classmethod
    def random(cls, size: int, rng: np.random.Generator, objects: int = 2, distractor: bool = True) -> Scene:
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
        c0, c1 = rng.uniform(40, 140, 3), rng.uniform(40, 140, 3)
        t = (xx * rng.uniform(-1, 1) + yy * rng.uniform(-1, 1))[..., None]
        bg = c0 + (c1 - c0) * (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
        px_y, px_x = np.mgrid[0:size, 0:size].astype(np.float32)
        for _ in range(objects):  # static objects
            cx, cy = rng.uniform(0.1, 0.9, 2) * size
            m = _soft_box(px_x, px_y, cx, cy, *(rng.uniform(0.04, 0.09, 2) * size))[..., None]
            bg = bg * (1 - m) + rng.uniform(0, 255, 3) * m
        return cls(
            size, bg.astype(np.float32), rng.uniform(60, 255, 3), float(rng.uniform(0.08, 0.11) * size), distractor
        )

    def render(
        self,
        emb: Embodiment,
        pos: np.ndarray,
        aperture: float,
        distractor: np.ndarray,
        nuisance: Distractors | None = None,
        tau: float = 0.0,
        goal: np.ndarray | None = None,
    ) -> np.ndarray:
        """The frame at world time ``tau`` s (which only ``nuisance``, the whole-frame distractors, reads);
        ``goal``: the waypoint the body is heading to, drawn as a small marker (None: not drawn)."""
        s = self.size
        yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
        img = self.background.copy() if nuisance is None else nuisance.background(self.background, tau)

        def paint(mask, rgb):
            nonlocal img
            img = img * (1 - mask[..., None]) + np.asarray(rgb, np.float32) * mask[..., None]

        if self.distractor:
            paint(_soft_disc(xx, yy, distractor[0] * s, distractor[1] * s, self.distractor_r), self.distractor_rgb)
        u = s / 32.0  # sizes below are in pixels of a 32 px frame
        if goal is not None:  # under the body: the body hides it once it arrives
            paint(_soft_disc(xx, yy, goal[0] * s, goal[1] * s, 1.6 * u), GOAL_RGB)
        cx, cy = pos[0] * s, pos[1] * s
        if emb.hand:
            paint(_soft_disc(xx, yy, cx, cy, 4.5 * u, 3.6 * u), emb.body_rgb)
        else:
            paint(_soft_box(xx, yy, cx, cy, 3.5 * u, 3.5 * u), emb.body_rgb)
        gap = (1.2 + 3.5 * aperture) * u
        for side in (-1, 1):
            paint(_soft_box(xx, yy, cx + side * gap, cy + 5.2 * u, 1.0 * u, 2.2 * u), np.asarray(emb.body_rgb) * 0.6)
        if nuisance is not None:
            img = nuisance.camera(img, tau)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)


def simulate(
    emb: Embodiment,
    n_frames: int,
    rng: np.random.Generator,
    size: int = 32,
    objects: int = 2,
    distractor: bool = True,
    nuisance: Distractors | None = None,
    every_step: bool = False,
    show_goal: bool = False,
) -> dict[str, Any]:
    """One episode of ``n_frames`` recorded frames: frames [F, H, W, 3] uint8 and, per native step,
    world positions, apertures and the commanded deltas / gripper commands (plus the embodiment's
    recorded state [(F-1)K+1, 3] and action [(F-1)K, 3], empty for proprio-free embodiments).
    ``every_step``: a frame at every native step instead ([(F-1)K+1, H, W, 3]: a video at the control
    rate, as a store holds it). ``nuisance``: the whole-frame distractors (distractors.py). ``show_goal``: draw
    the current waypoint, which the commanded motion heads to: without it the next actions depend on a hidden
    waypoint and velocity, and no policy that sees one frame can predict them (the ACT experiment needs it)."""
    K, hz = emb.stride, emb.control_hz
    n_steps = (n_frames - 1) * K + 1
    scene = Scene.random(size, rng, objects, distractor)
    pos = rng.uniform(0.2, 0.8, 2)
    vel = np.zeros(2)
    way = rng.uniform(0.15, 0.85, 2)
    grip_cmd = float(rng.integers(0, 2))
    aperture = grip_cmd
    dpos = rng.uniform(0.2, 0.8, 2)
    dvel = rng.normal(0, MAX_SPEED / 2, 2)
    P, A, D, G, DIS, W = [], [], [], [], [], []
    for t in range(n_steps):
        P.append(pos.copy())
        A.append(aperture)
        DIS.append(dpos.copy())
        if t == n_steps - 1:
            break
        if np.linalg.norm(way - pos) < 0.06 or rng.random() < 0.25 / hz:
            way = rng.uniform(0.15, 0.85, 2)
            if rng.random() < 0.6:
                grip_cmd = 1.0 - grip_cmd
        W.append(way.copy())  # the waypoint the step's command heads to, shown in the frame before it
        want = way - pos
        want = want / max(np.linalg.norm(want), 1e-6) * min(MAX_SPEED, 3.0 * np.linalg.norm(want))
        a = math.exp(-4.0 / hz)  # velocity smoothing, same time constant at every rate
        vel = a * vel + (1 - a) * want + rng.normal(0, 0.15, 2) / math.sqrt(hz)
        delta = vel / hz
        delta = np.clip(pos + delta, 0.08, 0.92) - pos
        pos = pos + delta
        aperture = float(aperture + np.clip(grip_cmd - aperture, -2.5 / hz, 2.5 / hz))
        D.append(delta.copy())
        G.append(grip_cmd)
        # the distractor drifts on its own (not explained by any action)
        b = math.exp(-1.5 / hz)
        dvel = b * dvel + rng.normal(0, MAX_SPEED, 2) * math.sqrt(1 - b * b)
        dpos = dpos + dvel / hz
        for i in range(2):
            if not 0.1 < dpos[i] < 0.9:
                dvel[i] = -dvel[i]
                dpos[i] = float(np.clip(dpos[i], 0.1, 0.9))
    W.append(way.copy())
    P, A, D, G, DIS = map(np.asarray, (P, A, D, G, DIS))
    shown = range(n_steps) if every_step else range(0, n_steps, K)
    frames = np.stack(
        [scene.render(emb, P[t], float(A[t]), DIS[t], nuisance, t / hz, W[t] if show_goal else None) for t in shown]
    )
    R = np.asarray(emb.rotate, np.float64)
    g_act = (1 - G) if emb.gripper_close_is_one else G
    g_state = (1 - A) if emb.gripper_close_is_one else A
    action = np.concatenate([(D @ R.T) * emb.scale, g_act[:, None]], 1).astype(np.float32)
    state = np.concatenate([(P @ R.T) * emb.scale / 10, g_state[:, None]], 1).astype(np.float32)
    if not emb.has_proprio:
        state, action = np.zeros((n_steps, 0), np.float32), np.zeros((n_steps - 1, 0), np.float32)
    return dict(frames=frames, state=state, action=action, world_delta=D, gripper=G, aperture=A)


def make_samples(
    emb: Embodiment,
    n_episodes: int,
    clip_frames: int,
    clips_per_episode: int,
    seed: int,
    size: int = 32,
    split: str = "train",
    objects: int = 2,
    distractor: bool = True,
    distractors: bool = False,
) -> list[dict[str, Any]]:
    """Clips of ``clip_frames`` frames cut back to back out of simulated episodes (episode ids are
    unique per (dataset, seed, index)). Each sample: frames, state, action, meta (shard_sample
    fields) and ``true_action`` [F-1, 3], the mean native action of each transition (raw units).
    ``distractors``: whole-frame distractor motion (distractors.py)."""
    out = []
    for e in range(n_episodes):
        rng = np.random.default_rng(np.random.SeedSequence([seed, emb.dataset_index, e]))
        n_frames = clips_per_episode * (clip_frames - 1) + 1
        ep = simulate(
            emb, n_frames, rng, size, objects, distractor, episode_distractors(distractors, size, seed, emb, e)
        )
        K = emb.stride
        eid = f"{emb.dataset_id}-s{seed}-e{e:05d}"
        for c in range(clips_per_episode):
            f0 = c * (clip_frames - 1)
            t0 = f0 * K
            span = (clip_frames - 1) * K + 1
            frames = ep["frames"][f0 : f0 + clip_frames]
            st = ep["state"][t0 : t0 + span]
            ac = ep["action"][t0 : t0 + span - 1]
            true = None
            if emb.has_proprio:
                true = ac.reshape(clip_frames - 1, K, -1).mean(1)
            key = f"{emb.dataset_index}_{eid}_{t0}_r0"
            meta = dict(
                sample_key=key,
                mixture="synthetic",
                split=split,
                dataset_id=emb.dataset_id,
                dataset_index=emb.dataset_index,
                control_hz=emb.control_hz,
                stride=K,
                language="",
                has_proprio=emb.has_proprio,
                episode_id=eid,
                segment_index=0,
                frame_indices=[t0 + j * K for j in range(clip_frames)],
                state_dim=int(st.shape[1]),
                action_dim=int(ac.shape[1]),
                camera="top",
                t0=t0,
            )
            out.append(dict(frames=frames, state=st, action=ac, meta=meta, key=key, true_action=true))
    return out


def episode_distractors(on: bool, size: int, seed: int, emb: Embodiment, episode: int) -> Distractors | None:
    """The whole-frame distractors of one episode (None when off), from a generator of their own: the
    episode's own draws, and so the default world, are the same with and without them."""
    if not on:
        return None
    return Distractors.random(
        size, np.random.default_rng(np.random.SeedSequence([seed, emb.dataset_index, episode, 7]))
    )


# ============================================================================================ shards


def write_shards(
    samples: list[dict[str, Any]],
    out_dir: str,
    prefix: str = "train",
    shard_samples: int = 256,
    encoding: str = "png",
    seed: int = 0,
) -> list[str]:
    """Shuffle ``samples`` (seeded) and write them as ``<out_dir>/<prefix>-NNNNNN.tar`` (a local folder or a
    URI), each with its member index beside it, through the mixture's one codec (pipeline/mixture/codec.py:
    the members a built mixture's shards hold, PNG or JPEG quality 95 frames)."""
    storage.makedirs(out_dir)
    order = np.random.default_rng(seed).permutation(len(samples))
    paths = []
    for i in range(0, len(order), shard_samples):
        uri = storage.join(out_dir, f"{prefix}-{i // shard_samples:06d}.tar")
        with storage.atomic_local_path(uri) as tmp:
            with open(tmp, "wb") as f:
                tw = codec.ShardTarWriter(f, user=TAR_USER)
                for j in order[i : i + shard_samples]:
                    s = samples[j]
                    tw.write(
                        codec.encode_members(
                            s["key"],
                            np.ascontiguousarray(s["frames"]),
                            s["state"],
                            s["action"],
                            s["meta"],
                            encoding,
                            95,
                        )
                    )
                tw.close()
            data = open(tmp, "rb").read()
            index = codec.member_index(tmp, uri, len(data), hashlib.sha256(data).hexdigest())
        storage.write_text(shard_index_of(uri), index)  # after the shard: the index names the shard's size
        paths.append(uri)
    return paths


def dataset_stats(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """stats.json ``datasets`` of the samples: per dataset {"state": {count, dim, mean, std, min,
    max}, "action": {...}} (None without proprio), population std as pipeline.mixture.stats."""
    by: dict[str, dict[str, list]] = {}
    for s in samples:
        d = by.setdefault(s["meta"]["dataset_id"], {"state": [], "action": []})
        for k in ("state", "action"):
            if s[k].size:
                d[k].append(s[k])
    out = {}
    for ds, d in by.items():
        out[ds] = {}
        for k, rows in d.items():
            if not rows:
                out[ds][k] = None
                continue
            x = np.concatenate(rows).astype(np.float64)
            out[ds][k] = dict(
                count=len(x),
                dim=x.shape[1],
                mean=x.mean(0).tolist(),
                std=x.std(0).tolist(),
                min=x.min(0).tolist(),
                max=x.max(0).tolist(),
            )
    return out
