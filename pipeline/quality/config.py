"""Quality thresholds as YAML: defaults per source kind (robot | human) and per-dataset overrides.

    version: 1
    defaults:                      # every dataset
      thresholds: {blur_min: 15}
    kinds:
      human: {thresholds: {shake_max: 6.0}, analysis: {cut_detector: content}}
    datasets:
      bridge: {thresholds: {blur_rel_min: 0.3}}

Each level holds two sections: ``analysis`` (how frames are decoded and measured: changing it re-decodes
the videos) and ``thresholds`` (how the measurements are judged: changing only these re-decides from the
stored measurements in seconds). The packaged ``pipeline/quality/defaults.yaml`` is read first, then the
user's file; a value is taken from, in increasing precedence: packaged defaults, packaged kind, packaged
dataset, your defaults, your kind, your dataset. So a value in your file always wins.

Validated at load: unknown keys and bad values raise :class:`ConfigError` naming the file and the field
(``quality.yaml: field 'datasets.bridge.thresholds.blur_mn': extra inputs are not permitted``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from pipeline.errors import ConfigError, config_error
from pipeline.fingerprint import fingerprint
from pipeline.quality.metrics import METRICS_VERSION

Kind = Literal["robot", "human"]
KINDS: tuple[str, ...] = ("robot", "human")
PACKAGED = "pipeline/quality/defaults.yaml"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Analysis(_Strict):
    """How frames are read and measured (pass 1; part of the measurement fingerprint)."""

    camera: str | None = Field(None, description="camera to score; None: the episode's primary camera")
    short_side: int = Field(
        128, ge=16, le=2160, description="frames are scored at this short side (px), never upscaled"
    )
    motion_short_side: int = Field(
        64, ge=8, le=512, description="short side (about: halved with pyrDown) for phase-correlation motion"
    )
    cut_short_side: int = Field(64, ge=16, le=512, description="short side of frames fed to PySceneDetect")
    detect_cuts: bool = Field(True, description="run scene-cut detection")
    cut_detector: Literal["adaptive", "content"] = Field("adaptive", description="PySceneDetect detector")
    cut_threshold: float = Field(27.0, gt=0, description="ContentDetector threshold / AdaptiveDetector min_content_val")
    cut_adaptive_threshold: float = Field(3.0, gt=0, description="AdaptiveDetector adaptive_threshold")
    cut_min_scene_s: float = Field(0.5, ge=0, description="minimum scene length (s) between two cuts")
    cut_every: int = Field(
        1,
        ge=1,
        le=8,
        description="feed PySceneDetect every n-th frame (cheaper; cuts are still placed on the "
        "exact frame by the per-frame difference). The adaptive detector then sees n-times larger "
        "motion between its frames: use 'content' with n > 1",
    )
    blur_every: int = Field(
        2, ge=1, description="measure blur on every n-th frame (blur is judged by its median: sampling is enough)"
    )
    motion_every: int = Field(
        2, ge=1, description="measure global motion on every n-th frame pair (shake is a median: sampling is enough)"
    )
    hash_frames: int = Field(16, ge=1, le=256, description="frames per episode hashed for near-duplicate search")
    dark_level: int = Field(20, ge=1, le=255, description="luma below this counts as a dark pixel")
    bright_level: int = Field(245, ge=0, le=254, description="luma above this counts as an over-exposed pixel")
    change_level: int = Field(
        12, ge=1, le=254, description="a pixel whose luma changes by more than this between frames has changed"
    )
    lowdim_sample_rows: int = Field(
        32, ge=1, le=4096, description="state/action rows sampled per episode for dataset statistics"
    )


class Thresholds(_Strict):
    """How measurements are judged (pass 2). ``None`` disables a check."""

    # --- episode-level drops
    blur_min: float | None = Field(15.0, ge=0, description="drop when the median variance of the Laplacian is below")
    blur_rel_min: float | None = Field(0.25, ge=0, description="drop when blur < this x the dataset's median blur")
    contrast_min: float | None = Field(5.0, ge=0, description="drop when the median luma std is below")
    dark_pixel_fraction: float = Field(
        0.9, gt=0, le=1, description="a frame is dark when this fraction of pixels is dark"
    )
    overexposed_pixel_fraction: float = Field(
        0.5, gt=0, le=1, description="a frame is over-exposed when this fraction of pixels is blown out"
    )
    max_dark_fraction: float | None = Field(
        0.5, ge=0, le=1, description="drop when more frames are dark (fewer: trimmed)"
    )
    max_overexposed_fraction: float | None = Field(
        0.5, ge=0, le=1, description="drop when more frames are over-exposed (fewer: trimmed)"
    )
    shake_max: float | None = Field(
        5.0, gt=0, description="drop when camera shake (median high-pass global motion, % of short side/frame) is above"
    )
    max_static_fraction: float | None = Field(
        0.9, ge=0, le=1, description="drop when a larger fraction of steps is static"
    )
    min_duration_s: float | None = Field(None, ge=0, description="drop shorter episodes")
    min_transitions: int | None = Field(
        1,
        ge=1,
        description="drop episodes with fewer latent-action transitions (frame t to t+K at the dataset's "
        "stride K); kept segments need K + this many steps",
    )
    max_duration_s: float | None = Field(None, gt=0, description="drop longer episodes")
    min_width: int | None = Field(64, ge=1, description="drop narrower videos (native px)")
    min_height: int | None = Field(64, ge=1, description="drop lower videos (native px)")
    aspect_min: float | None = Field(0.33, gt=0, description="drop when width/height is below")
    aspect_max: float | None = Field(3.0, gt=0, description="drop when width/height is above")
    duplicate_hamming: float | None = Field(
        6.0,
        ge=0,
        le=64,
        description="near-duplicate when the mean Hamming distance of aligned "
        "frame hashes is at most this (of 64 bits)",
    )
    duplicate_length_tol: float = Field(
        0.1, ge=0, le=1, description="near-duplicates differ in length by at most this fraction"
    )
    duplicate_state_rel: float = Field(
        0.05, ge=0, description="robot near-duplicates also need states within this x the dataset's state spread"
    )
    lowdim_nonfinite_max: int | None = Field(0, ge=0, description="drop when more NaN/Inf state/action values")
    lowdim_range_k: float | None = Field(
        10.0, gt=0, description="a value is out of range beyond [p1 - k*scale, p99 + k*scale] of the dataset"
    )
    lowdim_out_of_range_max: int = Field(0, ge=0, description="drop when more out-of-range state/action values")
    require_language: bool | None = Field(
        None, description="drop episodes without language; None: the registry's requires_language"
    )
    # --- frame-level trimming / splitting
    static_diff_max: float = Field(
        1.0, ge=0, description="consecutive frames are frozen when the mean abs luma change (0-255) is at most this ..."
    )
    static_changed_max: float | None = Field(
        0.005,
        ge=0,
        le=1,
        description="... and at most this fraction of pixels changed by more "
        "than analysis.change_level (None: no pixel test)",
    )
    static_min_s: float = Field(1.0, ge=0, description="static runs at least this long are trimmed")
    static_require_action: bool = Field(
        True, description="robot data: static = frames frozen AND action ~0 (False: frames only)"
    )
    static_action_rel: float = Field(
        0.05,
        ge=0,
        description="action ~0: |a| (or its change) <= this x the dataset's 90th percentile |a|, per dimension",
    )
    static_action_mode: Literal["zero", "unchanged", "either"] = Field(
        "either", description="zero: delta actions ~0; unchanged: targets constant"
    )
    gripper_dim: int | None = Field(
        -1, description="action dimension of the gripper (must not change in a static run); None: none"
    )
    trim_dark: bool = Field(True, description="remove dark frames (runs of any length)")
    trim_overexposed: bool = Field(True, description="remove over-exposed frames")
    split_at_cuts: bool = Field(True, description="split at scene cuts")
    min_segment_s: float = Field(1.0, ge=0, description="kept segments shorter than this are discarded")
    min_segment_steps: int = Field(2, ge=1, description="... and at least this many steps")
    min_kept_fraction: float = Field(0.0, ge=0, le=1, description="drop when less of the episode is kept")

    @model_validator(mode="after")
    def _ranges(self) -> Thresholds:
        for lo, hi in (("min_duration_s", "max_duration_s"), ("aspect_min", "aspect_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if a is not None and b is not None and a > b:
                raise ValueError(f"{lo} ({a}) is above {hi} ({b})")
        return self


class Section(_Strict):
    analysis: dict[str, Any] = Field(default_factory=dict)
    thresholds: dict[str, Any] = Field(default_factory=dict)


class QualityFile(_Strict):
    version: Literal[1] = 1
    defaults: Section = Field(default_factory=Section)
    kinds: dict[Kind, Section] = Field(default_factory=dict)
    datasets: dict[str, Section] = Field(default_factory=dict)


@dataclass(frozen=True)
class Resolved:
    """The effective settings for one dataset."""

    dataset_id: str
    kind: str
    analysis: Analysis
    thresholds: Thresholds

    def analysis_fingerprint(self) -> str:
        """What the measurements depend on (pass 1): the analysis settings and the metrics' definitions.
        The decisions' fingerprint (pass 2) adds the thresholds: :func:`pipeline.quality.plan.settings_fingerprint`."""
        return fingerprint({"analysis": self.analysis.model_dump(), "metrics": METRICS_VERSION})

    def to_dict(self) -> dict[str, Any]:
        return {"analysis": self.analysis.model_dump(), "thresholds": self.thresholds.model_dump()}


class QualityConfig:
    """The packaged defaults plus an optional user file; ``resolve(dataset_id, kind)`` gives one dataset's settings."""

    def __init__(self, layers: list[tuple[str, QualityFile]]):
        self.layers = layers  # [(path, parsed file)], packaged first

    @property
    def paths(self) -> list[str]:
        return [p for p, _ in self.layers]

    def dataset_ids(self) -> set[str]:
        return {d for _, f in self.layers for d in f.datasets}

    def resolve(self, dataset_id: str, kind: str) -> Resolved:
        if kind not in KINDS:
            raise ConfigError("registry", f"{dataset_id}.kind", f"unknown kind '{kind}' (expected robot or human)")
        merged: dict[str, dict[str, Any]] = {"analysis": {}, "thresholds": {}}
        origin: dict[tuple[str, str], tuple[str, str]] = {}
        for path, f in self.layers:
            for where, sec in (
                ("defaults", f.defaults),
                (f"kinds.{kind}", f.kinds.get(kind)),
                (f"datasets.{dataset_id}", f.datasets.get(dataset_id)),
            ):
                if sec is None:
                    continue
                for name in ("analysis", "thresholds"):
                    for k, v in getattr(sec, name).items():
                        merged[name][k] = v
                        origin[(name, k)] = (path, f"{where}.{name}.{k}")
        out = {}
        for name, model in (("analysis", Analysis), ("thresholds", Thresholds)):
            try:
                out[name] = model.model_validate(merged[name])
            except ValidationError as exc:
                # a bad value is reported where it was written (file and section), when one file wrote it
                loc = exc.errors()[0]["loc"]
                written = origin.get((name, str(loc[0]))) if loc else None
                path, where = written or (self.paths[-1], name)
                raise config_error(
                    exc, path, where, field=(lambda _: "") if written else None, note=f" (dataset '{dataset_id}')"
                ) from None
        return Resolved(dataset_id, kind, out["analysis"], out["thresholds"])


@cache
def _field_adapter(model: type[BaseModel], name: str) -> TypeAdapter:
    info = model.model_fields[name]
    return TypeAdapter(Annotated[info.annotation, info])


def _parse(path: str, text: str) -> QualityFile:
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(path, "<yaml>", f"not valid YAML: {exc}") from None
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(path, "<root>", "expected a mapping with 'defaults', 'kinds' and/or 'datasets'")
    try:
        f = QualityFile.model_validate(doc)
    except ValidationError as exc:
        raise config_error(exc, path) from None
    # every section on its own: unknown keys and bad values are reported where they are written
    for where, sec in [
        ("defaults", f.defaults),
        *[(f"kinds.{k}", s) for k, s in f.kinds.items()],
        *[(f"datasets.{d}", s) for d, s in f.datasets.items()],
    ]:
        for name, model in (("analysis", Analysis), ("thresholds", Thresholds)):
            vals = getattr(sec, name)
            if not isinstance(vals, dict):
                raise ConfigError(path, f"{where}.{name}", "expected a mapping")
            for k, v in vals.items():
                if k not in model.model_fields:
                    close = [n for n in model.model_fields if n.split("_")[0] == str(k).split("_")[0]][:4]
                    hint = f" (known: {', '.join(close)})" if close else ""
                    raise ConfigError(path, f"{where}.{name}.{k}", f"unknown setting{hint}")
                try:
                    _field_adapter(model, k).validate_python(v)
                except ValidationError as exc:
                    raise config_error(exc, path, f"{where}.{name}.{k}") from None
    return f


def load_config(path: str | Path | None = None) -> QualityConfig:
    """Packaged defaults plus ``path`` (if given), each validated; raises ConfigError naming file and field."""
    layers = [(PACKAGED, _parse(PACKAGED, resources.files("pipeline.quality").joinpath("defaults.yaml").read_text()))]
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(str(p), "<file>", "quality config file not found")
        layers.append((str(p), _parse(str(p), p.read_text(encoding="utf-8"))))
    return QualityConfig(layers)
