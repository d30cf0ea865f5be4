"""Pre- and post-processing with the release's exact numerics, in pure torch (no torchvision).

Resize. The release calls torchvision's tensor `Resize((res, res))` (bilinear, antialias=True). For a
tensor, torchvision v1 casts uint8 to float32, calls `torch.nn.functional.interpolate(mode="bilinear",
align_corners=False, antialias=True)`, rounds (`torch.round`, half to even) and casts back to uint8;
float input is interpolated and returned unrounded. A float32-interpolate-round pipeline written out
by hand reproduces torchvision bit-exactly, so that is what `resize` does (its known answers:
tests/villax_models/lam/test_preprocess.py). Bilinear weights are non-negative, so the clamp to
[0, 255] before the cast never changes a value; it only guards the cast. Aspect ratio is not
preserved (squash), and frames already at the target size are returned untouched.

Normalisation (float32): x / 255, minus ImageNet mean, divided by ImageNet std, in that order.
Post-processing of FDM output: patches in (row, col, channel) order -> image, de-normalise, clamp to
[0, 255], cast to uint8 by truncation (not rounding).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def to_channel_first(x: torch.Tensor, channels: int = 3) -> torch.Tensor:
    """[..., H, W, C] or [..., C, H, W] -> [..., C, H, W]. Like the release, a last axis of size C
    means channel-last (so a width of 3 would be misread)."""
    if x.ndim >= 3 and x.shape[-1] == channels:
        return x.movedim(-1, -3)
    if x.ndim >= 3 and x.shape[-3] == channels:
        return x
    raise ValueError(f"expected frames shaped [..., H, W, {channels}] or [..., {channels}, H, W], got {tuple(x.shape)}")


def _check_pixels(x: torch.Tensor) -> None:
    if x.dtype != torch.uint8 and not x.is_floating_point():
        raise ValueError(f"frames must be uint8 or float in 0..255, got dtype {x.dtype}")


def resize(x: torch.Tensor, size: int) -> torch.Tensor:
    """[..., C, H, W] uint8 or float (0..255) -> [..., C, size, size], same dtype (torchvision-exact)."""
    _check_pixels(x)
    h, w = x.shape[-2:]
    if (h, w) == (size, size):
        return x
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])  # interpolate wants [M, C, H, W]
    # torchvision computes uint8 and half-precision input in float32 and casts back
    y = flat if x.dtype in (torch.float32, torch.float64) else flat.float()
    y = F.interpolate(y.contiguous(), size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    if x.dtype == torch.uint8:
        y = torch.round(y).clamp(0, 255).to(torch.uint8)
    elif y.dtype != x.dtype:
        y = y.to(x.dtype)
    return y.reshape(*lead, *y.shape[-3:])


def random_resized_crop_params(
    h: int, w: int, scale: tuple[float, float], ratio: tuple[float, float], generator: torch.Generator | None = None
) -> tuple[int, int, int, int]:
    """torchvision's RandomResizedCrop rule -> (top, left, height, width).

    Up to 10 draws of (area fraction ~ U(scale), log aspect ~ U(log ratio)); first that fits wins;
    otherwise a centre crop with the aspect ratio clamped into `ratio`.
    """

    def uniform(lo: float, hi: float) -> float:
        return lo + (hi - lo) * torch.rand((), generator=generator).item()

    area = h * w
    log_lo, log_hi = math.log(ratio[0]), math.log(ratio[1])
    for _ in range(10):
        target = area * uniform(*scale)
        aspect = math.exp(uniform(log_lo, log_hi))
        cw = int(round(math.sqrt(target * aspect)))
        ch = int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            top = int(torch.randint(0, h - ch + 1, (), generator=generator))
            left = int(torch.randint(0, w - cw + 1, (), generator=generator))
            return top, left, ch, cw
    in_ratio = w / h
    if in_ratio < min(ratio):
        cw, ch = w, int(round(w / min(ratio)))
    elif in_ratio > max(ratio):
        ch, cw = h, int(round(h * max(ratio)))
    else:
        cw, ch = w, h
    return (h - ch) // 2, (w - cw) // 2, ch, cw


def random_resized_crop(
    clips: torch.Tensor,
    size: int,
    scale: tuple[float, float],
    ratio: tuple[float, float],
    level: str = "clip",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """clips [B, T, C, H, W] -> [B, T, C, size, size]. One crop for all frames of a clip ("clip") or
    for the whole batch ("batch"), so the crop never looks like camera motion inside a clip."""
    h, w = clips.shape[-2:]
    params = random_resized_crop_params(h, w, scale, ratio, generator)
    out = []
    for b in range(clips.shape[0]):
        if level == "clip" and b > 0:
            params = random_resized_crop_params(h, w, scale, ratio, generator)
        top, left, ch, cw = params
        out.append(resize(clips[b, :, :, top : top + ch, left : left + cw], size))
    return torch.stack(out)


def color_jitter(
    clips: torch.Tensor, strength: float, generator: torch.Generator | None = None, hue: float = 0.0
) -> torch.Tensor:
    """clips [B, T, C, H, W] in 0..255 -> float32 jittered: brightness, contrast and saturation
    factors in [1 - strength, 1 + strength], then a hue rotation by up to +-``hue`` of a turn (the
    paper's four adjustments). One draw per clip, so the jitter is constant in time and cannot be
    mistaken for a latent action. RGB only."""
    x = clips.float()
    b = x.shape[0]

    def uniform() -> torch.Tensor:
        return (2 * torch.rand(b, generator=generator) - 1).to(x.device).view(b, 1, 1, 1, 1)

    gray_w = torch.tensor([0.299, 0.587, 0.114], device=x.device).view(1, 1, 3, 1, 1)
    x = (x * (1 + strength * uniform())).clamp(0, 255)  # brightness
    mean = (x * gray_w).sum(2, keepdim=True).mean(dim=(1, 3, 4), keepdim=True)  # clip-mean grey
    c = 1 + strength * uniform()
    x = (c * x + (1 - c) * mean).clamp(0, 255)  # contrast
    gray = (x * gray_w).sum(2, keepdim=True)
    s = 1 + strength * uniform()
    x = (s * x + (1 - s) * gray).clamp(0, 255)  # saturation
    if hue > 0:  # rotate the chroma plane of YIQ, which keeps luma: a hue shift without HSV round trips
        theta = (2 * math.pi * hue * uniform()).view(b)
        cos, sin = torch.cos(theta), torch.sin(theta)
        to_yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], device=x.device)
        rot = torch.zeros(b, 3, 3, device=x.device)
        rot[:, 0, 0] = 1
        rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = cos, -sin, sin, cos
        m = torch.linalg.inv(to_yiq) @ rot @ to_yiq  # [B, 3, 3] RGB -> RGB
        x = torch.einsum("bij,btjhw->btihw", m, x).clamp(0, 255)
    return x


def normalize(x: torch.Tensor) -> torch.Tensor:
    """[..., C, H, W] uint8/float 0..255 -> float32 ImageNet-normalised (x/255 - mean) / std."""
    x = x.movedim(-3, -1).float()  # channel-last for the per-channel broadcast, as released
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=x.device)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=x.device)
    return ((x / 255 - mean) / std).movedim(-1, -3).contiguous()


def preprocess(
    clips: torch.Tensor,
    resolution: int,
    *,
    augment: bool = False,
    crop_scale: tuple[float, float] = (0.8, 1.0),
    crop_ratio: tuple[float, float] = (0.75, 4 / 3),
    level: str = "clip",
    jitter: float = 0.0,
    hue: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Frames/clips (channel-last or -first, uint8 or 0..255 float) -> normalised [..., C, res, res].

    augment=False is the release's inference path (plain resize). augment=True needs [B, T, ...]
    clips and applies the random resized crop (+ optional colour jitter and hue shift, 0 = off as
    released).
    """
    _check_pixels(clips)
    x = to_channel_first(clips)
    if augment:
        if x.ndim != 5:
            raise ValueError(f"augmentation needs clips [B, T, C, H, W], got {tuple(x.shape)}")
        x = random_resized_crop(x, resolution, crop_scale, crop_ratio, level, generator)
        if jitter > 0 or hue > 0:
            x = color_jitter(x, jitter, generator, hue)
    else:
        x = resize(x, resolution)
    return normalize(x)


def patchify(images: torch.Tensor, p: int) -> torch.Tensor:
    """[M, C, H, W] -> [M, N, p*p*C], patches row-major, values in (row, col, channel) order."""
    m, c, h, w = images.shape
    x = images.reshape(m, c, h // p, p, w // p, p)  # [M, C, gh, p1, gw, p2]
    return x.permute(0, 2, 4, 3, 5, 1).reshape(m, (h // p) * (w // p), p * p * c)


def unpatchify(patches: torch.Tensor, p: int, channels: int = 3) -> torch.Tensor:
    """Inverse of `patchify` for a square grid: [M, N, p*p*C] -> [M, C, G*p, G*p]."""
    m, n, _ = patches.shape
    g = math.isqrt(n)
    x = patches.reshape(m, g, g, p, p, channels)  # [M, gh, gw, p1, p2, C]
    return x.permute(0, 5, 1, 3, 2, 4).reshape(m, channels, g * p, g * p)


def to_uint8(images: torch.Tensor) -> torch.Tensor:
    """Normalised [..., C, H, W] -> uint8: (x * std + mean) * 255, clamp, truncate (as released)."""
    x = images.movedim(-3, -1).float()
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=x.device)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=x.device)
    x = ((x * std + mean) * 255).clamp(0, 255)
    return x.to(torch.uint8).movedim(-1, -3).contiguous()
