"""Decode mixture shards with plain ``webdataset`` + a torch DataLoader, from a local disk or an object store.

    import torch
    from pipeline.mixture.reader import mixture_dataset
    ds = mixture_dataset("s3://bucket/store/mixtures/quickstart", "train", normalise=True)
    for batch in torch.utils.data.DataLoader(ds, batch_size=8, num_workers=2): ...

    # or by hand, for local shards: the decoder is a plain ``map`` function
    import webdataset as wds
    from pipeline.mixture.reader import SampleDecoder, shard_urls
    dec = SampleDecoder.from_manifest(mixture_dir)
    ds = wds.WebDataset(shard_urls(mixture_dir, "train"), shardshuffle=False).map(dec)

:func:`mixture_dataset` is webdataset's own pipeline (shard list, split by node and by DataLoader worker,
tar expansion, grouping into samples) with one stage of ours in place of webdataset's URL opener:
:func:`open_shards` opens every shard through :mod:`pipeline.storage`, so a local path is read in
place and an object-store shard (``s3://``, ``gs://``) is fetched once, with the storage layer's
retries (a StorageError when the store stays unreachable), into the node's bounded local cache
(:func:`pipeline.storage.local_copy`), and read from there; credentials and endpoint come from the
standard variables, as everywhere. webdataset's own ``gopen`` (curl, gsutil) is never used.

Samples are decoded by the one shard codec (:func:`pipeline.mixture.codec.decode_members`). One
decoded sample (K = its stride, Kmax = the mixture's largest, S = (d_t-1)Kmax+1, Ds/Da = the mixture's
largest state/action dims; padding is zeros):

    video           uint8   [d_t, H, W, 3]   RGB
    states          float32 [S, Ds]          native-rate states, steps t0 ... t0+(d_t-1)K (rows past (d_t-1)K+1: 0)
    actions         float32 [S-1, Da]        native-rate actions, steps t0 ... t0+(d_t-1)K-1
    frame_states    float32 [d_t, Ds]        q at each frame (steps t0 + jK)
    future_states   float32 [d_t-1, Kmax, Ds]  transition j: q_{t+1..t+K}, t = t0 + jK (proprio-FDM target)
    future_actions  float32 [d_t-1, Kmax, Da]  transition j: a_{t..t+K-1}
    future_mask     bool    [d_t-1, Kmax]      k < K and the sample has proprio
    state_dim, action_dim, stride, dataset_index (int64), control_hz (float32), has_proprio (bool),
    frame_indices   int64   [d_t]
    key, dataset_id, episode_id, language   str

With ``stats`` (the mixture's stats.json ``datasets``), states and actions are normalised per dataset
as (x - mean) / max(std, 1e-6) before padding.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np
import torch
import webdataset as wds
from webdataset.tariterators import group_by_keys, tar_file_expander

from pipeline import storage
from pipeline.layout import MixtureLayout
from pipeline.mixture.codec import ShardDataError, decode_members
from pipeline.mixture.manifest import mixture_folder, read_manifest, shard_urls

__all__ = ["SampleDecoder", "mixture_dataset", "open_shards", "shard_urls"]


class SampleDecoder:
    """A picklable ``map`` function for ``webdataset.WebDataset``: raw sample -> dict of tensors."""

    def __init__(
        self,
        clip_frames: int,
        max_stride: int,
        max_state_dim: int,
        max_action_dim: int,
        stats: dict[str, Any] | None = None,
    ):
        self.d, self.kmax, self.ds, self.da = clip_frames, max_stride, max_state_dim, max_action_dim
        self.stats = stats or {}

    @classmethod
    def from_manifest(cls, mixture_dir: str, normalise: bool = False) -> SampleDecoder:
        layout = MixtureLayout(mixture_folder(mixture_dir))
        m = read_manifest(layout.dir)
        stats = json.loads(storage.read_text(layout.resolve(m["stats_path"])))["datasets"] if normalise else None
        return cls(m["clip_frames"], m["max_stride"] or 1, m["max_state_dim"] or 0, m["max_action_dim"] or 0, stats)

    def _norm(self, dataset_id: str, key: str, x: np.ndarray) -> np.ndarray:
        s = (self.stats.get(dataset_id) or {}).get(key)
        if not s or x.size == 0:
            return x
        mean, std = np.asarray(s["mean"], np.float32), np.asarray(s["std"], np.float32)
        return ((x - mean) / np.maximum(std, 1e-6)).astype(np.float32)

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        got = decode_members(sample, f"{sample.get('__url__', 'shard')}: sample {sample.get('__key__')!r}")
        meta, frames, state, action = got["meta"], got["frames"], got["state"], got["action"]
        d, K = len(frames), int(meta["stride"])
        if d != self.d:
            raise ShardDataError(f"{meta['sample_key']}: {d} frames, the decoder expects {self.d}")
        if K > self.kmax:
            raise ShardDataError(f"{meta['sample_key']}: stride {K} exceeds max_stride {self.kmax}")
        ds_, da_ = state.shape[1], action.shape[1]
        if ds_ > self.ds or da_ > self.da:
            raise ShardDataError(f"{meta['sample_key']}: state/action dims {ds_}/{da_} exceed {self.ds}/{self.da}")
        state = self._norm(meta["dataset_id"], "state", state)
        action = self._norm(meta["dataset_id"], "action", action)
        S = (self.d - 1) * self.kmax + 1
        states = np.zeros((S, self.ds), np.float32)
        actions = np.zeros((S - 1, self.da), np.float32)
        states[: len(state), :ds_] = state
        actions[: len(action), :da_] = action
        j = np.arange(self.d - 1)[:, None]
        k = np.arange(self.kmax)[None, :]
        valid = np.broadcast_to(k < K, (self.d - 1, self.kmax))
        fs = np.zeros((self.d - 1, self.kmax, self.ds), np.float32)
        fa = np.zeros((self.d - 1, self.kmax, self.da), np.float32)
        rows = (j * K + k)[valid]  # step offsets from t0 of the valid (j, k)
        if ds_:
            fs[valid, :ds_] = state[rows + 1]
        if da_:
            fa[valid, :da_] = action[rows]
        frame_states = np.zeros((self.d, self.ds), np.float32)
        if ds_:
            frame_states[:, :ds_] = state[np.arange(self.d) * K]
        has = bool(meta["has_proprio"])
        return dict(
            video=torch.from_numpy(frames),
            states=torch.from_numpy(states),
            actions=torch.from_numpy(actions),
            frame_states=torch.from_numpy(frame_states),
            future_states=torch.from_numpy(fs),
            future_actions=torch.from_numpy(fa),
            future_mask=torch.from_numpy(np.ascontiguousarray(valid & has)),
            state_dim=torch.tensor(ds_),
            action_dim=torch.tensor(da_),
            stride=torch.tensor(K),
            dataset_index=torch.tensor(int(meta["dataset_index"])),
            control_hz=torch.tensor(float(meta["control_hz"]), dtype=torch.float32),
            has_proprio=torch.tensor(has),
            frame_indices=torch.tensor(meta["frame_indices"], dtype=torch.int64),
            key=meta["sample_key"],
            dataset_id=meta["dataset_id"],
            episode_id=meta["episode_id"],
            language=meta["language"],
        )


def open_shards(items: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """webdataset stage: ``dict(url=...)`` -> ``dict(url=..., stream=...)``, each shard opened through
    :mod:`pipeline.storage` (see the module docstring) and held until the tar expander has read it."""
    for item in items:
        url = item["url"]
        with storage.local_copy(url) as path, open(path, "rb") as stream:
            yield dict(item, stream=stream)


def shard_samples(items: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """webdataset stage: shard URLs -> raw samples (``tarfile_to_samples`` with our opener)."""
    return group_by_keys(tar_file_expander(open_shards(items)))


def mixture_dataset(
    mixture_dir: str, split: str = "train", normalise: bool = False, *, shardshuffle: int = 0, seed: int = 0
) -> wds.DataPipeline:
    """A split's samples, decoded (an IterableDataset for a torch DataLoader): shards in manifest order
    (``shardshuffle`` > 0: shuffled with a buffer of that many, seeded), split by node (torch.distributed)
    and by DataLoader worker."""
    stages: list[Any] = [wds.SimpleShardList(shard_urls(mixture_dir, split)), wds.split_by_node, wds.split_by_worker]
    if shardshuffle:
        stages.append(wds.shuffle(shardshuffle, seed=seed))
    return wds.DataPipeline(*stages, shard_samples, wds.map(SampleDecoder.from_manifest(mixture_dir, normalise)))
