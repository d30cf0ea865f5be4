"""A built mixture as LAM training data: what the training loop reads agrees with the mixture's own reader,
and the stage finds the train shards through the manifest wherever the mixture lives (local or S3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import webdataset as wds

from pipeline import storage
from pipeline.errors import ConfigError
from pipeline.lam.job import training_data
from pipeline.layout import MixtureLayout, StoreLayout
from pipeline.mixture.manifest import read_manifest, shard_urls
from pipeline.mixture.reader import SampleDecoder
from villax_models.lam.data import Normaliser, collate
from villax_models.lam.proprio import proprio_targets
from villax_models.lam.train_config import TrainConfig

from .factory import real_mixture


@pytest.fixture(scope="module")
def mixture(tmp_path_factory):
    return real_mixture(tmp_path_factory)


def test_training_clips_agree_with_the_mixture_reader(mixture):
    """Every train sample of a real built mixture: the clips the stage hands the loop (ShardIndex) and
    collate give the same frames, normalised states/actions and proprio-FDM targets and masks as
    pipeline.mixture.reader.SampleDecoder (the WebDataset reading of the same shards)."""
    root, name = mixture
    mdir = StoreLayout(root).mixture_dir(name)
    m = read_manifest(mdir)
    settings, data, facts = training_data(root, name, TrainConfig())
    assert facts["data_overrides"] == {"num_datasets": 902} and settings.overrides == {"num_datasets": 902}
    assert data.names == tuple(storage.basename(u) for u in shard_urls(mdir, "train"))
    dec = SampleDecoder.from_manifest(mdir, normalise=True)
    theirs = {
        s["key"]: s for s in wds.WebDataset(shard_urls(mdir, "train"), shardshuffle=False, empty_check=False).map(dec)
    }
    assert len(data.clips) == len(theirs) == sum(s["num_samples"] for s in m["shards"] if s["split"] == "train")
    d, kmax, ds, da = m["clip_frames"], m["max_stride"], m["max_state_dim"], m["max_action_dim"]
    samples = [data.clips.read(i) for i in range(len(data.clips))]
    batch = collate(samples, d, kmax, ds, da, Normaliser(data.stats), [0] * len(samples), num_datasets=1024)
    tg = proprio_targets(batch, d - 1, kmax)
    seen = {"demo_rlds": 0, "demo_ego": 0}
    for b, s in enumerate(samples):
        t = theirs[s["meta"]["sample_key"]]
        seen[s["meta"]["dataset_id"]] += 1
        assert torch.equal(batch["video"][b], t["video"])
        assert torch.equal(batch["states"][b], t["states"]) and torch.equal(batch["actions"][b], t["actions"])
        for k in ("state_dim", "action_dim", "stride", "dataset_index", "has_proprio"):
            assert int(batch[k][b]) == int(t[k]), k
        assert float(batch["control_hz"][b]) == float(t["control_hz"])
        mask = t["future_mask"]  # [d-1, Kmax]
        assert torch.equal(tg["state_mask"][b].any(-1), mask) and torch.equal(tg["action_mask"][b].any(-1), mask)
        assert torch.equal(tg["states"][b], t["future_states"] * tg["state_mask"][b])
        assert torch.equal(tg["actions"][b], t["future_actions"] * tg["action_mask"][b])
        if t["has_proprio"]:
            assert torch.equal(tg["q"][b], t["frame_states"][:-1])
    assert seen["demo_rlds"] > 0 and seen["demo_ego"] > 0
    # the normalisation really happened (robot states are not raw any more)
    robot = [b for b, s in enumerate(samples) if s["meta"]["has_proprio"]]
    raw = samples[robot[0]]["state"]
    assert not np.allclose(batch["states"][robot[0], : len(raw), :3].numpy(), raw)


def test_a_mixture_on_s3_gives_the_same_training_data(mixture, s3_root):
    """The mixture folder copied to S3: the train shards are found through the manifest (they used to
    be looked up on the local disk: "1 train shard(s) missing"), and the clips are the same bytes.
    A mixture that is not there, or a shard that went missing, is a ConfigError naming the manifest."""
    root, name = mixture
    src, dst = StoreLayout(root).mixture_dir(name), StoreLayout(s3_root).mixture_dir(name)
    storage.copy_tree(src, dst)
    local = training_data(root, name, TrainConfig())
    remote = training_data(s3_root, name, TrainConfig())
    assert remote[0] == local[0] and remote[1].names == local[1].names and remote[1].stats == local[1].stats
    assert all(p.startswith(dst) for p in remote[1].clips.paths)
    for i in (0, len(local[1].clips) - 1):
        a, b = local[1].clips.read(i), remote[1].clips.read(i)
        assert a["key"] == b["key"] and np.array_equal(a["frames"], b["frames"]) and a["meta"] == b["meta"]
    with pytest.raises(ConfigError, match="not built"):
        training_data(s3_root, "nope", TrainConfig())
    storage.delete(MixtureLayout(dst).shard("train-000000"))
    with pytest.raises(ConfigError, match=r"manifest.json: field 'shards': 1 train shard\(s\) missing"):
        training_data(s3_root, name, TrainConfig())
