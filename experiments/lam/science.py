"""The LAM science experiment on the synthetic world (``synthetic.py`` here).

``run_experiment`` (script: ``experiments/lam_science.py``) trains LAM variants on
arm_a + arm_b + human clips and reports, on held-out episodes:

* probe L1: the paper's probing protocol (section 4.1): a 3-layer MLP from frozen IDM latents
  (plus a one-hot of the dataset, since the conventions differ) to the transition's action,
  the mean of its K native actions, each dataset normalised by its own statistics; trained on a
  probe-train split of held-out episodes, L1 on a probe-val split (per-dataset, averaged). The
  baseline predicts the per-dataset probe-train mean. Pre-VQ and post-VQ (codebook centre) latents.
  "unseen" probes embodiment C, which the LAM never saw (as the paper probes LIBERO).
* the proprio-FDM loss on held-out clips, to compare embodiment context vs. none.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.mixture.codec import ShardIndex
from villax_models.lam import LamConfig, LatentActionModel
from villax_models.lam.data import Normaliser, collate
from villax_models.lam.preprocess import preprocess
from villax_models.lam.train import TrainConfig, TrainData, fit, read_metrics, train_local
from villax_models.mlp import make_mlp

from .synthetic import EMBODIMENTS, Embodiment, dataset_stats, make_samples, write_shards


@dataclass
class ExperimentConfig:
    """Defaults: the full run (tiny preset, ~3000 steps per variant; minutes per variant on a CPU core)."""

    out: str
    preset: str = "tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    size: int = 32
    objects: int = 2  # static objects per scene
    distractor: bool = True  # a disc that drifts on its own (motion no action explains)
    same_look: bool = False  # render synth_arm_b like synth_arm_a: only the context tells them apart
    arm_b_rgb: tuple[int, int, int] | None = None  # another body colour for synth_arm_b, e.g. (40, 70, 210)
    clip_frames: int = 4
    clips_per_episode: int = 4
    lam_episodes: dict[str, int] = field(
        default_factory=lambda: {"synth_arm_a": 200, "synth_arm_b": 200, "synth_human": 200}
    )
    probe_episodes: int = 100  # held-out episodes per probed embodiment (half probe-train, half probe-val)
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 50
    checkpoint_every: int = 1000
    dead_code_every: int = 50
    probe_steps: int = 1500
    probe_hidden: int = 128
    seed: int = 0
    threads: int | None = None
    variants: tuple[str, ...] = ("full", "no_proprio", "no_context")
    use_ray: bool = False  # train through Ray Train (fit) instead of in-process
    untrained_row: bool = True  # also probe a randomly initialised LAM (a control)


# The seconds-scale configuration of the test suite (tests/experiments/test_lam_science.py).
SMOKE: dict[str, Any] = dict(
    lam_episodes={"synth_arm_a": 20, "synth_arm_b": 20, "synth_human": 20},
    probe_episodes=40,
    steps=150,
    batch_size=16,
    probe_steps=400,
    variants=("full",),
    untrained_row=False,
)


VARIANTS = {
    # name: (LamConfig overrides, TrainConfig overrides)
    "full": ({}, {}),
    "no_proprio": ({"use_proprio_fdm": False}, {}),
    "no_context": ({}, {"embodiment_context": False}),
}


def _embodiment(dataset_id: str, cfg: ExperimentConfig) -> Embodiment:
    emb = EMBODIMENTS[dataset_id]
    if cfg.same_look and dataset_id == "synth_arm_b":
        emb = replace(emb, body_rgb=EMBODIMENTS["synth_arm_a"].body_rgb)
    elif cfg.arm_b_rgb is not None and dataset_id == "synth_arm_b":
        emb = replace(emb, body_rgb=tuple(cfg.arm_b_rgb))
    return emb


def build_world(cfg: ExperimentConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Simulate and write the LAM training shards, and the held-out probe/eval samples (in memory)."""
    t0 = time.monotonic()
    world_dir = os.path.join(cfg.out, "world")
    train = []
    for ds, n in cfg.lam_episodes.items():
        train += make_samples(
            _embodiment(ds, cfg),
            n,
            cfg.clip_frames,
            cfg.clips_per_episode,
            cfg.seed,
            cfg.size,
            objects=cfg.objects,
            distractor=cfg.distractor,
        )
    stats = dataset_stats(train)
    held: dict[str, list] = {}
    probed = [d for d in cfg.lam_episodes if EMBODIMENTS[d].has_proprio] + ["synth_arm_c"]
    for ds in probed:
        held[ds] = make_samples(
            _embodiment(ds, cfg),
            cfg.probe_episodes,
            cfg.clip_frames,
            cfg.clips_per_episode,
            cfg.seed + 1,
            cfg.size,
            split="val",
            objects=cfg.objects,
            distractor=cfg.distractor,
        )
    # embodiment C is never in LAM training; its normalisation comes from its probe-train half
    half = cfg.probe_episodes // 2
    c_train = [s for s in held["synth_arm_c"] if int(s["meta"]["episode_id"][-5:]) < half]
    stats.update(dataset_stats(c_train))
    shards = write_shards(train, world_dir, "train", seed=cfg.seed)
    with open(os.path.join(world_dir, "stats.json"), "w") as f:
        json.dump({"datasets": stats}, f, indent=1)
    log(
        f"world: {len(train)} training clips ({', '.join(f'{d}: {n} episodes' for d, n in cfg.lam_episodes.items())}), "
        f"{sum(map(len, held.values()))} held-out clips, {len(shards)} shards, {time.monotonic() - t0:.1f} s"
    )
    return dict(shards=shards, stats=stats, held=held, train_count=len(train))


def train_variant(
    cfg: ExperimentConfig, world: dict[str, Any], variant: str | None, log: Callable[[str], None] = print
):
    """Train one LAM variant through the real training loop; ``None`` = untrained (random init)."""
    lam_over, train_over = VARIANTS[variant] if variant else ({}, {})
    overrides = {
        "num_datasets": 8,
        "max_stride": 4,
        "proprio_state_dim": 3,
        "proprio_action_dim": 3,
        **cfg.overrides,
        **lam_over,
    }
    if variant is None:
        torch.manual_seed(cfg.seed)
        return LatentActionModel(LamConfig.preset(cfg.preset, **overrides)).eval(), []
    tc = TrainConfig(
        preset=cfg.preset,
        overrides=overrides,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        warmup_steps=cfg.warmup_steps,
        schedule="cosine",
        checkpoint_every=cfg.checkpoint_every,
        dead_code_every=cfg.dead_code_every,
        seed=cfg.seed,
        threads=cfg.threads,
        **train_over,
    )
    data = TrainData(ShardIndex(world["shards"]), world["stats"], tuple(os.path.basename(s) for s in world["shards"]))
    out = os.path.join(cfg.out, variant)
    t0 = time.monotonic()
    final = fit(tc, data, out) if cfg.use_ray else train_local(tc, data, out)
    rows = read_metrics(out)
    log(
        f"{variant}: {cfg.steps} steps in {time.monotonic() - t0:.0f} s; loss {rows[0]['loss']:.3f} -> "
        f"{rows[-1]['loss']:.3f}, codes used {rows[-1]['codes_used']}"
    )
    return LatentActionModel.from_pretrained(final).eval(), rows


@torch.no_grad()
def latents(model, samples: list[dict[str, Any]], batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Pre-VQ and post-VQ latents [N * (F-1), n*d] of every transition of the samples (eval path)."""
    pre, post = [], []
    for i in range(0, len(samples), batch):
        video = torch.from_numpy(np.stack([s["frames"] for s in samples[i : i + batch]]))
        clips = preprocess(video, model.config.resolution)
        z = model.encoder(clips)  # [B, F-1, 1, n*d]
        zq, _, _ = model.vq(z)
        pre.append(z.reshape(-1, z.shape[-1]))
        post.append(zq.reshape(-1, z.shape[-1]))
    return torch.cat(pre).numpy(), torch.cat(post).numpy()


@torch.no_grad()
def latent_gain(model, samples: list[dict[str, Any]], batch: int = 256, seed: int = 0) -> float:
    """Visual-FDM MSE when each transition gets another transition's (post-VQ) latent, minus the MSE
    with its own: 0 when the FDM ignores the latent (a collapsed LAM), larger the more the latent
    explains the next frame. The permutation is seeded and drawn within each batch of clips."""
    g = torch.Generator().manual_seed(seed)
    own = other = 0.0
    for i in range(0, len(samples), batch):
        video = torch.from_numpy(np.stack([s["frames"] for s in samples[i : i + batch]]))
        clips = preprocess(video, model.config.resolution)
        zq = model.vq(model.encoder(clips))[0].flatten(0, 1)  # [B*(F-1), 1, n*d]
        pred, labels = model.decoder(clips, zq)
        shuffled, _ = model.decoder(clips, zq[torch.randperm(len(zq), generator=g)])
        own += float(F.mse_loss(pred, labels)) * len(video)
        other += float(F.mse_loss(shuffled, labels)) * len(video)
    return (other - own) / len(samples)


@torch.no_grad()
def proprio_eval(
    model, samples: list[dict[str, Any]], stats: dict[str, Any], context: bool, batch: int = 128
) -> dict[str, float]:
    """Mean image / proprio losses of the model on samples (no augmentation)."""
    cfg = model.config
    norm = Normaliser(stats)
    tot: dict[str, float] = {}
    n = 0
    for i in range(0, len(samples), batch):
        chunk = samples[i : i + batch]
        b = collate(
            chunk,
            cfg.d_t,
            cfg.max_stride,
            cfg.proprio_state_dim,
            cfg.proprio_action_dim,
            norm,
            [0] * len(chunk),
            context=context,
        )
        out = model.training_losses(b)
        for k in ("image_loss", "proprio_loss", "proprio_state_loss", "proprio_action_loss"):
            tot[k] = tot.get(k, 0.0) + float(out[k]) * len(chunk)
        n += len(chunk)
    return {k: v / n for k, v in tot.items()}


def probe_targets(samples: list[dict[str, Any]], stats: dict[str, Any]) -> np.ndarray:
    """The normalised mean action of every transition [N * (F-1), Da] (the dataset's own statistics)."""
    out = []
    for s in samples:
        a = stats[s["meta"]["dataset_id"]]["action"]
        out.append((s["true_action"] - np.asarray(a["mean"])) / np.maximum(np.asarray(a["std"]), 1e-6))
    return np.concatenate(out).astype(np.float32)


def train_probe(
    x_tr: np.ndarray,
    y_tr: np.ndarray,
    x_va: np.ndarray,
    steps: int,
    hidden: int,
    seed: int,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's probe: a 3-layer MLP (L1 loss, AdamW, minibatches of 256); returns val predictions.

    Early stopping on an inner split of the probe-train data (every 5th group, e.g. episode, when
    ``groups`` is given): the weights with the lowest inner-split L1 are kept. The val split is only
    predicted once, at the end.
    """
    g = torch.Generator().manual_seed(seed)
    inner = (groups % 5 == 0) if groups is not None else (np.arange(len(x_tr)) % 5 == 0)
    if inner.all() or not inner.any():
        inner = np.arange(len(x_tr)) % 5 == 0
    mu, sd = x_tr[~inner].mean(0), x_tr[~inner].std(0) + 1e-6
    f = lambda a: torch.from_numpy((a - mu) / sd).float()  # noqa: E731
    xt, xi, xv = f(x_tr[~inner]), f(x_tr[inner]), f(x_va)
    yt, yi = torch.from_numpy(y_tr[~inner]).float(), torch.from_numpy(y_tr[inner]).float()
    torch.manual_seed(seed)
    mlp = make_mlp(xt.shape[1], yt.shape[1], hidden)
    opt = torch.optim.AdamW(mlp.parameters(), lr=1e-3, weight_decay=1e-2)
    best, best_state = float("inf"), None
    for step in range(steps):
        idx = torch.randint(0, len(xt), (min(256, len(xt)),), generator=g)
        loss = (mlp(xt[idx]) - yt[idx]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 24 or step == steps - 1:
            with torch.no_grad():
                err = float((mlp(xi) - yi).abs().mean())
            if err < best:
                best, best_state = err, {k: v.clone() for k, v in mlp.state_dict().items()}
    mlp.load_state_dict(best_state)
    with torch.no_grad():
        return mlp(xv).numpy()


def probe_split(held: dict[str, list], datasets: list[str], cfg: ExperimentConfig) -> dict[str, list]:
    """Held-out clips of ``datasets`` split by episode: {"train": probe-train, "val": probe-val}."""
    half = cfg.probe_episodes // 2
    parts: dict[str, list] = {"train": [], "val": []}
    for ds in datasets:
        for s in held[ds]:
            parts["train" if int(s["meta"]["episode_id"][-5:]) < half else "val"].append(s)
    return parts


def probe_l1(
    features: dict[str, tuple[np.ndarray, ...]], parts: dict[str, list], stats: dict[str, Any], cfg: ExperimentConfig
) -> dict[str, float]:
    """The probing protocol on given per-transition features: ``features[split][j]`` is one feature
    set [N * (F-1), D] of ``parts[split]``'s transitions (j = 0, 1, ...). Returns the probe-val L1
    (per-dataset mean, then averaged over datasets) of each feature set as ``l1_<j>``, and of the
    per-dataset-mean ``baseline``."""
    n_ds = len(EMBODIMENTS)
    ys = {k: probe_targets(v, stats) for k, v in parts.items()}
    ids = {
        k: np.repeat([EMBODIMENTS[s["meta"]["dataset_id"]].dataset_index for s in v], cfg.clip_frames - 1)
        for k, v in parts.items()
    }
    onehot = {k: np.eye(n_ds, dtype=np.float32)[v] for k, v in ids.items()}

    def per_dataset_l1(pred: np.ndarray) -> float:
        err = np.abs(pred - ys["val"]).mean(1)
        return float(np.mean([err[ids["val"] == i].mean() for i in np.unique(ids["val"])]))

    base = np.zeros_like(ys["val"])
    for i in np.unique(ids["val"]):
        base[ids["val"] == i] = ys["train"][ids["train"] == i].mean(0)
    res = {"baseline": per_dataset_l1(base)}
    episode = np.repeat([int(s["meta"]["episode_id"][-5:]) for s in parts["train"]], cfg.clip_frames - 1)
    for j, (f_tr, f_va) in enumerate(zip(features["train"], features["val"])):
        x_tr = np.concatenate([f_tr, onehot["train"]], 1)
        x_va = np.concatenate([f_va, onehot["val"]], 1)
        res[f"l1_{j}"] = per_dataset_l1(
            train_probe(x_tr, ys["train"], x_va, cfg.probe_steps, cfg.probe_hidden, cfg.seed, groups=episode)
        )
    return res


def probe_scores(
    model,
    held: dict[str, list],
    stats: dict[str, Any],
    datasets: list[str],
    cfg: ExperimentConfig,
) -> dict[str, float]:
    """Probe L1 of the model's pre-VQ and post-VQ latents on ``datasets``, and the baseline."""
    parts = probe_split(held, datasets, cfg)
    res = probe_l1({k: latents(model, v) for k, v in parts.items()}, parts, stats, cfg)
    return {"baseline": res["baseline"], "pre_vq": res["l1_0"], "post_vq": res["l1_1"]}


def run_experiment(cfg: ExperimentConfig, log: Callable[[str], None] = print) -> dict[str, dict[str, float]]:
    """Train every variant, evaluate; returns {row name: {metric: value}} (see ``format_table``)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    world = build_world(cfg, log)
    stats, held = world["stats"], world["held"]
    seen = [d for d in cfg.lam_episodes if EMBODIMENTS[d].has_proprio]
    eval_clips = [s for d in seen for s in held[d]]
    results: dict[str, dict[str, float]] = {}
    for variant in ((None,) if cfg.untrained_row else ()) + tuple(cfg.variants):
        model, rows = train_variant(cfg, world, variant, log)
        t0 = time.monotonic()
        context = variant != "no_context"
        r = proprio_eval(model, eval_clips, stats, context)
        if not model.has_proprio_fdm:
            r = {"image_loss": r["image_loss"]}
        r["latent_gain"] = latent_gain(model, eval_clips, seed=cfg.seed)
        seen_p = probe_scores(model, held, stats, seen, cfg)
        unseen_p = probe_scores(model, held, stats, ["synth_arm_c"], cfg)
        r.update({f"probe_seen_{k}": v for k, v in seen_p.items()})
        r.update({f"probe_unseen_{k}": v for k, v in unseen_p.items()})
        if rows:
            r["codes_used"] = rows[-1]["codes_used"]
            r["train_loss_first"], r["train_loss_last"] = rows[0]["loss"], rows[-1]["loss"]
        results[variant or "untrained"] = r
        log(
            f"{variant or 'untrained'}: evaluated in {time.monotonic() - t0:.0f} s: "
            + ", ".join(f"{k} {v:.4f}" for k, v in r.items())
        )
    return results


def format_table(results: dict[str, dict[str, float]]) -> str:
    """The experiment table (markdown)."""
    cols = [
        ("image_loss", "val image MSE"),
        ("latent_gain", "FDM gain from latent"),
        ("proprio_loss", "val proprio MSE"),
        ("probe_seen_pre_vq", "probe L1 seen (pre-VQ)"),
        ("probe_seen_post_vq", "probe L1 seen (post-VQ)"),
        ("probe_unseen_pre_vq", "probe L1 unseen C (pre-VQ)"),
        ("probe_unseen_post_vq", "probe L1 unseen C (post-VQ)"),
        ("codes_used", "codes used"),
    ]
    lines = ["| LAM | " + " | ".join(c for _, c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    any_row = next(iter(results.values()))
    lines.append(
        "| mean-action baseline | - | - | - | " + f"{any_row['probe_seen_baseline']:.4f} | "
        f"{any_row['probe_seen_baseline']:.4f} | {any_row['probe_unseen_baseline']:.4f} | "
        f"{any_row['probe_unseen_baseline']:.4f} | - |"
    )
    for name, r in results.items():
        cells = [(f"{r[k]:.4f}" if isinstance(r.get(k), float) else str(r.get(k, "-"))) for k, _ in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparisons(results: dict[str, dict[str, float]]) -> list[tuple[str, bool, str]]:
    """The issue's three claims: (claim, holds, numbers)."""
    out = []
    f = results.get("full")
    if f:
        b = f["probe_seen_baseline"]
        out.append(
            (
                "probe (full LAM, pre-VQ) beats the mean-action baseline",
                f["probe_seen_pre_vq"] < b,
                f"{f['probe_seen_pre_vq']:.4f} vs {b:.4f}",
            )
        )
        out.append(
            (
                "probe (full LAM, post-VQ) beats the mean-action baseline",
                f["probe_seen_post_vq"] < b,
                f"{f['probe_seen_post_vq']:.4f} vs {b:.4f}",
            )
        )
    if f and "no_proprio" in results:
        n = results["no_proprio"]
        for k in ("probe_seen_pre_vq", "probe_seen_post_vq", "probe_unseen_pre_vq", "probe_unseen_post_vq"):
            out.append((f"with proprio-FDM beats without on {k}", f[k] < n[k], f"{f[k]:.4f} vs {n[k]:.4f}"))
    if f and "no_context" in results:
        n = results["no_context"]
        out.append(
            (
                "with embodiment context beats without on the val proprio loss",
                f["proprio_loss"] < n["proprio_loss"],
                f"{f['proprio_loss']:.4f} vs {n['proprio_loss']:.4f}",
            )
        )
    return out
