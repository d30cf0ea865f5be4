"""`LatentActionModel`: the villa-X LAM (official IDM + VQ + visual FDM) plus the paper's proprio-FDM.

Submodule names are the official ones (`encoder`, `vq`, `decoder`), so `state_dict()` keys equal the
released checkpoint's; the extensions live under `embodiment.` and `proprio_fdm.` and are saved to a
separate file (see `checkpoint.py`).

    model = LatentActionModel.from_pretrained("villa-x/lam")     # or the hub root holding lam/
    la = model.idm(video_uint8)                                    # [B, T-1, 1, n*d] post-VQ
    nxt = model.apply_latent_action(frame_uint8, la[0, 0])         # uint8 [3, res, res]
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from . import checkpoint
from .config import LamConfig
from .decoder import ImageFdm
from .encoder import IdmEncoder
from .initialization import init_weights
from .losses import training_losses
from .preprocess import normalize, resize, to_channel_first, to_uint8, unpatchify
from .proprio import EmbodimentContext, ProprioFdm
from .vq import VectorQuantizer
from .windows import assemble_transitions, idm_window_plan


class LatentActionModel(nn.Module):
    def __init__(self, config: LamConfig):
        super().__init__()
        self.config = config
        self.encoder = IdmEncoder(config)
        self.vq = VectorQuantizer(config.n_codes, config.action_latent_dim)
        self.decoder = ImageFdm(config)
        self.embodiment: EmbodimentContext | None = None
        self.proprio_fdm: ProprioFdm | None = None
        if config.use_proprio_fdm:
            self.embodiment = EmbodimentContext(config)
            self.proprio_fdm = ProprioFdm(config, self.embodiment.out_dim)
        init_weights(self, config)

    # ------------------------------------------------------------------ properties / checkpoint I/O
    @property
    def device(self) -> torch.device:
        return self.vq.embedding.weight.device

    @property
    def has_proprio_fdm(self) -> bool:
        """False for an official checkpoint (it has no proprio-FDM / embodiment context)."""
        return self.proprio_fdm is not None

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, strict: bool = True) -> LatentActionModel:
        """Load `path` (holding model_config.json) or `path/lam/`; strict; raises CheckpointError.

        ``strict`` exists for call compatibility with the release's signature; only True is accepted
        (a partial load would silently leave random weights)."""
        if strict is not True:
            raise ValueError("from_pretrained: only strict=True loading is supported")
        return checkpoint.load_pretrained(cls, path)

    def save_pretrained(self, path: str | os.PathLike, *, version: int = 0, description: str = "") -> Path:
        return checkpoint.save_pretrained(self, self.config, path, version=version, description=description)

    # ------------------------------------------------------------------ IDM
    def _video(self, video: Any) -> torch.Tensor:
        """uint8/0..255 float [T,H,W,3] | [B,T,H,W,3] (or channel-first) -> normalised [B,T,C,res,res]."""
        x = to_channel_first(torch.as_tensor(video), self.config.in_channels)
        if x.ndim == 4:
            x = x.unsqueeze(0)
        if x.ndim != 5:
            raise ValueError(f"video must be [T, H, W, 3] or [B, T, H, W, 3], got {tuple(x.shape)}")
        return self._frames(x)

    def _frames(self, x: torch.Tensor) -> torch.Tensor:
        """Channel-first [..., C, H, W] uint8/float -> normalised at model resolution (inference path)."""
        return normalize(resize(x.to(self.device), self.config.resolution))

    def _encode(self, clips: torch.Tensor) -> torch.Tensor:
        """One encoder pass over windows [B, L, C, res, res] (L <= d_t) -> pre-VQ [B, L-1, 1, n*d].

        Reproduces the release's T < d_t quirk: it zero-pads the image *height* by d_t - L rows
        (meant to pad time). Those rows never fill a patch row, so the result only moves by conv
        rounding (~1e-6); we keep it for bit-level closeness. When d_t - L >= p the release crashes;
        we then skip the padding (the mathematically intended result).
        """
        return self.encoder(self._pad_quirk(clips, clips.shape[1]))

    def _pad_quirk(self, frames: torch.Tensor, window_length: int) -> torch.Tensor:
        pad = self.config.d_t - window_length
        return F.pad(frames, (0, 0, 0, pad)) if 0 < pad < self.config.patch_size else frames

    def window_features(self, frames: torch.Tensor, window_length: int) -> torch.Tensor:
        """Per-frame features [B, T, C, res, res] -> [B, T, N, D] (``IdmEncoder.frame_features``) for
        windows of ``window_length`` frames cut from them, with `_encode`'s padding quirk applied, so
        ``encoder.from_frame_features(features[:, s:s + L])`` equals ``_encode(frames[:, s:s + L])``
        to float rounding. Overlapping exact-mode windows then compute each frame's share once."""
        return self.encoder.frame_features(self._pad_quirk(frames, window_length))

    def _idm_result(self, tokens: torch.Tensor, return_dict: bool, return_vq_tokens: bool) -> Any:
        """tokens [B, T-1, 1, n*d] pre-VQ -> the release's output forms."""
        b, tm1 = tokens.shape[:2]
        vq_tokens, _, indices = self.vq(tokens)
        if return_dict:
            return {
                "tokens": list(tokens.unbind(0)),
                "vq_tokens": vq_tokens,
                "indices": indices.view(b, tm1, self.config.num_learned_tokens),
            }
        return vq_tokens if return_vq_tokens else list(tokens.unbind(0))

    @torch.inference_mode()
    def idm(self, video: Any, *, return_dict: bool = False, return_vq_tokens: bool = True) -> Any:
        """Latent actions of every adjacent frame pair, with the release's windowing (windows.py).

        video: uint8 (or 0..255 float) [T, H, W, 3] or [B, T, H, W, 3], channel-first also accepted;
        any H, W (squash-resized to res). Returns post-VQ [B, T-1, 1, n*d] (token-major n*d), element
        [b, j] for frame j -> j+1; T = 1 gives [B, 0, 1, n*d].
        return_dict=True -> {"tokens": list of B pre-VQ [T-1, 1, n*d] tensors (as released),
        "vq_tokens": [B, T-1, 1, n*d], "indices": int64 [B, T-1, n]}. The release returns indices
        flat [B*(T-1)*n] in (video, transition, token) order; ours is that tensor reshaped.
        return_vq_tokens=False (without return_dict) -> the pre-VQ list, as released.
        Windows run one at a time, exactly as released; see `idm_batched` for throughput. Outputs are
        inference-mode tensors (as released): `.clone()` them before mixing with autograd.
        """
        x = self._video(video)
        plan = idm_window_plan(x.shape[1], self.config.d_t)
        if not plan:
            tokens = x.new_zeros(x.shape[0], 0, 1, self.config.latent_dim)
        else:
            tokens = assemble_transitions(plan, [self._encode(x[:, w.start : w.stop]) for w in plan], dim=1)
        return self._idm_result(tokens, return_dict, return_vq_tokens)

    @torch.inference_mode()
    def idm_windows(
        self, windows: Any, *, batch_size: int | None = None, preprocessed: bool = False
    ) -> dict[str, torch.Tensor]:
        """Many independent windows in batched encoder passes (for labelers batching across episodes).

        windows: uint8 [W, L, H, W, 3] (or channel-first), 2 <= L <= d_t, all the same L; or
        normalised [W, L, C, res, res] with preprocessed=True. batch_size caps windows per pass.
        Returns {"tokens": pre-VQ [W, L-1, 1, n*d], "vq_tokens": [W, L-1, 1, n*d],
        "indices": [W, L-1, n]}. Combine with `windows.idm_window_plan` / `assemble_transitions`.
        Batched passes match one-at-a-time passes to float rounding (~1e-7), not bit-exactly.
        """
        x = torch.as_tensor(windows).to(self.device) if preprocessed else self._video(windows)
        if x.ndim != 5 or not 2 <= x.shape[1] <= self.config.d_t:
            raise ValueError(f"windows must be [W, L, ...] with 2 <= L <= d_t={self.config.d_t}, got {tuple(x.shape)}")
        step = batch_size or max(x.shape[0], 1)
        tokens = (
            torch.cat([self._encode(x[i : i + step]) for i in range(0, x.shape[0], step)])
            if x.shape[0]
            else x.new_zeros(0, x.shape[1] - 1, 1, self.config.latent_dim)
        )
        out = self._idm_result(tokens, True, True)
        out["tokens"] = tokens
        return out

    @torch.inference_mode()
    def idm_batched(
        self, video: Any, *, batch_size: int = 64, return_dict: bool = False, return_vq_tokens: bool = True
    ) -> Any:
        """Same contract as `idm`, but the windows of all videos run in encoder passes of up to
        `batch_size` windows; equal to `idm` up to float rounding (tested to 1e-6), much faster for
        T > d_t. Memory: one batch of windows at a time (plus the preprocessed video)."""
        x = self._video(video)
        b, t = x.shape[:2]
        plan = idm_window_plan(t, self.config.d_t)
        if not plan:
            return self._idm_result(x.new_zeros(b, 0, 1, self.config.latent_dim), return_dict, return_vq_tokens)
        jobs = [(i, w) for i in range(b) for w in plan]  # windows are stacked one batch at a time
        outs = []
        for k in range(0, len(jobs), batch_size):
            chunk = torch.stack([x[i, w.start : w.stop] for i, w in jobs[k : k + batch_size]])
            outs.append(self._encode(chunk))  # [<=batch_size, L-1, 1, n*d]
        per_video = torch.cat(outs).view(b, len(plan), *outs[0].shape[1:])
        tokens = torch.stack([assemble_transitions(plan, per_video[i]) for i in range(b)])
        return self._idm_result(tokens, return_dict, return_vq_tokens)

    # ------------------------------------------------------------------ FDM
    @torch.inference_mode()
    def apply_latent_action(self, images: Any, la: torch.Tensor, *, squeeze_single: bool = True) -> torch.Tensor:
        """Predict the next frame: images uint8 [H,W,3] / [3,H,W] or [B, ...]; la [1, n*d] for one
        image or [B, 1, n*d] (also [n*d] / [B, n*d]). Returns uint8 channel-first [3, res, res] for a
        single image, else [B, 3, res, res]; pixels are truncated, not rounded (as released). Like the
        release, a batched input with B = 1 is squeezed too unless squeeze_single=False.
        """
        x = to_channel_first(torch.as_tensor(images), self.config.in_channels)
        single = x.ndim == 3
        if single:
            x = x.unsqueeze(0)
        if x.ndim != 4:
            raise ValueError(f"images must be [H, W, 3] or [B, H, W, 3], got {tuple(x.shape)}")
        b, dim = x.shape[0], self.config.latent_dim
        la = torch.as_tensor(la)
        if la.numel() != b * dim:
            raise ValueError(f"la must hold {b} x {dim} values ([B, 1, n*d]), got {tuple(la.shape)}")
        pred = self.decoder.fdm(la.reshape(b, 1, dim).to(self.device, torch.float32), self._frames(x))
        out = to_uint8(unpatchify(pred, self.config.patch_size, self.config.in_channels))
        return out[0] if single or (squeeze_single and b == 1) else out

    # ------------------------------------------------------------------ training
    def training_losses(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """See `losses.py` for the batch contract and the returned keys."""
        return training_losses(self, batch, generator)

    def forward(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Alias of `training_losses`, so DDP/FSDP wrappers work (the release has no forward)."""
        return self.training_losses(batch, generator)

    def restart_dead_codes(
        self,
        z_batch: torch.Tensor | None = None,
        usage: torch.Tensor | None = None,
        threshold: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> int:
        """Re-seed codebook rows used <= threshold times with random pre-VQ rows of z_batch.

        Without arguments it uses the usage counts and latest latents that `training_losses`
        accumulated (in train mode) since the previous restart. Returns the number of codes reset.
        """
        return self.vq.restart_dead_codes(z_batch, usage, threshold, generator)
