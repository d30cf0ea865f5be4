"""The IDM labeler against ``LatentActionModel.idm`` on the full-resolution frames (no Ray, no video)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch

from pipeline.labeling.decode import ROW_SCHEMA, resize_frame, rows_from_frames
from pipeline.labeling.infer import IdmLabeler
from pipeline.labeling.plan import LabelSequence
from tests.pipeline.labeling.factory import frames as make_frames
from tests.pipeline.labeling.factory import tiny_checkpoint

TOL = 1e-5  # pre-VQ tokens / post-VQ vectors; codes must be equal


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "lam", seed=3)


def _label(labeler, seqs, full, mode, max_chunk_frames=256, check=False):
    rows = []
    for s, f in zip(seqs, full, strict=True):
        small = np.stack([resize_frame(x, labeler.cfg.resolution) for x in f])
        rows += rows_from_frames("d", f"u{s.episode_id}", s, small, mode, labeler.cfg.d_t, max_chunk_frames, check)
    out = labeler.label(pa.Table.from_pylist(rows, schema=ROW_SCHEMA)).to_pylist()
    by_seq = {}
    for r in out:
        by_seq.setdefault(r["episode_id"], []).append(r)
    res = []
    n, dim = labeler.cfg.num_learned_tokens, labeler.cfg.latent_dim
    for s in seqs:
        parts = sorted(by_seq[s.episode_id], key=lambda r: r["t"][0])
        t = np.concatenate([p["t"] for p in parts])
        codes = np.concatenate([np.reshape(p["codes"], (-1, n)) for p in parts])
        vec = (
            np.concatenate([np.reshape(p["code_vectors"], (-1, dim)) for p in parts]) if labeler.store_vectors else None
        )
        tok = np.concatenate([np.reshape(p["tokens"], (-1, dim)) for p in parts]) if labeler.store_tokens else None
        res.append((t, codes, vec, tok, parts))
    return res


def test_exact_equals_idm_on_full_resolution_frames(ckpt):
    labeler = IdmLabeler(ckpt, window_batch=5, store_vectors=True, store_tokens=True)
    model = labeler.model
    # n = 3 (< d_t: the release's height-padding quirk), 4 (= d_t), 11 and 17 (many windows); 2 strides
    lens = [(3, 1), (4, 1), (11, 2), (17, 1)]
    seqs = [LabelSequence(f"e{i}", 0, 5, 5 + n * k, 0, k) for i, (n, k) in enumerate(lens)]
    full = [make_frames(20 + i, s.n_frames, 40, 52) for i, s in enumerate(seqs)]
    for max_chunk in (256, 5):  # whole sequences, and chunks of 5 frames (windows split across rows)
        got = _label(labeler, seqs, full, "exact", max_chunk_frames=max_chunk)
        for s, f, (t, codes, vec, tok, parts) in zip(seqs, full, got, strict=True):
            ref = model.idm(torch.from_numpy(f), return_dict=True)
            assert t.tolist() == list(s.frames)[:-1]
            assert np.array_equal(codes, ref["indices"][0].numpy())
            np.testing.assert_allclose(tok, ref["tokens"][0][:, 0].numpy(), atol=TOL, rtol=0)
            np.testing.assert_allclose(vec, ref["vq_tokens"][0, :, 0].numpy(), atol=TOL, rtol=0)
            if max_chunk == 5 and s.n_frames > 5:
                assert len(parts) > 1


def test_fast_mode_agreement_is_reported(ckpt):
    labeler = IdmLabeler(ckpt, window_batch=64)
    seqs = [LabelSequence(f"e{i}", 0, 0, n, 0, 1) for i, n in enumerate((4, 13, 21))]
    full = [make_frames(40 + i, s.n_frames, 32, 32) for i, s in enumerate(seqs)]
    got = _label(labeler, seqs, full, "fast", check=True)
    d_t = labeler.cfg.d_t
    for s, f, (t, codes, _, _, parts) in zip(seqs, full, got, strict=True):
        ref = labeler.model.idm(torch.from_numpy(f), return_dict=True)["indices"][0].numpy()
        assert t.tolist() == list(range(s.n_frames - 1))
        # the first d_t - 1 transitions use the same window in both modes
        assert np.array_equal(codes[: d_t - 1], ref[: d_t - 1])
        (p,) = parts
        assert p["chk_transitions"] == s.n_frames - 1
        assert p["chk_transitions_agree"] == int((codes == ref).all(1).sum())
        assert p["chk_tokens_agree"] == int((codes == ref).sum())
        assert p["chk_ctx_transitions"] == max(0, s.n_frames - 1 - (d_t - 1))
    # n <= d_t: fast is exact
    assert got[0][4][0]["chk_transitions_agree"] == 3


def test_bad_rows_pass_through(ckpt):
    labeler = IdmLabeler(ckpt)
    s = LabelSequence("e", 0, 0, 9, 0, 1)
    bad = dict(
        dataset_id="d",
        unit_id="u",
        episode_id="e",
        segment_index=0,
        phase=0,
        stride=1,
        t0=0,
        lo=0,
        n_frames=0,
        seq_frames=9,
        resolution=32,
        frames=b"",
        windows=[],
        check=False,
        transitions=8,
        status="bad",
        reason="undecodable_video",
        message="x.mp4: junk",
        source_uri="x.mp4",
    )
    small = np.stack([resize_frame(x, 32) for x in make_frames(1, 9, 32, 32)])
    rows = rows_from_frames("d", "u", LabelSequence("f", 0, 0, 9, 0, 1), small, "exact", 4) + [bad]
    out = labeler.label(pa.Table.from_pylist(rows, schema=ROW_SCHEMA)).to_pylist()
    assert [r["status"] for r in out] == ["ok", "bad"]
    assert out[1]["codes"] is None and out[1]["transitions"] == 8 and out[1]["reason"] == "undecodable_video"
    assert len(out[0]["codes"]) == s.transitions * labeler.cfg.num_learned_tokens
    assert out[0]["code_vectors"] is None and out[0]["tokens"] is None
