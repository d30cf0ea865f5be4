"""Training clips -> LAM training batches, in an order that depends only on (seed, step, rank).

The loop reads clips from a :class:`ClipSource`: anything with ``len()`` and ``read(i)`` giving one
clip as a dict (below). The pipeline passes ``pipeline.mixture.codec.ShardIndex``, random access
to a mixture's WebDataset shards on local disk or an object store; this package never opens a shard
itself. Random access by index is what makes resuming exact: a resumed run sees exactly the batches an
uninterrupted one would, and DDP ranks take disjoint slices of each global batch without coordinating
(:func:`batch_indices`).

One clip, as ``ClipSource.read`` returns it:

    frames   uint8 [F, H, W, 3] RGB
    state    float32 [(F-1)K+1, Ds]: states of steps t0 .. t0+(F-1)K   (Ds = 0: none)
    action   float32 [(F-1)K, Da]:   actions of steps t0 .. t0+(F-1)K-1 (Da = 0: none)
    meta     dict with at least stride K, dataset_id, dataset_index, control_hz, has_proprio
             (the shard_sample schema, schemas/shard_sample.json)
    key      str, names the clip in errors

:func:`collate` cuts a window of T = min(F, d_t) frames out of each clip (at a per-sample offset, so a
mixture with longer clips than the model's d_t is used fully), normalises states and actions per
dataset with the mixture's ``stats.json`` (the formula of ``pipeline/mixture/reader.py``:
(x - mean) / max(std, 1e-6)) and pads them into the ``LatentActionModel.training_losses`` batch
(see ``losses.py``). :class:`BatchLoader` builds batch ``step`` on a background thread while the
previous step trains; batch contents are a pure function of (seed, step, rank), so prefetching
changes nothing.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch


class ClipDataError(ValueError):
    """A clip does not fit the model or the statistics (names the clip and what is wrong)."""


class ClipSource(Protocol):
    """Random access to training clips; must be picklable to travel to Ray Train workers."""

    def __len__(self) -> int: ...

    def read(self, i: int) -> dict[str, Any]: ...


@dataclass(frozen=True)
class TrainData:
    """What a training run trains on (pickled to every Ray Train worker)."""

    clips: ClipSource
    stats: dict[str, Any] = field(default_factory=dict)  # stats.json "datasets": per-dataset state/action mean/std
    names: tuple[str, ...] = ()  # the files behind the clips: recorded in train_config.json as "shards", and a
    #                              resume on other files is refused


def batch_indices(num_samples: int, batch_size: int, step: int, seed: int, rank: int = 0, world: int = 1) -> list[int]:
    """Sample indices of rank ``rank``'s part of global batch ``step``.

    Each epoch is one permutation of all samples drawn from (seed, epoch); global batch ``step`` is
    the ``step``-th run of ``batch_size * world`` entries of it (the tail that does not fill a global
    batch is skipped, a different tail every epoch), and rank r takes the r-th ``batch_size`` of those.
    A mixture smaller than one global batch wraps around its permutation.
    """
    if num_samples <= 0:
        raise ValueError("batch_indices: no samples")
    per_epoch = max(1, num_samples // (batch_size * world))
    epoch, pos = divmod(step, per_epoch)
    perm = np.random.default_rng(np.random.SeedSequence([seed, epoch, 0xBA7C])).permutation(num_samples)
    start = (pos * world + rank) * batch_size
    return [int(perm[(start + j) % num_samples]) for j in range(batch_size)]


def step_generator(seed: int, step: int, rank: int, stream: int) -> torch.Generator:
    """A torch CPU generator that depends only on (seed, step, rank, stream)."""
    ss = np.random.SeedSequence([seed, step, rank, stream, 0x1A4])
    return torch.Generator().manual_seed(int(ss.generate_state(1, np.uint64)[0] & ((1 << 63) - 1)))


class Normaliser:
    """Per-dataset (x - mean) / max(std, 1e-6) with the mixture's stats.json ``datasets``; identity
    for a dataset (or a key) without statistics."""

    def __init__(self, stats: dict[str, Any] | None):
        self.stats = stats or {}

    def __call__(self, dataset_id: str, key: str, x: np.ndarray) -> np.ndarray:
        s = (self.stats.get(dataset_id) or {}).get(key)
        if not s or x.size == 0:
            return x
        mean, std = np.asarray(s["mean"], np.float32), np.asarray(s["std"], np.float32)
        if mean.shape[-1] != x.shape[-1]:
            raise ClipDataError(
                f"stats for {dataset_id}/{key} have {mean.shape[-1]} dims, the sample has "
                f"{x.shape[-1]}: stats.json does not belong to these shards"
            )
        return ((x - mean) / np.maximum(std, 1e-6)).astype(np.float32)


def clip_window(num_frames: int, d_t: int) -> int:
    """T: frames per training clip (the whole clip, at most the model's window d_t)."""
    return min(num_frames, d_t)


def collate(
    samples: list[dict[str, Any]],
    d_t: int,
    max_stride: int,
    state_dim: int,
    action_dim: int,
    norm: Normaliser,
    offsets: list[int],
    num_datasets: int | None = None,
    context: bool = True,
) -> dict[str, torch.Tensor]:
    """Stack samples into the ``training_losses`` batch.

    Sample b contributes frames ``offsets[b] .. offsets[b]+T-1`` (T = min(F, d_t)) and the native-rate
    states/actions under them, padded to S = (d_t-1)*max_stride+1 rows and to state_dim / action_dim
    columns. A sample whose dims, stride or dataset index do not fit the model is an error naming
    it (never silently truncated). ``context=False`` is the no-embodiment-context ablation: every
    sample gets dataset_index 0 and control_hz 0, so c_e carries no information.
    """
    S = (d_t - 1) * max_stride + 1
    B = len(samples)
    states, actions = torch.zeros(B, S, state_dim), torch.zeros(B, S - 1, action_dim)
    video = []
    cols: dict[str, list] = {
        k: [] for k in ("state_dim", "action_dim", "stride", "has_proprio", "dataset_index", "control_hz")
    }
    T = None
    for b, (s, o) in enumerate(zip(samples, offsets)):
        m = s["meta"]
        name = f"sample {s.get('key', m.get('sample_key', b))!r} ({m['dataset_id']})"
        K = int(m["stride"])
        t = clip_window(len(s["frames"]), d_t)
        if T is None:
            T = t
        if t != T or t < 2:
            raise ClipDataError(f"{name}: clip of {len(s['frames'])} frames; a batch needs equal clips of >= 2")
        if not 0 <= o <= len(s["frames"]) - T:
            raise ValueError(f"{name}: offset {o} outside the clip")
        video.append(torch.from_numpy(np.ascontiguousarray(s["frames"][o : o + T])))
        st = s.get("state", np.zeros((0, 0), np.float32))
        ac = s.get("action", np.zeros((0, 0), np.float32))
        has = bool(m["has_proprio"]) and (st.size > 0 or ac.size > 0)
        ds, da = (st.shape[1], ac.shape[1]) if has else (0, 0)
        if has:
            if K < 1 or K > max_stride:
                raise ClipDataError(f"{name}: stride {K} outside [1, max_stride={max_stride}] of the model")
            if ds > state_dim or da > action_dim:
                raise ClipDataError(
                    f"{name}: state/action dims {ds}/{da} exceed the model's "
                    f"proprio_state_dim/proprio_action_dim {state_dim}/{action_dim}"
                )
            need = (len(s["frames"]) - 1) * K + 1
            if (ds and len(st) < need) or (da and len(ac) < need - 1):
                raise ClipDataError(
                    f"{name}: state/action have {len(st)}/{len(ac)} rows, the clip needs {need}/{need - 1}"
                )
            if ds:
                win = norm(m["dataset_id"], "state", st[o * K : (o + T - 1) * K + 1])
                states[b, : len(win), :ds] = torch.from_numpy(np.ascontiguousarray(win, np.float32))
            if da:
                win = norm(m["dataset_id"], "action", ac[o * K : (o + T - 1) * K])
                actions[b, : len(win), :da] = torch.from_numpy(np.ascontiguousarray(win, np.float32))
        index = int(m["dataset_index"]) if context else 0
        if num_datasets is not None and not 0 <= index < num_datasets:
            raise ClipDataError(f"{name}: dataset_index {index} >= the model's num_datasets {num_datasets}")
        for k, v in (
            ("state_dim", ds),
            ("action_dim", da),
            ("stride", max(K, 1)),
            ("has_proprio", has),
            ("dataset_index", index),
            ("control_hz", float(m["control_hz"]) if context else 0.0),
        ):
            cols[k].append(v)
    out = {"video": torch.stack(video), "states": states, "actions": actions}
    out.update({k: torch.tensor(v, dtype=torch.float32 if k == "control_hz" else None) for k, v in cols.items()})
    return out


class BatchLoader:
    """Builds rank ``rank``'s batch of any step, prefetching the next one on a thread.

    ``batch(step)`` returns exactly what ``make(step)`` returns; it only overlaps the JPEG decoding
    of step+1 with training on step (OpenCV releases the GIL while decoding).
    """

    def __init__(
        self,
        clips: ClipSource,
        *,
        batch_size: int,
        seed: int,
        rank: int,
        world: int,
        d_t: int,
        max_stride: int,
        state_dim: int,
        action_dim: int,
        norm: Normaliser,
        num_datasets: int | None = None,
        context: bool = True,
        prefetch: bool = True,
    ):
        if len(clips) == 0:
            raise ClipDataError("no training clips")
        self.clips, self.batch_size, self.seed, self.rank, self.world = clips, batch_size, seed, rank, world
        self.kw = dict(
            d_t=d_t,
            max_stride=max_stride,
            state_dim=state_dim,
            action_dim=action_dim,
            norm=norm,
            num_datasets=num_datasets,
            context=context,
        )
        self.d_t = d_t
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="lam-batch") if prefetch else None
        self._pending: dict[int, Future] = {}

    def make(self, step: int) -> dict[str, torch.Tensor]:
        ids = batch_indices(len(self.clips), self.batch_size, step, self.seed, self.rank, self.world)
        samples = [self.clips.read(i) for i in ids]
        g = step_generator(self.seed, step, self.rank, stream=1)  # window offsets (data stream)
        offsets = []
        for s in samples:
            n = len(s["frames"]) - clip_window(len(s["frames"]), self.d_t) + 1
            offsets.append(int(torch.randint(0, n, (), generator=g)) if n > 1 else 0)
        return collate(samples, offsets=offsets, **self.kw)

    def batch(self, step: int) -> dict[str, torch.Tensor]:
        fut = self._pending.pop(step, None)
        out = fut.result() if fut is not None else self.make(step)
        for k in list(self._pending):  # stale prefetches (should not happen)
            self._pending.pop(k).cancel()
        if self._pool is not None:
            self._pending[step + 1] = self._pool.submit(self.make, step + 1)
        return out

    def close(self) -> None:
        for f in self._pending.values():
            f.cancel()
        self._pending.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
