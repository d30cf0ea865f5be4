"""``write_shard`` decodes in one thread and encodes + appends in another: its tar, member index, errors and
counts must be exactly those of doing each sample in turn, whatever mix of good and bad samples it gets."""

from __future__ import annotations

import hashlib
import io
import threading
from collections import Counter

import pytest

from pipeline import faults
from pipeline.errors import BadInput
from pipeline.layout import MixtureLayout
from pipeline.mixture import codec
from pipeline.mixture import shards as S
from pipeline.mixture.draws import SplitShards, plan_mixture
from pipeline.mixture.prepare import prepare_in_memory
from pipeline.mixture.spec import load_spec
from pipeline.registry import load_registry
from pipeline.storage import StorageError
from pipeline.store import EpisodeStore
from tests.pipeline.mixture.factory import Ds, make_store, whole_segments, write_spec

REG = load_registry()
IMAGE = dict(size=[32, 32], encoding="jpeg", quality=90)


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """A store of 6 episodes (one video truncated: its samples cannot be decoded) and the samples of its
    one shard (shard_samples large), in draw order."""
    tmp = tmp_path_factory.mktemp("shards")
    root = tmp / "root"
    ids = make_store(root, [Ds("demo_rlds", [24] * 6)])
    whole_segments(root, "demo_rlds")
    bad = EpisodeStore(str(root)).episode_row("demo_rlds", ids["demo_rlds"][2])["videos"][0]["uri"]
    open(bad, "wb").write(open(bad, "rb").read()[:300])  # truncated MP4
    sp = write_spec(
        tmp / "m.yaml",
        "m",
        [dict(dataset_id="demo_rlds", weight=1)],
        seed=3,
        shard_samples=1000,
        split=dict(train=1.0, val=0.0),
        image=IMAGE,
    )
    spec = load_spec(sp, REG)
    prepared = prepare_in_memory(spec, REG, str(root), str(tmp / "out"))
    plan = plan_mixture(spec, REG, {k: p.inputs() for k, p in prepared.items()})
    episodes = {k: p.episodes for k, p in prepared.items() if p.episodes is not None}
    samples = SplitShards(plan, "train", episodes).samples(0)
    return str(root), tmp, samples, ids["demo_rlds"]


def _sequential(samples, steps):
    """The shard's bytes and facts written one sample at a time in this thread (the reference)."""
    buf = io.BytesIO()
    tw = codec.ShardTarWriter(buf, user=S.TAR_USER)
    errors, per = [], Counter()
    for s in samples:
        try:
            tw.write(S.sample_members(s, steps, IMAGE, "m", "train"))
        except (BadInput, IndexError) as exc:
            errors.append(f"{s['dataset_id']}/{s['episode_id']}@{s['t0']}: {exc}")
            continue
        per[s["dataset_id"]] += 1
    tw.close()
    data = buf.getvalue()
    return data, errors, dict(per)


def test_threaded_shard_is_the_sequential_one_byte_for_byte(planned, monkeypatch):
    root, tmp, samples, ids = planned
    steps = S.load_steps(root, samples)
    steps[("demo_rlds", ids[4])] = BadInput("short_steps", f"episode {ids[4]}: step table cut short", "", ids[4])
    monkeypatch.setattr(S, "load_steps", lambda root, samples: steps)  # an encode-side error besides the decode one
    want, want_errors, want_per = _sequential(samples, steps)
    assert len(want_errors) >= 4 and {ids[2], ids[4]} <= {e.split("@")[0].split("/")[1] for e in want_errors}

    layout = MixtureLayout(str(tmp / "out"))
    for ahead in (1, 2, 5):  # how far decoding runs ahead changes nothing
        monkeypatch.setattr(S, "ENCODE_AHEAD", ahead)
        info = S.write_shard(
            layout.shard("t"), layout.shard_index("t"), samples, root=root, image=IMAGE, mixture="m", split="train"
        )
        got = open(layout.shard("t"), "rb").read()
        assert got == want and info["sha256"] == hashlib.sha256(want).hexdigest() and info["bytes"] == len(want)
        assert info["errors"] == want_errors and info["per_dataset"] == want_per
        assert info["num_samples"] == len(samples) - len(want_errors)
        assert not [t for t in threading.enumerate() if t.name.startswith("shard-encode")]


def test_a_failure_while_encoding_fails_the_shard_and_leaves_no_file(planned, monkeypatch):
    root, tmp, samples, _ = planned
    calls = []

    def point(name):
        if name == "mixture.sample":
            calls.append(name)
            if len(calls) == 3:
                raise OSError(28, "No space left on device")

    monkeypatch.setattr(faults, "point", point)
    layout = MixtureLayout(str(tmp / "out-fail"))
    with pytest.raises(StorageError, match="No space left"):  # a full disk: infrastructure, names the shard
        S.write_shard(
            layout.shard("f"), layout.shard_index("f"), samples, root=root, image=IMAGE, mixture="m", split="train"
        )
    assert len(calls) == 3 and not [t for t in threading.enumerate() if t.name.startswith("shard-encode")]
    out = tmp / "out-fail" / "shards"
    assert not out.exists() or not any(out.iterdir())  # no tar, no index, no temporary file left behind
