"""The IDM actor: windows of many episodes batched into one encoder pass, on the GPU when there is one.

``IdmActor`` is a callable class for Ray Data ``map_batches`` with an actor pool. Each call gets a batch of
decoded chunks (``decode.ROW_SCHEMA``), stacks the windows of all of them (grouped by window length,
because the release's T < d_t height-padding quirk makes the encoder input shape depend on it) into
passes of at most ``window_batch`` windows, assembles each chunk's transitions in order and quantises
them. Frames arrive at model resolution (uint8), so the preprocessing left is the release's ImageNet
normalisation, done here on the device.

Exactness. Per window the computation is the one ``LatentActionModel.idm`` does; only the batch
size of the encoder and VQ passes differs, which moves pre-VQ tokens by float rounding (~1e-7 on CPU) and
can flip a code only at a near-tie of two codebook distances. On CUDA, TF32 is switched off so GPU
labels match CPU labels to the same tolerance.
"""

from __future__ import annotations

import contextlib
import os
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from pipeline.labeling.checkpoint import CheckpointSource, load_for_actor
from villax_models.idm_windows import idm_window_plan
from villax_models.lam.preprocess import normalize

OUT_SCHEMA = pa.schema(
    [
        ("dataset_id", pa.string()),
        ("unit_id", pa.string()),
        ("episode_id", pa.string()),
        ("segment_index", pa.int32()),
        ("phase", pa.int32()),
        ("stride", pa.int32()),
        ("status", pa.string()),
        ("reason", pa.string()),
        ("message", pa.string()),
        ("source_uri", pa.string()),
        ("transitions", pa.int64()),
        ("t", pa.list_(pa.int64())),  # step of each labelled frame (t_next = t + stride)
        ("codes", pa.list_(pa.int16())),  # flat [transitions * n]
        ("code_vectors", pa.list_(pa.float32())),  # flat [transitions * n * d] post-VQ, or null
        ("tokens", pa.list_(pa.float32())),  # flat [transitions * n * d] pre-VQ, or null
        # fast-mode agreement with exact mode on this chunk (zeros when not checked)
        ("chk_transitions", pa.int64()),
        ("chk_transitions_agree", pa.int64()),
        ("chk_tokens", pa.int64()),
        ("chk_tokens_agree", pa.int64()),
        ("chk_ctx_transitions", pa.int64()),
        ("chk_ctx_transitions_agree", pa.int64()),
    ]
)


def _list_array(
    values: np.ndarray, lengths: list[int], typ: pa.DataType, null_mask: list[bool] | None = None
) -> pa.Array:
    offsets = np.zeros(len(lengths) + 1, np.int32)
    np.cumsum(lengths, out=offsets[1:])
    mask = pa.array(null_mask) if null_mask is not None and any(null_mask) else None
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, type=typ), mask=mask)


PRECISIONS = ("fp32", "bf16", "fp16")
# Activation elements of one encoder pass (windows x frames x tokens x width) past which a CPU pass
# slows down: the pass falls out of cache. Measured on this project's 2-core machines with the `small`
# preset: 8 windows of 8x64x192 (786k) run at the single-window rate, 16 and more 40 % slower.
CPU_PASS_ELEMENTS = 8 * 8 * 64 * 192


def auto_window_batch(cfg: Any, device: torch.device, precision: str = "fp32") -> int:
    """Windows per encoder pass: on a CPU the most that stay in cache; on a GPU as many as half of the
    free memory holds (per window: the widest activation, the MLP's, times a margin for the rest)."""
    per_window = cfg.d_t * cfg.embed_tokens * cfg.encoder_embed_dim
    if device.type != "cuda":
        return int(max(1, min(1024, CPU_PASS_ELEMENTS // per_window)))
    free, _ = torch.cuda.mem_get_info(device)
    bytes_per = 2 if precision != "fp32" else 4
    need = per_window * (cfg.mlp_ratio + 8) * bytes_per
    return int(max(1, min(4096, free * 0.5 // need)))


class IdmLabeler:
    """The model side of labelling, usable without Ray (tests, benchmarks): ``label(table) -> table``."""

    def __init__(
        self,
        checkpoint: CheckpointSource | str,
        *,
        window_batch: int | None = None,
        store_vectors: bool = False,
        store_tokens: bool = False,
        num_threads: int | None = None,
        device: str | None = None,
        precision: str = "fp32",
    ):
        """``checkpoint``: a local folder or URI, or the driver's :class:`CheckpointSource` (loaded here, on
        this worker's node: see :mod:`pipeline.labeling.checkpoint`). ``window_batch`` None: chosen for
        the device (:func:`auto_window_batch`). ``precision`` "bf16" / "fp16": autocast the encoder (GPU
        throughput; codes may then differ from fp32 at near-ties, so exact labels stay fp32)."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        if num_threads:
            torch.set_num_threads(int(num_threads))
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cuda":
            torch.backends.cudnn.allow_tf32 = False
            torch.backends.cuda.matmul.allow_tf32 = False
        model = load_for_actor(checkpoint)
        for name in ("decoder", "proprio_fdm", "embodiment"):  # labelling runs the IDM and the VQ only
            if hasattr(model, name):
                delattr(model, name)
        self.model = model.to(self.device).eval()
        self.cfg = self.model.config
        self.precision = precision
        self.window_batch = int(window_batch or auto_window_batch(self.cfg, self.device, precision))
        self.store_vectors, self.store_tokens = store_vectors, store_tokens

    def _to_device(self, arr: np.ndarray) -> Any:
        t = torch.from_numpy(arr.copy())
        if self.device.type == "cuda":  # page-locked, so the copy overlaps the previous pass
            return t.pin_memory().to(self.device, non_blocking=True)
        return t

    def __call__(self, batch: pa.Table) -> pa.Table:
        return self.label(batch)

    # ------------------------------------------------------------------
    def _encode_all(self, items: list[tuple[int, Any, int, int, int]]) -> list[Any]:
        """items: (chunk, normalised frames [n, C, res, res], start, length, keep) -> pre-VQ
        [length-1-keep, 1, n*d] each (the window's transitions keep.., the only ones it contributes).

        Each chunk's per-frame features are computed once and shared by every window over them (exact
        mode: a frame is in d_t windows); windows are grouped by (length, keep), because both set the
        pass's shape, and stacked ``window_batch`` at a time."""
        outs: list[Any] = [None] * len(items)
        feats: dict[tuple[int, int], Any] = {}
        groups: dict[tuple[int, int], list[int]] = {}
        for i, (chunk, x, _, length, keep) in enumerate(items):
            if (chunk, length) not in feats:
                feats[(chunk, length)] = self._features(x, length)
            groups.setdefault((length, keep), []).append(i)
        enc = self.model.encoder
        for (length, keep), idx in groups.items():
            for k in range(0, len(idx), self.window_batch):
                part = idx[k : k + self.window_batch]
                f = torch.stack([feats[(items[i][0], length)][items[i][2] : items[i][2] + length] for i in part])
                with self._autocast():
                    tok = enc.from_frame_features(f, keep).float()  # [B, L-1-keep, 1, n*d]
                for j, i in enumerate(part):
                    outs[i] = tok[j]
        return outs

    def _features(self, x: Any, length: int) -> Any:
        """Per-frame features of one chunk, a few frames per pass (bounded activations)."""
        step = max(1, self.window_batch)
        with self._autocast():
            return torch.cat(
                [self.model.window_features(x[None, i : i + step], length)[0] for i in range(0, x.shape[0], step)]
            )

    def _autocast(self) -> Any:
        if self.precision == "fp32":
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(self.device.type, dtype=dtype)

    @torch.inference_mode()
    def label(self, batch: pa.Table) -> pa.Table:
        rows = batch.to_pylist()
        cfg, res_n, dim = self.cfg, self.cfg.num_learned_tokens, self.cfg.latent_dim
        items: list[tuple[int, Any, int, int, int]] = []
        jobs: list[tuple[int, str, list[tuple[int, int]]]] = []  # (row, kind, [(item, count)])
        for r_i, r in enumerate(rows):
            if r["status"] != "ok":
                continue
            res = r["resolution"]
            if res != cfg.resolution:
                raise ValueError(f"decoded at {res} px but the model wants {cfg.resolution} px")
            arr = np.frombuffer(r["frames"], np.uint8).reshape(r["n_frames"], cfg.in_channels, res, res)
            x = normalize(self._to_device(arr))
            w = r["windows"]
            wins = [tuple(w[k : k + 4]) for k in range(0, len(w), 4)]
            pieces = []
            for start, length, keep, _first_transition in wins:
                items.append((r_i, x, start, length, keep))
                pieces.append((len(items) - 1, length - 1 - keep))
            jobs.append((r_i, "main", pieces))
            if r["check"]:  # a whole sequence: also run the release's plan on it
                pieces = []
                for win in idm_window_plan(r["n_frames"], cfg.d_t):
                    items.append((r_i, x, win.start, win.length, win.keep_from))
                    pieces.append((len(items) - 1, win.count))
                jobs.append((r_i, "check", pieces))
        outs = self._encode_all(items) if items else []
        # assemble each chunk's transitions, then quantise everything in one VQ pass
        assembled: list[Any] = []
        for _, _, pieces in jobs:
            assembled.append(torch.cat([outs[i][:cnt] for i, cnt in pieces]))
        if assembled:
            tokens = torch.cat(assembled)  # [R, 1, n*d]
            vq, _, idx = self.model.vq(tokens)
            idx = idx.view(-1, res_n)
        per_row: dict[tuple[int, str], tuple[Any, Any, Any]] = {}
        off = 0
        for (r_i, kind, _), a in zip(jobs, assembled):
            m = a.shape[0]
            per_row[(r_i, kind)] = (idx[off : off + m], vq[off : off + m], tokens[off : off + m])
            off += m
        return self._output(rows, per_row, res_n, dim)

    def _output(self, rows: list[dict[str, Any]], per_row: dict, n: int, dim: int) -> pa.Table:
        cols: dict[str, list[Any]] = {f.name: [] for f in OUT_SCHEMA}
        t_vals, t_len, code_vals, code_len = [], [], [], []
        vec_vals, vec_len, tok_vals, tok_len, nulls = [], [], [], [], []
        d_t = self.cfg.d_t
        for r_i, r in enumerate(rows):
            for k in (
                "dataset_id",
                "unit_id",
                "episode_id",
                "segment_index",
                "phase",
                "stride",
                "status",
                "reason",
                "message",
                "source_uri",
                "transitions",
            ):
                cols[k].append(r[k])
            chk = [0] * 6
            if r["status"] == "ok":
                codes, vecs, toks = per_row[(r_i, "main")]
                m = codes.shape[0]
                if m != r["transitions"]:
                    raise AssertionError(
                        f"chunk of {r['episode_id']} yielded {m} transitions, expected {r['transitions']}"
                    )
                w = r["windows"]
                first = w[3]  # the chunk's first transition (sequence index): its first window's
                j = np.arange(first, first + m, dtype=np.int64)
                t_vals.append(r["t0"] + j * r["stride"])
                t_len.append(m)
                code_vals.append(codes.reshape(-1).cpu().numpy().astype(np.int16))
                code_len.append(m * n)
                none = np.zeros(0, np.float32)
                vec_vals.append(vecs.reshape(-1).float().cpu().numpy() if self.store_vectors else none)
                vec_len.append(m * dim if self.store_vectors else 0)
                tok_vals.append(toks.reshape(-1).float().cpu().numpy() if self.store_tokens else none)
                tok_len.append(m * dim if self.store_tokens else 0)
                nulls.append(False)
                if (r_i, "check") in per_row:
                    ref = per_row[(r_i, "check")][0]
                    same_tok = ref == codes
                    same_tr = same_tok.all(dim=1)
                    ctx = j >= d_t - 1
                    chk = [
                        m,
                        int(same_tr.sum()),
                        m * n,
                        int(same_tok.sum()),
                        int(ctx.sum()),
                        int(same_tr.cpu().numpy()[ctx].sum()),
                    ]
            else:
                for lst, ln in ((t_vals, t_len), (code_vals, code_len), (vec_vals, vec_len), (tok_vals, tok_len)):
                    lst.append(np.zeros(0))
                    ln.append(0)
                nulls.append(True)
            for name, v in zip(
                (
                    "chk_transitions",
                    "chk_transitions_agree",
                    "chk_tokens",
                    "chk_tokens_agree",
                    "chk_ctx_transitions",
                    "chk_ctx_transitions_agree",
                ),
                chk,
            ):
                cols[name].append(v)
        cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
        arrays = {
            k: pa.array(v, type=OUT_SCHEMA.field(k).type)
            for k, v in cols.items()
            if k not in ("t", "codes", "code_vectors", "tokens")
        }
        arrays["t"] = _list_array(cat(t_vals, np.int64), t_len, pa.int64(), nulls)
        arrays["codes"] = _list_array(cat(code_vals, np.int16), code_len, pa.int16(), nulls)
        all_null = [True] * len(rows)
        arrays["code_vectors"] = _list_array(
            cat(vec_vals, np.float32), vec_len, pa.float32(), nulls if self.store_vectors else all_null
        )
        arrays["tokens"] = _list_array(
            cat(tok_vals, np.float32), tok_len, pa.float32(), nulls if self.store_tokens else all_null
        )
        return pa.Table.from_arrays([arrays[f.name] for f in OUT_SCHEMA], schema=OUT_SCHEMA)


class IdmActor(IdmLabeler):
    """Ray Data actor (``map_batches(IdmActor, compute=ActorPoolStrategy(size=N), ...)``).

    Fractional ``num_cpus`` (0.5) on CPU machines: actors holding whole CPUs starve the decode tasks.
    ``num_threads`` None: 1 on CPU (set ``model_threads`` on machines with cores to spare), torch's
    default on GPU.
    """

    def __init__(self, checkpoint: CheckpointSource | str, **kw: Any):
        threads = kw.pop("num_threads", None) or int(os.environ.get("VILLAX_LABEL_THREADS", "0") or 0) or None
        if threads is None and not torch.cuda.is_available():
            threads = 1  # measured: 2 intra-op threads on a shared 2-core machine are 10x slower than 1
        super().__init__(checkpoint, num_threads=threads, **kw)
