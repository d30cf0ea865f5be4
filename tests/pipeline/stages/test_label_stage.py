"""The ``label`` stage end to end on a tiny store (Ray Data, the session Ray)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from pipeline import schema, storage, video
from pipeline.engine import RunContext
from pipeline.errors import VillaxError
from pipeline.frames import video_ref
from pipeline.labeling import label_files, manifest, quarantine_files
from pipeline.labeling.checkpoint import checkpoint_hash
from pipeline.labeling.manifest import LabelSetMismatch
from pipeline.layout import StoreLayout
from pipeline.stages.label import LabelConfig, LabelStage
from pipeline.store import EpisodeStore
from tests.pipeline.labeling.factory import build_store, tiny_checkpoint
from villax_models.lam import LatentActionModel

TOL = 1e-5


@pytest.fixture(scope="module")
def world(tmp_path_factory, ray_cluster):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # see tests/pipeline/labeling/conftest.py
    tmp = tmp_path_factory.mktemp("label")
    info = build_store(tmp)
    info["ckpt"] = tiny_checkpoint(tmp / "ckpt", seed=1)
    info["ctx"] = RunContext(workdir=str(tmp), registry_files=(info["registry"],), quiet=True)
    info["exact"] = LabelStage().run(
        LabelConfig(
            root=info["root"],
            checkpoint=info["ckpt"],
            label_set="exact",
            store_vectors=True,
            store_tokens=True,
            window_batch=7,
        ),
        info["ctx"],
    )
    yield info
    torch.set_num_threads(threads)


def read_set(root: str, label_set: str, datasets=None) -> pa.Table:
    """The committed rows of a label set (files from the unit markers, as every reader takes them)."""
    return pa.concat_tables([schema.read(f, "latent_label") for f in label_files(root, label_set, datasets)])


def keys(t: pa.Table) -> list[tuple]:
    return list(zip(*(t[c].to_pylist() for c in ("dataset_id", "episode_id", "segment_index", "phase", "t"))))


def test_exact_mode_equals_idm_on_the_decoded_segment(world):
    """Every kept segment: labels == model.idm(all decoded frames of the segment at stride K)."""
    model = LatentActionModel.from_pretrained(world["ckpt"])
    t = read_set(world["root"], "exact")
    rows = {}
    for r in t.to_pylist():
        rows.setdefault((r["dataset_id"], r["episode_id"], r["segment_index"]), []).append(r)
    checked = 0
    for ds, k in (("lab_robot", 3), ("lab_human", 2)):
        eps = {e["episode_id"]: e for e in EpisodeStore(world["root"]).episodes(ds).to_pylist()}
        for s in world["segments"][ds]:
            if s["episode_id"] == world["ids"].get("broken"):
                continue
            idx = list(range(s["start_step"], s["end_step"], k))
            got = sorted(rows.get((ds, s["episode_id"], s["segment_index"]), []), key=lambda r: r["t"])
            if len(idx) < 2:
                assert got == []
                continue
            ref = video_ref(eps[s["episode_id"]])
            frames = video.read_frames(
                ref["uri"], idx, start_s=ref["start_s"], end_s=ref["end_s"], decoder="pyav"
            ).frames
            out = model.idm(torch.from_numpy(frames), return_dict=True)
            assert [r["t"] for r in got] == idx[:-1] and [r["t_next"] for r in got] == idx[1:]
            assert all(r["stride"] == k and r["phase"] == 0 for r in got)
            assert np.array_equal(np.array([r["codes"] for r in got]), out["indices"][0].numpy())
            np.testing.assert_allclose(
                np.array([r["tokens"] for r in got]), out["tokens"][0][:, 0].numpy(), atol=TOL, rtol=0
            )
            np.testing.assert_allclose(
                np.array([r["code_vectors"] for r in got]), out["vq_tokens"][0, :, 0].numpy(), atol=TOL, rtol=0
            )
            checked += len(got)
    assert checked == world["exact"].count_out > 50
    assert len(set(keys(t))) == len(t)


def test_counts_quarantine_and_not_eligible(world):
    res = world["exact"]
    d = res.details
    assert res.count_in == res.count_out + res.count_quarantined and d["reconciles"]
    robot = d["datasets"]["lab_robot"]
    assert robot["quarantined"] == 9 and robot["quarantined_episodes"] == 1  # 'broken': 30 steps, K=3
    assert robot["quarantine_reasons"] == {"undecodable_video": 1}
    assert robot["not_eligible"] == {"shorter_than_one_transition": 1}  # 'short': [0, 3) at K=3
    q = pa.concat_tables([schema.read(f, "quarantine") for f in quarantine_files(world["root"], "exact")]).to_pylist()
    assert [(r["stage"], r["episode"], r["reason"]) for r in q] == [
        ("label", world["ids"]["broken"], "undecodable_video")
    ]
    assert world["ids"]["broken"] in q[0]["message"] or ".mp4" in q[0]["message"]
    assert res.throughput and res.throughput_unit == "frames/s" and d["rows_per_s"] > 0
    man = manifest.read(world["root"], "exact")
    assert man["datasets"]["lab_robot"]["labeled"] == robot["labeled"]
    assert man["datasets"]["lab_robot"]["phases"]["0"]["quarantined"] == 9


def test_rerun_skips_complete_units(world):
    parts = label_files(world["root"], "exact", ["lab_robot"])
    before = {p: Path(p).stat().st_mtime_ns for p in parts}
    res = LabelStage().run(
        LabelConfig(
            root=world["root"], checkpoint=world["ckpt"], label_set="exact", store_vectors=True, store_tokens=True
        ),
        world["ctx"],
    )
    assert res.details["units_run"] == 0 and res.count_out == world["exact"].count_out
    assert {p: Path(p).stat().st_mtime_ns for p in parts} == before


def test_manifest_codebook_and_hash(world):
    man = manifest.read(world["root"], "exact")
    assert man["checkpoint"]["hash"] == checkpoint_hash(world["ckpt"]) == world["exact"].details["checkpoint_hash"]
    assert man["lam_config"]["d_t"] == 4 and man["codebook"]["n_codes"] == 16 and man["mode"] == "exact"
    t = read_set(world["root"], "exact").slice(0, 20)
    codes = np.array(t["codes"].to_pylist())
    np.testing.assert_allclose(manifest.expand_codes(man, codes), np.array(t["code_vectors"].to_pylist()), atol=1e-6)
    assert set(t["checkpoint_hash"].to_pylist()) == {man["checkpoint"]["hash"]}


def test_all_phases_fast_mode_and_agreement(world):
    res = LabelStage().run(
        LabelConfig(
            root=world["root"],
            checkpoint=world["ckpt"],
            label_set="fast",
            mode="fast",
            phases="all",
            agreement_fraction=1.0,
            datasets=["lab_robot"],
        ),
        world["ctx"],
    )
    t = read_set(world["root"], "fast", ["lab_robot"])
    ks = keys(t)
    assert len(set(ks)) == len(ks) == res.count_out
    for s in world["segments"]["lab_robot"]:
        if s["episode_id"] == world["ids"]["broken"]:
            continue
        got = sorted(r[4] for r in ks if r[1] == s["episode_id"] and r[2] == s["segment_index"])
        assert got == [x for x in range(s["start_step"], s["end_step"]) if x + 3 < s["end_step"]]  # every frame
    ag = res.details["agreement"]
    assert ag["transitions"] == res.count_out and 0 <= ag["transition_agreement"] <= 1
    assert manifest.read(world["root"], "fast")["agreement"]["transitions"] == ag["transitions"]
    # phase 0 of fast mode: the first d_t - 1 = 3 transitions of each segment equal exact mode's
    exact = read_set(world["root"], "exact")
    ex = dict(zip(keys(exact), exact["codes"].to_pylist()))
    fa = dict(zip(ks, t["codes"].to_pylist()))
    for s in world["segments"]["lab_robot"]:
        for x in range(s["start_step"], min(s["end_step"], s["start_step"] + 9), 3):
            k = ("lab_robot", s["episode_id"], s["segment_index"], 0, x)
            if k in ex:
                assert fa[k] == ex[k]


def test_official_layout_checkpoint_and_refusals(world, tmp_path):
    ck = tiny_checkpoint(tmp_path / "official", seed=2, official=True)
    assert sorted(p.name for p in Path(ck).iterdir()) == ["model.safetensors", "model_config.json"]
    res = LabelStage().run(
        LabelConfig(root=world["root"], checkpoint=ck, label_set="official", datasets=["lab_human"]), world["ctx"]
    )
    assert res.count_out == 20 and res.count_quarantined == 0
    for f in label_files(world["root"], "official", ["lab_human"]):
        schema.read(f, "latent_label")
    with pytest.raises(LabelSetMismatch, match="was made by checkpoint"):
        LabelStage().run(LabelConfig(root=world["root"], checkpoint=ck, label_set="exact"), world["ctx"])
    with pytest.raises(LabelSetMismatch, match="mode 'exact'"):
        LabelStage().run(
            LabelConfig(root=world["root"], checkpoint=ck, label_set="official", mode="fast"), world["ctx"]
        )


def test_bad_checkpoint_is_one_clear_error(world, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "model_config.json").write_text(json.dumps({"architecture": "IgorModel", "config": {"patch_size": 7}}))
    (bad / "model.safetensors").write_bytes(b"\x80\x04not safetensors")
    for path in (bad, tmp_path / "nowhere"):
        with pytest.raises(VillaxError) as ei:
            LabelStage().run(LabelConfig(root=world["root"], checkpoint=str(path), label_set="x"), world["ctx"])
        msg = str(ei.value)
        assert "\n" not in msg and str(path) in msg and "does not load" in msg
    assert not storage.exists(StoreLayout(world["root"]).label_manifest("x"))
