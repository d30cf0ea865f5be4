"""`LamConfig`: the official `IgorConfig` fields (same names, same defaults) plus the paper's extensions.

The official release stores this object under `config` in `model_config.json`. Its pydantic model uses
`extra="ignore"`, so the extension fields we add below are silently dropped by the official loader and
our checkpoints stay loadable there. We ignore unknown keys the same way, so any official config loads.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, model_validator

# The paper's visual FDM and proprio-FDM "share the same weighting in the overall loss" (appendix A),
# hence 1.0 / 1.0. The VQ term is the official taming-style loss (beta 0.25 inside it); its weight
# against the reconstruction is not stated in the paper or the release, 1.0 is the usual choice.
PRESETS: dict[str, dict[str, Any]] = {
    # A training step in well under a second on one CPU core: 32 px, 4x4 patches of 8 px, width 64.
    "tiny": dict(
        resolution=32,
        patch_size=8,
        d_t=4,
        encoder_depth=1,
        encoder_embed_dim=64,
        encoder_n_heads=4,
        action_latent_dim=16,
        num_learned_tokens=2,
        map_heads=4,
        decoder_depth=1,
        decoder_embed_dim=64,
        decoder_n_heads=4,
        n_codes=16,
        mlp_ratio=2.0,
        max_stride=4,
        proprio_state_dim=8,
        proprio_action_dim=8,
        num_datasets=16,
        context_dim=16,
        proprio_hidden_dim=64,
    ),
    # CPU-minutes experiments (64 px frames such as Bridge's).
    "small": dict(
        resolution=64,
        patch_size=8,
        d_t=8,
        encoder_depth=4,
        encoder_embed_dim=192,
        encoder_n_heads=6,
        action_latent_dim=32,
        num_learned_tokens=4,
        map_heads=6,
        decoder_depth=4,
        decoder_embed_dim=192,
        decoder_n_heads=6,
        n_codes=32,
        proprio_hidden_dim=256,
        color_jitter=0.2,
        hue_jitter=0.05,
    ),
    # Paper appendix A: 8x224x224 clips, patch 14, 12 ST blocks of width 768 with 32 heads, codebook 32,
    # a 12-layer ViT-base FDM (ViT-base: width 768, 12 heads). n = 4, d = 128 as in the release.
    "paper": dict(
        resolution=224,
        patch_size=14,
        d_t=8,
        encoder_depth=12,
        encoder_embed_dim=768,
        encoder_n_heads=32,
        action_latent_dim=128,
        num_learned_tokens=4,
        decoder_depth=12,
        decoder_embed_dim=768,
        decoder_n_heads=12,
        n_codes=32,
        color_jitter=0.2,
        hue_jitter=0.05,
    ),
}


class LamConfig(BaseModel):
    """Latent action model configuration. Field names 1:1 with the official `IgorConfig`."""

    model_config = ConfigDict(extra="ignore", protected_namespaces=())

    # ---- official IgorConfig fields (names and defaults exactly as released) ----
    resolution: int = 224  # square side after resize; must be divisible by patch_size
    patch_size: int = 14
    in_channels: int = 3
    d_t: int = 8  # IDM window in frames; also the length of the temporal PE table
    augment_type: str = "resize_crop"  # "resize_crop" = random resized crop in training, else resize
    augment_level: Literal["clip", "batch"] = "clip"  # one crop draw per clip, or per batch
    random_crop_scale: tuple[float, float] = (0.8, 1.0)
    random_crop_ratio: tuple[float, float] = (0.75, 4.0 / 3.0)
    mlp_ratio: float = 4.0  # hidden = int(mlp_ratio * dim) everywhere
    use_xformers: bool | None = None  # stored for compatibility; we always use torch SDPA
    encoder_depth: int = 12
    encoder_embed_dim: int = 768
    encoder_n_heads: int = 8
    action_latent_dim: int = 128  # d: dim of each latent token and codebook vector
    st_use_qk_norm: bool = True
    num_learned_tokens: int = 4  # n: latent tokens per transition
    map_heads: int = 24
    decoder_depth: int = 8
    decoder_embed_dim: int = 768
    decoder_n_heads: int = 16
    use_qk_norm: bool = True
    n_codes: int = 32  # K: codebook size
    grid_size: int | None = None  # derived: resolution // patch_size (stored values are overwritten)
    embed_tokens: int | None = None  # derived: grid_size ** 2

    # ---- paper extensions (ignored by the official loader) ----
    use_proprio_fdm: bool = True  # build the proprio-FDM and embodiment context
    proprio_state_dim: int = 32  # padded max state dim q_t (datasets with fewer dims are masked)
    proprio_action_dim: int = 32  # padded max action dim
    max_stride: int = 16  # K_max: most native steps per latent transition the heads predict
    num_datasets: int = 1024  # embedding rows for the registry's dataset index (indices up to ~903)
    context_dim: int = 64  # width of each half of c_e (dataset embedding, Hz embedding)
    hz_feature_dim: int = 64  # sinusoidal features of the control frequency
    proprio_hidden_dim: int = 512  # width of the proprio-FDM's 2-layer MLP
    color_jitter: float = 0.0  # training-only brightness/contrast/saturation strength; 0 = official
    hue_jitter: float = 0.0  # training-only hue shift, at most this fraction of a turn (<= 0.5)
    loss_weight_image: float = 1.0
    loss_weight_proprio: float = 1.0
    loss_weight_vq: float = 1.0

    @model_validator(mode="after")
    def _derive_and_check(self) -> LamConfig:
        def need(ok: bool, field: str, why: str) -> None:
            if not ok:
                raise ValueError(f"LamConfig.{field}: {why}")

        need(
            self.resolution % self.patch_size == 0,
            "resolution",
            f"{self.resolution} is not divisible by patch_size {self.patch_size}",
        )
        # Derived fields are recomputed, like the official model_post_init does.
        self.grid_size = self.resolution // self.patch_size
        self.embed_tokens = self.grid_size**2
        for field, dim, heads in (
            ("encoder_n_heads", self.encoder_embed_dim, self.encoder_n_heads),
            ("map_heads", self.encoder_embed_dim, self.map_heads),
            ("decoder_n_heads", self.decoder_embed_dim, self.decoder_n_heads),
        ):
            need(heads > 0 and dim % heads == 0, field, f"{heads} does not divide width {dim}")
        need(self.encoder_embed_dim % 4 == 0, "encoder_embed_dim", "2-D sin-cos PE needs a multiple of 4")
        need(self.decoder_embed_dim % 4 == 0, "decoder_embed_dim", "2-D sin-cos PE needs a multiple of 4")
        need(self.d_t >= 2, "d_t", "the IDM needs at least 2 frames per window")
        # The official MAP block squeezes the token axis, so n = 1 crashes there: refuse it here so
        # every checkpoint we write stays loadable by the official code.
        need(self.num_learned_tokens >= 2, "num_learned_tokens", "must be >= 2 (official code fails on 1)")
        need(self.max_stride >= 1, "max_stride", "must be >= 1")
        need(self.hz_feature_dim % 2 == 0, "hz_feature_dim", "must be even (sin and cos halves)")
        need(0 <= self.color_jitter < 1, "color_jitter", f"{self.color_jitter} must be in [0, 1)")
        need(0 <= self.hue_jitter <= 0.5, "hue_jitter", f"{self.hue_jitter} must be in [0, 0.5]")
        return self

    # ---- derived sizes used by the modules ----
    @property
    def latent_dim(self) -> int:
        """n * d: one transition's latent action, token-major."""
        return self.num_learned_tokens * self.action_latent_dim

    @property
    def proprio_steps(self) -> int:
        """S: native-rate states covering a clip at K_max, i.e. (d_t - 1) * K_max + 1."""
        return (self.d_t - 1) * self.max_stride + 1

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> LamConfig:
        """`LamConfig.preset("tiny" | "small" | "paper", **overrides)`."""
        if name not in PRESETS:
            raise ValueError(f"unknown LamConfig preset {name!r}; choose from {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})
