"""End-to-end builds on a tiny store (in process, no Ray; the Ray and object-store paths: test_object_store.py
and the stage test)."""

import hashlib
import json
import os
import tarfile

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pipeline.cli.mixture import app as mixture_app
from pipeline.errors import ConfigError
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.mixture import edit
from pipeline.mixture.build import build_mixture
from pipeline.mixture.draws import episode_selected, split_of
from pipeline.mixture.reader import mixture_dataset
from pipeline.mixture.spec import load_spec
from pipeline.mixture.stats import BINS, compute_stats
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore
from tests.pipeline.mixture.factory import Ds, make_store, step_value, whole_segments, write_segments, write_spec

REG = load_registry()
QUIET = dict(log=lambda m: None)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix") / "root"
    ids = make_store(
        root,
        [
            Ds("demo_rlds", [30] * 8 + [5]),
            Ds("demo_ego", [40] * 5, proprio=False),
            Ds("fractal20220817_data", [12] * 6, state_dim=4, action_dim=3),
            Ds("bridge", [20] * 2),
        ],
        units_per_dataset=2,
    )
    r = ids["demo_rlds"]
    # demo_rlds: two episodes split in two kept segments, one trimmed; the 5-step one is shorter than a clip
    write_segments(
        root,
        "demo_rlds",
        [(r[0], 0, 0, 12), (r[0], 1, 16, 30), (r[1], 0, 2, 30)] + [(e, 0, 0, 30) for e in r[2:8]] + [(r[8], 0, 0, 5)],
    )
    whole_segments(root, "demo_ego")
    whole_segments(root, "fractal20220817_data")
    # bridge: ingested, but no quality output; something_something_v2: not ingested
    return root, ids


def spec_file(tmp_path, name="m", **top):
    ds = top.pop(
        "datasets",
        [
            dict(dataset_id="demo_rlds", weight=50),
            dict(dataset_id="fractal20220817_data", weight=20),
            dict(dataset_id="bridge", weight=5),
            dict(dataset_id="something_something_v2", weight=5),
        ],
    )
    top.setdefault("split", dict(train=0.75, val=0.25))
    return write_spec(tmp_path / f"{name}.yaml", name, ds, seed=5, shard_samples=10, **top)


def tars(out):
    return sorted(n for n in os.listdir(MixtureLayout(out).shards_dir) if n.endswith(".tar"))


def shard_members(path):
    with tarfile.open(path) as t:
        return [(m.name, m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in t]


def json_of_shards(out, split=None):
    recs = []
    m = json.load(open(MixtureLayout(out).manifest))
    for s in m["shards"]:
        if split and s["split"] != split:
            continue
        with tarfile.open(MixtureLayout(out).resolve(s["path"])) as t:
            recs += [json.loads(t.extractfile(x).read()) for x in t if x.name.endswith(".json")]
    return recs


def test_incremental_rebuild_determinism_and_bad_input(store, tmp_path):
    root, ids = store
    sp = spec_file(tmp_path)
    spec = load_spec(sp, REG)
    with pytest.raises(ConfigError, match="strict build"):
        build_mixture(spec, REG, str(root), str(tmp_path / "strict"), strict=True, **QUIET)
    assert not os.path.exists(MixtureLayout(str(tmp_path / "strict")).manifest)

    r1 = build_mixture(spec, REG, str(root), **QUIET)
    d = r1.details
    assert d["clip_index"] == dict(reused=[], built=["demo_rlds", "fractal20220817_data"])
    notes = " | ".join(r1.manifest["notes"])
    assert "bridge: no kept segments" in notes and "run the quality stage" in notes
    assert "something_something_v2: not ingested" in notes
    assert "demo_rlds: 1 episode(s) shorter than one clip (7 steps = 4 frames at K=2)" in notes
    assert d["datasets"]["bridge"]["status"] == "no_segments"
    assert d["datasets"]["something_something_v2"]["status"] == "not_ingested"
    out = d["out"]
    names = tars(out)
    assert names[0] == "train-000000.tar" and any(n.startswith("val-") for n in names)
    for _, mtime, uid, gid, uname, gname, mode in shard_members(MixtureLayout(out).shard("train-000000")):
        assert (mtime, uid, gid, uname, gname, mode) == (0, 0, 0, "villax", "villax", 0o444)

    # realised shares: among the datasets that have clips, within 1/N of the renormalised weights
    m = r1.manifest
    n_train = m["splits"][0]["num_samples"]
    w = {x["dataset_id"]: x["weight"] for x in m["datasets"] if x["clips_available"]}
    for x in m["datasets"]:
        want = w.get(x["dataset_id"], 0) / sum(w.values())
        assert abs(x["realised_share"] - want) <= 1 / n_train + 1e-12, x

    # no split leak: no episode in both splits
    train_eps = {r["episode_id"] for r in json_of_shards(out, "train")}
    val_eps = {r["episode_id"] for r in json_of_shards(out, "val")}
    assert train_eps and val_eps and not train_eps & val_eps
    for r in json_of_shards(out):
        assert split_of(r["episode_id"], 5, 0.25) == r["split"]

    # one weight changes: every clip index and all statistics are reused, the shards are rewritten
    edit.edit_file(sp, edit.set_weight, REG, dataset_id="demo_rlds", weight=30)
    r2 = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert r2.details["clip_index"] == dict(reused=["demo_rlds", "fractal20220817_data"], built=[])
    assert r2.details["stats"] == dict(reused=["demo_rlds", "fractal20220817_data"], computed=[])
    assert r2.details["shards"]["written"]

    # a dataset is added: only its clip index and statistics are built
    edit.edit_file(sp, edit.add_dataset, REG, dataset_id="demo_ego", weight=30)
    r3 = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert r3.details["clip_index"] == dict(reused=["demo_rlds", "fractal20220817_data"], built=["demo_ego"])
    assert r3.details["stats"]["computed"] == ["demo_ego"]
    assert len(os.listdir(MixtureLayout(out).clip_index_dir)) == 3

    # nothing changed: every shard is reused; a deleted shard is the only one rewritten
    r4 = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert r4.details["shards"]["written"] == [] and r4.manifest["shards"] == r3.manifest["shards"]
    os.remove(MixtureLayout(out).shard("train-000001"))
    r5 = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert r5.details["shards"]["written"] == ["train-000001"]
    assert r5.manifest["shards"] == r3.manifest["shards"]

    # determinism: a fresh build elsewhere gives byte-identical shards
    r6 = build_mixture(load_spec(sp, REG), REG, str(root), str(tmp_path / "again"), **QUIET)
    assert [s["sha256"] for s in r6.manifest["shards"]] == [s["sha256"] for s in r3.manifest["shards"]]
    for s in r6.manifest["shards"]:
        data = open(MixtureLayout(str(tmp_path / "again")).resolve(s["path"]), "rb").read()
        assert hashlib.sha256(data).hexdigest() == s["sha256"] and len(data) == s["bytes"]
    assert r6.manifest["fingerprint"] == r3.manifest["fingerprint"]

    # fewer, larger shards: the old ones the manifest no longer lists are deleted
    text = open(sp).read().replace("shard_samples: 10", "shard_samples: 1000")
    open(sp, "w").write(text)
    r7 = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert tars(out) == ["train-000000.tar", "val-000000.tar"]
    assert sorted(os.listdir(MixtureLayout(out).shards_dir)) == [
        "train-000000.index.json",
        "train-000000.tar",
        "val-000000.index.json",
        "val-000000.tar",
    ]
    assert "shards/train-000002.tar" in r7.details["shards"]["deleted"]
    assert r7.details["clip_index"]["built"] == []


def test_shard_round_trip_with_webdataset_and_dataloader(store, tmp_path):
    root, ids = store
    sp = spec_file(
        tmp_path,
        "rt",
        datasets=[
            dict(dataset_id="demo_rlds", weight=2),
            dict(dataset_id="demo_ego", weight=1),
            dict(dataset_id="fractal20220817_data", weight=1),
        ],
    )
    rep = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    out = rep.details["out"]
    m = rep.manifest
    assert m["max_stride"] == 3 and m["max_state_dim"] == 4 and m["max_action_dim"] == 3
    st = EpisodeStore(str(root))
    steps = {}
    seen = []
    for split in ("train", "val"):
        loader = torch.utils.data.DataLoader(mixture_dataset(out, split), batch_size=4, num_workers=2)
        for b in loader:
            for i, key in enumerate(b["key"]):
                seen.append(key)
                ds, eid, K = b["dataset_id"][i], b["episode_id"][i], int(b["stride"][i])
                fi = b["frame_indices"][i].numpy()
                t0 = int(fi[0])
                assert list(fi) == [t0 + j * K for j in range(4)]
                assert K == REG.get(ds).frame_stride and int(b["dataset_index"][i]) == REG.get(ds).index
                assert float(b["control_hz"][i]) == REG.get(ds).control_hz
                assert b["video"][i].shape == (4, 32, 32, 3) and b["video"].dtype == torch.uint8
                red = b["video"][i][:, :, :, 0].float().mean(dim=(1, 2)).numpy()
                assert np.abs(red - [step_value(t) for t in fi]).max() < 6, (red, fi)
                if ds == "demo_ego":
                    assert not b["has_proprio"][i] and not b["future_mask"][i].any()
                    assert b["states"][i].abs().sum() == 0
                    continue
                if (ds, eid) not in steps:
                    t = st.episode_steps(ds, eid)
                    steps[(ds, eid)] = (
                        np.array(t["state"].to_pylist(), np.float32),
                        np.array(t["action"].to_pylist(), np.float32),
                    )
                S, A = steps[(ds, eid)]
                dsd, dad = S.shape[1], A.shape[1]
                assert int(b["state_dim"][i]) == dsd and int(b["action_dim"][i]) == dad
                states, actions = b["states"][i].numpy(), b["actions"][i].numpy()
                span = 3 * K + 1
                np.testing.assert_array_equal(states[:span, :dsd], S[t0 : t0 + span])  # native-rate states
                np.testing.assert_array_equal(actions[: span - 1, :dad], A[t0 : t0 + span - 1])
                assert not states[span:].any() and not states[:, dsd:].any()  # zero padding
                fs, fa = b["future_states"][i].numpy(), b["future_actions"][i].numpy()
                mask = b["future_mask"][i].numpy()
                for j in range(3):  # transition j: q_{t+1..t+K}, a_{t..t+K-1}, t = t0 + jK
                    t = t0 + j * K
                    np.testing.assert_array_equal(b["frame_states"][i][j, :dsd].numpy(), S[t])
                    for k in range(3):
                        assert mask[j, k] == (k < K)
                        if k < K:
                            np.testing.assert_array_equal(fs[j, k, :dsd], S[t + k + 1])
                            np.testing.assert_array_equal(fa[j, k, :dad], A[t + k])
                        else:
                            assert not fs[j, k].any() and not fa[j, k].any()
    stats = json.load(open(MixtureLayout(out).stats))["datasets"]
    for smp in mixture_dataset(out, "train", normalise=True):  # per-dataset normalisation
        if smp["dataset_id"] == "demo_ego":
            continue
        raw = next(b for b in mixture_dataset(out, "train") if b["key"] == smp["key"])
        s = stats[smp["dataset_id"]]["state"]
        dsd = int(smp["state_dim"])
        span = 3 * int(smp["stride"]) + 1
        want = (raw["states"][:span, :dsd].numpy() - np.array(s["mean"])) / np.maximum(s["std"], 1e-6)
        np.testing.assert_allclose(smp["states"][: len(want), :dsd].numpy(), want, rtol=1e-5, atol=1e-5)
        break
    assert len(seen) == sum(s["num_samples"] for s in m["shards"])  # every sample exactly once
    assert len(set(seen)) == len(seen)
    assert {k.split("_")[0] for k in seen} == {"0000", "0900", "0901"}  # shuffled across datasets
    first = json_of_shards(out, "train")[:10]
    assert len({r["dataset_id"] for r in first}) > 1


def test_stats_match_numpy_over_the_same_steps(store, tmp_path):
    root, ids = store
    sp = spec_file(tmp_path, "st", datasets=[dict(dataset_id="demo_rlds", weight=1, fraction=0.8)])
    rep = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    stats = json.load(open(MixtureLayout(rep.details["out"]).stats))["datasets"]["demo_rlds"]
    r = ids["demo_rlds"]
    segs = {(r[0], 0, 12), (r[0], 16, 30), (r[1], 2, 30)}
    segs |= {(e, 0, 30) for e in ids["demo_rlds"][2:8]} | {(ids["demo_rlds"][8], 0, 5)}
    st = EpisodeStore(str(root))
    xs, us = [], []
    for e, a, b in sorted(segs):
        if split_of(e, 5, 0.25) != "train" or not episode_selected(e, 5, 0.8):
            continue
        t = st.episode_steps("demo_rlds", e)
        xs.append(np.array(t["state"].to_pylist())[a:b])
        us.append(np.array(t["action"].to_pylist())[a:b])
    for key, x in (("state", np.concatenate(xs)), ("action", np.concatenate(us))):
        s = stats[key]
        assert s["count"] == len(x)
        np.testing.assert_allclose(s["mean"], x.mean(0), rtol=0, atol=1e-9)
        np.testing.assert_allclose(s["std"], x.std(0), rtol=0, atol=1e-9)
        np.testing.assert_array_equal(s["min"], x.min(0))
        np.testing.assert_array_equal(s["max"], x.max(0))
        width = (x.max(0) - x.min(0)) / BINS
        for q, name in ((0.01, "q01"), (0.99, "q99")):
            lo = np.quantile(x, q, axis=0, method="lower")  # x_(floor(q(n-1)))
            assert (np.abs(np.asarray(s[name]) - lo) <= width + 1e-9).all(), (key, name, s[name], lo, width)


def test_compute_stats_streaming_against_numpy():
    rng = np.random.default_rng(0)
    xs = [rng.normal(size=(n, 3)) * [1, 10, 0.1] + [0, 5, -2] for n in (500, 1, 2000, 37)]
    st = compute_stats(lambda: ({"state": x, "action": None} for x in xs))
    x = np.concatenate(xs)
    np.testing.assert_allclose(st["state"]["mean"], x.mean(0), atol=1e-12)
    np.testing.assert_allclose(st["state"]["std"], x.std(0), atol=1e-12)
    width = (x.max(0) - x.min(0)) / BINS
    for q, name in ((0.01, "q01"), (0.99, "q99")):
        lo, hi = np.quantile(x, q, axis=0, method="lower"), np.quantile(x, q, axis=0, method="higher")
        est = np.asarray(st["state"][name])
        assert (np.abs(est - lo) <= width + 1e-12).all()  # the documented bound
        assert (np.abs(est - np.quantile(x, q, axis=0)) <= width + (hi - lo) + 1e-12).all()
    assert st["action"] is None


def test_show_with_root_lists_clips_and_bad_input_and_writes_nothing(store, tmp_path):
    root, _ = store
    sp = spec_file(tmp_path, "shown")
    r = CliRunner().invoke(mixture_app, ["show", sp, "--root", str(root)])
    assert r.exit_code == 0, r.output
    row = next(line for line in r.output.splitlines() if line.startswith("demo_rlds "))
    # dataset, index, kind, Hz, K, weight, share, fraction, episodes, clips avail, draws, realised, status
    # clips available: 1+2+4 from the split/trimmed ones + 6 x 4
    assert row.split()[:10] == ["demo_rlds", "900", "robot", "5", "2", "50", "62.50%", "1", "9", "31"]
    assert "note: bridge: no kept segments" in r.output and "note: something_something_v2: not ingested" in r.output
    assert "shorter than one clip" in r.output
    assert not os.path.exists(StoreLayout(str(root)).mixture_dir("shown"))


def test_a_mixture_without_any_clips_fails_before_writing_shards(store, tmp_path):
    root, _ = store
    sp = spec_file(tmp_path, "empty", datasets=[dict(dataset_id="bridge", weight=1), dict(dataset_id="kuka", weight=1)])
    with pytest.raises(ConfigError, match="no train samples to draw: bridge: no kept segments"):
        build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    out = MixtureLayout(StoreLayout(str(root)).mixture_dir("empty"))  # only preparation markers: no shard, no manifest
    assert not any(os.path.exists(p) for p in (out.manifest, out.shards_dir, out.units))


def test_an_unreadable_video_drops_its_samples_with_a_note_not_the_build(tmp_path):
    root = tmp_path / "root"
    ids = make_store(root, [Ds("demo_rlds", [20, 20, 20])])
    whole_segments(root, "demo_rlds")
    bad = EpisodeStore(str(root)).episode_row("demo_rlds", ids["demo_rlds"][1])["videos"][0]["uri"]
    open(bad, "wb").write(open(bad, "rb").read()[:200])  # truncated MP4
    sp = spec_file(tmp_path, "bad", datasets=[dict(dataset_id="demo_rlds", weight=1)], split=dict(train=1.0, val=0.0))
    rep = build_mixture(load_spec(sp, REG), REG, str(root), **QUIET)
    assert rep.details["sample_errors"] == 3 and rep.details["samples"]["train"] == 6
    assert any("could not be read and were left out" in n and ids["demo_rlds"][1] in n for n in rep.manifest["notes"])
    assert {r["episode_id"] for r in json_of_shards(rep.details["out"])} == {ids["demo_rlds"][0], ids["demo_rlds"][2]}
