"""Probing a stored label set: how much of the robot action does its latent action carry?

The protocol (villa-X's probing experiment, as we run it):

* **Samples.** Every label of one robot dataset (one row of ``labels/<set>/dataset_id=<id>``): the
  transition t -> t_next of an episode.
* **Input x.** The latent of the transition: the pre-VQ tokens when the label set stores them
  (``tokens``, n*d floats), else the post-VQ vectors: the stored ``code_vectors`` or, when those are
  absent, the codebook vectors of the n codes from the label manifest, concatenated token-major (the
  same n*d vector the FDM consumes). ``features=`` forces one of ``tokens`` / ``vectors`` / ``onehot``
  (one-hot codes: n*K inputs, for label sets without a codebook).
* **Target y.** The robot action over the transition, from the step table: the K = t_next - t native
  actions a_t ... a_{t_next-1}, reduced by ``target``:
  ``mean`` (default) = their sum / K, i.e. the net motion per step. For delta actions this carries the
  same information as the sum while staying in the units and range of one action, so errors are
  comparable across datasets with different K, and an absolute gripper command averages to the fraction
  of the transition it was commanded open. ``sum`` and ``first`` (a_t only) are available; with K = 1
  all three agree. Labels whose actions are missing (human video, steps past the episode) are skipped.
* **Split by episode.** An episode is in validation when blake2b(seed, "probe", episode_id) <
  ``val_fraction`` (at least one episode on each side). The split depends only on the episode ids and
  the seed, so two label sets of the same data are probed on the same split (``--compare``).
* **Model.** A 3-layer MLP (Linear-GELU-Linear-GELU-Linear, width ``hidden``) on inputs and targets
  standardised with the train split's mean / std, trained with L1 loss (AdamW) for ``steps`` minibatch
  steps. Everything is seeded: the same inputs and seed give the same numbers (CPU, float32).
* **Metrics on the validation split.** L1 per action dimension in raw action units; the same for the
  *mean-action baseline* (always predicting the train split's mean action). For the histogram, each
  sample's maximum over dimensions of |error| / std_train(dim) (errors in train-std units, so that
  dimensions of different scales, e.g. a gripper in {0, 1} and centimetre deltas, are comparable) is
  counted into ``bins`` (default edges 0, 0.1, 0.25, 0.5, 1, 2, inf).

    from pipeline.query.label_probe import ProbeConfig, run_probe, format_comparison
    a = run_probe(root, "lam-v3", "bridge")
    b = run_probe(root, "lam-v3-nopp", "bridge")
    print(format_comparison([a, b]))
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import polars as pl
import torch

from pipeline.errors import VillaxError
from pipeline.query.manifests import codebook as load_codebook
from pipeline.query.views import collect, open_labels, open_steps
from villax_models.mlp import make_mlp

DEFAULT_BINS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, math.inf)
TARGETS = ("mean", "sum", "first")
FEATURES = ("auto", "tokens", "vectors", "onehot")


@dataclass(frozen=True)
class ProbeConfig:
    hidden: int = 256
    steps: int = 1500
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    seed: int = 0
    target: str = "mean"
    features: str = "auto"
    bins: tuple[float, ...] = DEFAULT_BINS
    max_samples: int | None = 500_000  # subsample (seeded) beyond this many labels

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"target '{self.target}': choose one of {TARGETS}")
        if self.features not in FEATURES:
            raise ValueError(f"features '{self.features}': choose one of {FEATURES}")
        if not 0 < self.val_fraction < 1:
            raise ValueError("val_fraction must be in (0, 1)")


@dataclass
class ProbeData:
    x: np.ndarray  # float32 [N, F]
    y: np.ndarray  # float32 [N, Da]
    episode_id: np.ndarray  # object [N]
    label_set: str = ""
    dataset_id: str = ""
    feature_kind: str = ""
    target: str = "mean"
    skipped: int = 0  # labels without actions over the transition


@dataclass
class ProbeResult:
    label_set: str
    dataset_id: str
    feature_kind: str
    target: str
    n_train: int
    n_val: int
    episodes_train: int
    episodes_val: int
    l1: list[float]  # per dimension, raw units, probe
    baseline_l1: list[float]  # per dimension, raw units, mean-action baseline
    bins: list[float]
    hist: list[int]  # max-over-dims |err|/std, probe
    baseline_hist: list[int]
    train_l1_final: float  # mean L1 (standardised) of the last 100 steps, train
    action_std: list[float] = field(default_factory=list)
    seed: int = 0

    @property
    def l1_mean(self) -> float:
        return float(np.mean(self.l1))

    @property
    def baseline_l1_mean(self) -> float:
        return float(np.mean(self.baseline_l1))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bins"] = [b if math.isfinite(b) else "inf" for b in self.bins]
        d.update(l1_mean=self.l1_mean, baseline_l1_mean=self.baseline_l1_mean)
        return d


# ---------------------------------------------------------------------------------------------- data
def _episode_hash(seed: int, episode_id: str) -> float:
    d = hashlib.blake2b(f"{seed}|probe|{episode_id}".encode(), digest_size=8).digest()
    return int.from_bytes(d, "big") / 2.0**64


def split_by_episode(episode_ids: Sequence[str], val_fraction: float, seed: int) -> np.ndarray:
    """Boolean mask of validation samples; whole episodes, at least one on each side."""
    eps = np.asarray(episode_ids, dtype=object)
    uniq = sorted(set(eps.tolist()))
    if len(uniq) < 2:
        raise ValueError(f"probing needs at least 2 episodes to split by episode (got {len(uniq)})")
    h = {e: _episode_hash(seed, e) for e in uniq}
    val = {e for e in uniq if h[e] < val_fraction}
    by_h = sorted(uniq, key=lambda e: h[e])
    if not val:
        val = {by_h[0]}
    if len(val) == len(uniq):
        val.discard(by_h[-1])
    return np.array([e in val for e in eps.tolist()], dtype=bool)


def transition_actions(
    actions: np.ndarray, t: np.ndarray, t_next: np.ndarray, target: str
) -> tuple[np.ndarray, np.ndarray]:
    """Targets for transitions [t, t_next) of one episode whose actions are ``actions`` [T, Da].
    Returns (y [N, Da], ok [N]) where ok is False when a needed action is missing (past the end)."""
    T = len(actions)
    ok = (t >= 0) & (t_next > t) & (t_next <= T)
    y = np.zeros((len(t), actions.shape[1] if actions.ndim == 2 else 0), np.float64)
    if not ok.any():
        return y.astype(np.float32), ok
    if target == "first":
        y[ok] = actions[t[ok]]
    else:
        cs = np.concatenate([np.zeros((1, actions.shape[1])), np.cumsum(actions.astype(np.float64), axis=0)])
        s = cs[t_next[ok]] - cs[t[ok]]
        y[ok] = s / (t_next[ok] - t[ok])[:, None] if target == "mean" else s
    return y.astype(np.float32), ok


def load_probe_data(
    root: str,
    label_set: str,
    dataset_id: str,
    *,
    target: str = "mean",
    features: str = "auto",
    max_samples: int | None = None,
    seed: int = 0,
) -> ProbeData:
    """Join a label set's labels of one dataset with the dataset's robot actions (see module doc)."""
    lab = collect(
        open_labels(root, label_set, dataset_id)
        .select("episode_id", "t", "t_next", "codes", "code_vectors", "tokens")
        .sort("episode_id", "t"),
        root,
    )
    if lab.height == 0:
        raise VillaxError(f"{root}: label set '{label_set}' has no labels of dataset '{dataset_id}'")
    steps = collect(
        open_steps(root, dataset_id)
        .select("episode_id", "step_index", "action")
        .filter(pl.col("action").is_not_null())
        .sort("episode_id", "step_index"),
        root,
    )
    if steps.height == 0:
        raise VillaxError(
            f"{root}: dataset '{dataset_id}' has no robot actions to probe against (human video, or not ingested)"
        )
    if max_samples and lab.height > max_samples:
        idx = np.sort(np.random.default_rng(seed).choice(lab.height, max_samples, replace=False))
        lab = lab[idx]

    # features
    has_tokens = lab["tokens"].null_count() == 0
    has_vectors = lab["code_vectors"].null_count() == 0
    cb = load_codebook(root, label_set)
    kind = features
    if kind == "auto":
        kind = "tokens" if has_tokens else ("vectors" if has_vectors or cb is not None else "onehot")
    codes = np.asarray(lab["codes"].to_list(), dtype=np.int64)
    if kind == "tokens":
        if not has_tokens:
            raise VillaxError(f"label set '{label_set}' does not store pre-VQ tokens for '{dataset_id}'")
        x = np.asarray(lab["tokens"].to_list(), np.float32)
    elif kind == "vectors":
        if has_vectors:
            x = np.asarray(lab["code_vectors"].to_list(), np.float32)
        elif cb is not None:
            x = cb[codes].reshape(len(codes), -1).astype(np.float32)
        else:
            raise VillaxError(f"label set '{label_set}': no code_vectors stored and no codebook in its manifest")
    else:
        k = int(cb.shape[0]) if cb is not None else int(codes.max()) + 1
        x = np.zeros((len(codes), codes.shape[1] * k), np.float32)
        x[np.arange(len(codes))[:, None], np.arange(codes.shape[1])[None, :] * k + codes] = 1.0

    # targets, one episode at a time (both tables are sorted by episode)
    eids = lab["episode_id"].to_numpy()
    t, tn = lab["t"].to_numpy(), lab["t_next"].to_numpy()
    s_eids = steps["episode_id"].to_numpy()
    s_idx = steps["step_index"].to_numpy()
    acts = np.asarray(steps["action"].to_list(), np.float32)
    bounds = {}
    if len(s_eids):
        change = np.flatnonzero(s_eids[1:] != s_eids[:-1]) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(s_eids)]])
        bounds = {s_eids[a]: (a, b) for a, b in zip(starts, ends)}
    y = np.zeros((len(lab), acts.shape[1]), np.float32)
    ok = np.zeros(len(lab), bool)
    change = np.flatnonzero(eids[1:] != eids[:-1]) + 1
    for a, b in zip(np.concatenate([[0], change]), np.concatenate([change, [len(eids)]])):
        e = eids[a]
        if e not in bounds:
            continue
        sa, sb = bounds[e]
        ep_steps, ep_act = s_idx[sa:sb], acts[sa:sb]
        if not (len(ep_steps) and ep_steps[0] == 0 and (np.diff(ep_steps) == 1).all()):
            dense = np.full((int(ep_steps.max()) + 1, acts.shape[1]), np.nan, np.float32)
            dense[ep_steps] = ep_act
            ep_act = dense
        yy, kk = transition_actions(ep_act, t[a:b], tn[a:b], target)
        kk &= np.isfinite(yy).all(1)
        y[a:b], ok[a:b] = yy, kk
    return ProbeData(x[ok], y[ok], eids[ok].astype(object), label_set, dataset_id, kind, target, int((~ok).sum()))


# ---------------------------------------------------------------------------------------------- model
def _hist(v: np.ndarray, bins: Sequence[float]) -> list[int]:
    edges = np.asarray(bins, np.float64)
    idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2)
    return np.bincount(idx, minlength=len(edges) - 1).astype(int).tolist()


def train_probe(data: ProbeData, config: ProbeConfig = ProbeConfig(), threads: int = 1) -> ProbeResult:
    """Train the probe on the train episodes of ``data`` and evaluate it on the validation episodes.

    ``threads``: torch intra-op threads while training (restored after). The MLP is small: one thread
    is fastest, and on a shared machine more threads spin-wait (measured: 1.3 ms vs 77 ms per step with
    2 threads at load 12 on 2 cores).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, threads))
    try:
        return _train(data, config)
    finally:
        torch.set_num_threads(before)


def _train(data: ProbeData, config: ProbeConfig) -> ProbeResult:
    if len(data.x) == 0:
        raise ValueError(f"{data.label_set}/{data.dataset_id}: no labels with robot actions to probe")
    val = split_by_episode(data.episode_id, config.val_fraction, config.seed)
    tr = ~val
    xtr, ytr, xva, yva = data.x[tr], data.y[tr], data.x[val], data.y[val]
    xm, xs = xtr.mean(0), xtr.std(0) + 1e-6
    ym, ys = ytr.mean(0), ytr.std(0)
    ys_safe = np.where(ys > 1e-8, ys, 1.0).astype(np.float32)

    g = torch.Generator().manual_seed(config.seed)
    model = make_mlp(xtr.shape[1], ytr.shape[1], config.hidden)
    with torch.no_grad():  # seeded init independent of the global RNG's history
        for p in model.parameters():
            if p.ndim == 2:
                torch.nn.init.kaiming_uniform_(p, a=math.sqrt(5), generator=g)
            else:
                p.uniform_(-1.0 / math.sqrt(p.numel()), 1.0 / math.sqrt(p.numel()), generator=g)
    X = torch.from_numpy(((xtr - xm) / xs).astype(np.float32))
    Y = torch.from_numpy(((ytr - ym) / ys_safe).astype(np.float32))
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(config.steps, 1))
    bs = min(config.batch_size, len(X))
    recent: list[float] = []
    model.train()
    for step in range(config.steps):
        idx = torch.randint(0, len(X), (bs,), generator=g)
        loss = (model(X[idx]) - Y[idx]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step >= config.steps - 100:
            recent.append(float(loss.detach()))
    model.eval()
    with torch.no_grad():
        pred = model(torch.from_numpy(((xva - xm) / xs).astype(np.float32))).numpy() * ys_safe + ym
    err = np.abs(pred - yva)
    base = np.abs(ym[None, :] - yva)
    val_eps = len(set(data.episode_id[val].tolist()))
    return ProbeResult(
        label_set=data.label_set,
        dataset_id=data.dataset_id,
        feature_kind=data.feature_kind,
        target=data.target,
        n_train=int(tr.sum()),
        n_val=int(val.sum()),
        episodes_train=len(set(data.episode_id[tr].tolist())),
        episodes_val=val_eps,
        l1=err.mean(0).astype(float).tolist(),
        baseline_l1=base.mean(0).astype(float).tolist(),
        bins=list(config.bins),
        hist=_hist((err / ys_safe).max(1), config.bins),
        baseline_hist=_hist((base / ys_safe).max(1), config.bins),
        train_l1_final=float(np.mean(recent)) if recent else float("nan"),
        action_std=ys.astype(float).tolist(),
        seed=config.seed,
    )


def run_probe(root: str, label_set: str, dataset_id: str, config: ProbeConfig = ProbeConfig()) -> ProbeResult:
    data = load_probe_data(
        root,
        label_set,
        dataset_id,
        target=config.target,
        features=config.features,
        max_samples=config.max_samples,
        seed=config.seed,
    )
    return train_probe(data, config)


# ---------------------------------------------------------------------------------------------- output
def _edge(b: float) -> str:
    return "inf" if not math.isfinite(b) else f"{b:g}"


def format_comparison(results: Sequence[ProbeResult]) -> str:
    """Plain-text side-by-side table: L1 per dimension and the max-L1 histogram, each set + baseline."""
    if not results:
        return ""
    r0 = results[0]
    names = [f"{r.label_set} ({r.feature_kind})" for r in results] + ["mean baseline"]
    w = max(14, *(len(n) for n in names)) + 2
    lines = [
        f"probe: dataset {r0.dataset_id}, target {r0.target} action over each transition, "
        f"split by episode (seed {r0.seed})"
    ]
    for r in results:
        lines.append(
            f"  {r.label_set}: {r.n_train} train / {r.n_val} val labels "
            f"({r.episodes_train} / {r.episodes_val} episodes), features {r.feature_kind}"
        )
    lines.append("")
    lines.append("validation L1 per action dimension (raw units; lower is better)")
    lines.append("dim".ljust(8) + "".join(n.rjust(w) for n in names))
    dims = len(r0.l1)
    for d in range(dims):
        vals = [r.l1[d] if d < len(r.l1) else float("nan") for r in results] + [r0.baseline_l1[d]]
        lines.append(str(d).ljust(8) + "".join(f"{v:.4g}".rjust(w) for v in vals))
    means = [r.l1_mean for r in results] + [r0.baseline_l1_mean]
    lines.append("mean".ljust(8) + "".join(f"{v:.4g}".rjust(w) for v in means))
    lines.append("")
    lines.append("samples by max L1 over dimensions (in train-std units), share of validation samples")
    lines.append("bin".ljust(14) + "".join(n.rjust(w) for n in names))
    for i in range(len(r0.bins) - 1):
        label = f"[{_edge(r0.bins[i])}, {_edge(r0.bins[i + 1])})"
        vals = [r.hist[i] / max(r.n_val, 1) for r in results] + [r0.baseline_hist[i] / max(r0.n_val, 1)]
        lines.append(label.ljust(14) + "".join(f"{v:.1%}".rjust(w) for v in vals))
    if len(results) > 1:
        best = min(results, key=lambda r: r.l1_mean)
        lines.append("")
        lines.append(f"lowest mean L1: {best.label_set} ({best.l1_mean:.4g} vs baseline {r0.baseline_l1_mean:.4g})")
    return "\n".join(lines)
