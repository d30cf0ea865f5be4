"""The probing protocol on data whose actions are known: latents that encode the action beat the mean
baseline, latents that do not are no better; targets, split and determinism checked exactly."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.errors import VillaxError
from pipeline.query.label_probe import (
    ProbeConfig,
    format_comparison,
    load_probe_data,
    run_probe,
    split_by_episode,
    train_probe,
    transition_actions,
)
from tests.pipeline.query import factory as F

N_EP, EP_LEN, DA = 16, 40, 3


def _actions(ep: int, n: int, dim: int) -> np.ndarray:
    return np.random.default_rng(1000 + ep).uniform(-1, 1, (n, dim)).astype(np.float32)


def _target(ep: int, t: int, K: int) -> np.ndarray:
    return _actions(ep, EP_LEN, DA)[t : t + K].mean(0)


@pytest.fixture(scope="module")
def probe_root(tmp_path_factory):
    """bridge (K=2): 16 episodes of 40 steps with random actions, no frames. Label sets:
    good  - pre-VQ tokens = W @ target + small noise (n=2, d=4), codes quantise dims 0 and 1
    codes - only codes (no tokens, no vectors): dims 0, 1 quantised into 16 bins, dim 2 absent
    noise - random codes and random tokens"""
    root = str(tmp_path_factory.mktemp("probe"))
    ds = F.DsSpec("bridge", [EP_LEN] * N_EP, 3, DA, (), [[(0, EP_LEN)]] * N_EP, action_fn=_actions)
    w = F.make_world(root, [ds], with_frames=False)
    K = w.strides["bridge"]
    Wm = np.random.default_rng(7).normal(size=(8, DA)).astype(np.float32)
    rng = np.random.default_rng(3)

    def q(v):  # 16 bins over [-1, 1]
        return int(np.clip((v + 1) / 2 * 16, 0, 15))

    def good_codes(idx, ep, t):
        y = _target(ep, t, K)
        return [q(y[0]), q(y[1])]

    def good_tokens(idx, ep, t):
        return Wm @ _target(ep, t, K) + rng.normal(0, 0.01, 8)

    F.label_world(w, "good", code_fn=good_codes, tokens_fn=good_tokens, with_vectors=False)
    F.label_world(w, "codes", code_fn=good_codes, with_vectors=False)
    noise_rng = np.random.default_rng(5)
    F.label_world(
        w,
        "noise",
        code_fn=lambda i, e, t: noise_rng.integers(0, 16, 2).tolist(),
        tokens_fn=lambda i, e, t: noise_rng.normal(size=8),
        with_vectors=False,
    )
    return dict(root=root, world=w, K=K)


CFG = ProbeConfig(steps=400, hidden=64, seed=0)


def test_transition_targets():
    a = np.arange(12, dtype=np.float32).reshape(6, 2)
    t, tn = np.array([0, 2, 4, 5]), np.array([2, 4, 6, 7])
    y, ok = transition_actions(a, t, tn, "mean")
    assert ok.tolist() == [True, True, True, False]
    np.testing.assert_allclose(y[:3], [[1, 2], [5, 6], [9, 10]])
    y, _ = transition_actions(a, t, tn, "sum")
    np.testing.assert_allclose(y[:3], [[2, 4], [10, 12], [18, 20]])
    y, _ = transition_actions(a, t, tn, "first")
    np.testing.assert_allclose(y[:3], [[0, 1], [4, 5], [8, 9]])


def test_load_probe_data_joins_the_right_actions(probe_root):
    w, K = probe_root["world"], probe_root["K"]
    d = load_probe_data(probe_root["root"], "good", "bridge")
    assert d.feature_kind == "tokens" and d.x.shape[1] == 8 and d.y.shape[1] == DA
    assert len(d.x) == N_EP * (EP_LEN - K) and d.skipped == 0
    # every target equals the mean of the K native actions of its episode at its t (rows sorted by episode, t)
    order = sorted((w.ep_number("bridge", e), e) for e in set(d.episode_id.tolist()))
    eid = order[3][1]
    rows = np.flatnonzero(d.episode_id == eid)
    np.testing.assert_allclose(d.y[rows[5]], _target(order[3][0], 5, K), rtol=1e-6)
    c = load_probe_data(probe_root["root"], "codes", "bridge")
    assert c.feature_kind == "vectors" and c.x.shape[1] == 2 * F.CODE_DIM  # codebook of the manifest
    o = load_probe_data(probe_root["root"], "codes", "bridge", features="onehot")
    assert o.x.shape[1] == 2 * 16 and (o.x.sum(1) == 2).all()


def test_split_is_by_episode_and_stable():
    eps = np.array([f"e{i // 5}" for i in range(50)], dtype=object)
    val = split_by_episode(eps, 0.3, seed=0)
    assert 0 < val.sum() < 50
    for e in set(eps.tolist()):  # whole episodes on one side
        assert len(set(val[eps == e].tolist())) == 1
    assert (split_by_episode(eps, 0.3, seed=0) == val).all()
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_by_episode(np.array(["a", "a"], dtype=object), 0.3, 0)


def test_probe_beats_baseline_only_with_informative_latents(probe_root):
    root = probe_root["root"]
    good = run_probe(root, "good", "bridge", CFG)
    noise = run_probe(root, "noise", "bridge", CFG)
    codes = run_probe(root, "codes", "bridge", ProbeConfig(steps=400, hidden=64, seed=0, features="onehot"))
    assert good.n_val > 0 and good.episodes_val >= 1 and good.n_train + good.n_val == N_EP * (EP_LEN - probe_root["K"])
    # tokens encode the whole action: far below the baseline on every dimension
    assert all(g < 0.5 * b for g, b in zip(good.l1, good.baseline_l1, strict=True)), (good.l1, good.baseline_l1)
    # codes quantise dims 0 and 1 (bin width 1/8: L1 <= ~1/16 + fit), dim 2 is not encoded
    assert codes.l1[0] < 0.5 * codes.baseline_l1[0] and codes.l1[1] < 0.5 * codes.baseline_l1[1]
    assert codes.l1[2] > 0.8 * codes.baseline_l1[2]
    # random latents: no better than the mean (within noise)
    assert noise.l1_mean > 0.9 * noise.baseline_l1_mean
    # histogram: counts add up to n_val; the good probe puts more samples in the lowest bins
    assert sum(good.hist) == good.n_val == sum(good.baseline_hist)
    assert sum(good.hist[:3]) > sum(good.baseline_hist[:3])
    text = format_comparison([good, noise])
    assert "good (tokens)" in text and "noise (tokens)" in text
    assert "mean baseline" in text and "lowest mean L1: good" in text


def test_probe_is_deterministic(probe_root):
    data = load_probe_data(probe_root["root"], "good", "bridge")
    a = train_probe(data, ProbeConfig(steps=60, hidden=32, seed=3))
    b = train_probe(data, ProbeConfig(steps=60, hidden=32, seed=3))
    assert a.l1 == b.l1 and a.hist == b.hist
    c = train_probe(data, ProbeConfig(steps=60, hidden=32, seed=4))
    assert c.l1 != a.l1


def test_probe_refuses_human_video(tmp_path):
    human = F.DsSpec("demo_ego", [10, 10], 0, 0, (), [[(0, 10)], [(0, 10)]])
    w = F.make_world(str(tmp_path), [human], with_frames=False)
    F.label_world(w, "v")
    with pytest.raises(VillaxError, match="no robot actions"):
        run_probe(str(tmp_path), "v", "demo_ego", CFG)
