"""Clips -> LAM batches: order, windowing, normalisation, prefetching, clips that do not fit the model.

The clips come from memory here (``factories.ClipList``); the pipeline's shard reader feeding the same
functions is tested against the mixture writer in tests/pipeline/lam/test_training_data.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from experiments.lam.synthetic import EMBODIMENTS, dataset_stats, make_samples
from pipeline.mixture.reader import SampleDecoder
from villax_models.lam.data import BatchLoader, ClipDataError, Normaliser, batch_indices, collate, step_generator

from .factories import ClipList


def test_batch_order_depends_only_on_seed_step_rank():
    n, b, w = 50, 4, 3
    per_epoch = n // (b * w)
    for step in range(3 * per_epoch):
        parts = [batch_indices(n, b, step, seed=7, rank=r, world=w) for r in range(w)]
        assert parts == [batch_indices(n, b, step, seed=7, rank=r, world=w) for r in range(w)]
        flat = sum(parts, [])
        assert len(set(flat)) == b * w  # ranks take disjoint parts of the global batch
    epoch0 = sum((batch_indices(n, b, s, 7, r, w) for s in range(per_epoch) for r in range(w)), [])
    assert len(set(epoch0)) == len(epoch0) == per_epoch * b * w  # no repeats inside an epoch
    assert batch_indices(n, b, 0, 7) != batch_indices(n, b, 0, 8)
    assert batch_indices(n, b, 0, 7) != batch_indices(n, b, per_epoch, 7)  # a new permutation per epoch
    # generators: pure functions of (seed, step, rank, stream)
    a = torch.rand(3, generator=step_generator(1, 2, 0, 1))
    assert torch.equal(a, torch.rand(3, generator=step_generator(1, 2, 0, 1)))
    assert not torch.equal(a, torch.rand(3, generator=step_generator(1, 2, 1, 1)))


def test_longer_clips_are_windowed_and_proprio_follows_the_window():
    """Mixture clips longer than the model's d_t: a T = d_t window at an offset, with the states and
    actions under exactly those frames (identity normalisation here)."""
    emb = EMBODIMENTS["synth_arm_b"]  # K = 4
    s = make_samples(emb, 1, 6, 1, seed=3)[0]
    got = ClipList([s]).read(0)
    K, o = 4, 2
    batch = collate([got], 4, 4, 3, 3, Normaliser(None), [o])
    assert torch.equal(batch["video"][0], torch.from_numpy(s["frames"][o : o + 4]))
    assert torch.equal(batch["states"][0, : 3 * K + 1], torch.from_numpy(s["state"][o * K : (o + 3) * K + 1]))
    assert torch.equal(batch["actions"][0, : 3 * K], torch.from_numpy(s["action"][o * K : (o + 3) * K]))
    assert int(batch["stride"][0]) == K and bool(batch["has_proprio"][0])
    no_ctx = collate([got], 4, 4, 3, 3, Normaliser(None), [o], context=False)
    assert int(no_ctx["dataset_index"][0]) == 0 and float(no_ctx["control_hz"][0]) == 0.0
    with pytest.raises(ValueError, match="offset"):
        collate([got], 4, 4, 3, 3, Normaliser(None), [3])


def test_normaliser_matches_the_mixture_reader_formula():
    stats = {"x": {"state": {"mean": [1.0, 2.0], "std": [0.5, 0.0]}, "action": None}}
    v = np.array([[2.0, 2.0], [0.0, 3.0]], np.float32)
    ours = Normaliser(stats)("x", "state", v)
    theirs = SampleDecoder(2, 1, 2, 2, stats)._norm("x", "state", v)
    assert np.array_equal(ours, theirs)
    assert np.array_equal(Normaliser(stats)("x", "action", v), v)  # no statistics: identity
    assert np.array_equal(Normaliser(stats)("y", "state", v), v)
    with pytest.raises(ClipDataError, match="stats for x/state have 2 dims"):
        Normaliser(stats)("x", "state", np.zeros((2, 3), np.float32))


def test_prefetching_loader_returns_exactly_the_direct_batches():
    samples = sum((make_samples(EMBODIMENTS[d], 2, 4, 2, seed=1) for d in ("synth_arm_a", "synth_human")), [])
    index = ClipList(samples)
    kw = dict(
        batch_size=3,
        seed=5,
        rank=0,
        world=1,
        d_t=3,
        max_stride=4,
        state_dim=3,
        action_dim=3,
        norm=Normaliser(dataset_stats(samples)),
        num_datasets=8,
    )
    direct = BatchLoader(index, prefetch=False, **kw)
    pre = BatchLoader(index, prefetch=True, **kw)
    try:
        for step in (0, 1, 2, 7, 3):  # in order and with jumps (a resumed run starts anywhere)
            a, b = direct.batch(step), pre.batch(step)
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    finally:
        pre.close()
        direct.close()


def test_clips_that_do_not_fit_the_model_name_the_clip():
    good = ClipList(make_samples(EMBODIMENTS["synth_arm_a"], 1, 4, 1, seed=0)).read(0)
    norm = Normaliser(None)
    with pytest.raises(ClipDataError, match=r"state/action dims 3/3 exceed .* 2/3"):
        collate([good], 4, 4, 2, 3, norm, [0])
    with pytest.raises(ClipDataError, match="stride 2 outside"):
        collate([good], 4, 1, 3, 3, norm, [0])
    with pytest.raises(ClipDataError, match="dataset_index 0 >= the model's num_datasets 0"):
        collate([good], 4, 4, 3, 3, norm, [0], num_datasets=0)
    short = dict(good, state=good["state"][:3])
    with pytest.raises(ClipDataError, match="state/action have 3/6 rows"):
        collate([short], 4, 4, 3, 3, norm, [0])
    with pytest.raises(ClipDataError, match="sample .*synth_arm_a.*: state/action dims"):
        collate([good], 4, 4, 2, 3, norm, [0])
    with pytest.raises(ClipDataError, match="no training clips"):
        BatchLoader(
            ClipList([]),
            batch_size=1,
            seed=0,
            rank=0,
            world=1,
            d_t=4,
            max_stride=4,
            state_dim=3,
            action_dim=3,
            norm=norm,
        )
