"""Per-dataset standardisation of decoded RLDS episodes, driven by the registry's ``reader:`` options.

Every OXE dataset stores state, action, gripper and language differently (see the registry comments for
each dataset's canonical layout). :class:`RldsOptions` describes, as data, how to turn one dataset's raw
step arrays into the canonical vectors of :class:`pipeline.ingest.base.RawEpisode`: rotations as Euler
angles (roll, pitch, yaw), gripper +1 = open / 0 = closed.

Paths are ``/``-separated and relative to the step (``observation/state``, ``action/world_vector``,
``action_dict/cartesian_velocity``). A path segment may itself contain ``/`` (kuka's
``observation/clip_function_input/base_pose_tool_reached``): the longest key that exists wins.

Order of operations for one episode: (1) ``drop_first_step`` removes raw step 0 from every array;
(2) state and action parts are read, sliced, converted and concatenated, gripper parts normalised on the
whole (remaining) sequence; (3) ``drop_zero_action_steps`` removes steps whose non-gripper, non-constant
action dims are all exactly zero.
"""

from __future__ import annotations

import re
import zlib
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.errors import BadInput, config_error

_LANGUAGE = re.compile(r"^(none|(step|observation|observation_codepoints|episode):[A-Za-z0-9_./-]+)$")


class GripperOptions(BaseModel):
    """How one raw gripper dimension maps to the canonical +1 = open / 0 = closed.

    Applied in this order: ``relative`` (±1 commands held into an absolute state; the result is already
    open=1/closed=0, the affine map is skipped) or the affine map ``(x - closed_value) / (open_value -
    closed_value)``; then ``clip`` to [0, 1]; then ``binarize``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    relative: Literal["close_positive", "open_positive"] | None = Field(
        default=None,
        description="raw values are relative commands: >thr closes (close_positive) or opens; |x|<=thr keeps",
    )
    relative_threshold: float = Field(default=0.1, ge=0)
    open_value: float = 1.0
    closed_value: float = 0.0
    clip: bool = False
    binarize: bool = Field(
        default=False,
        description=(">= open_above -> 1, <= closed_below -> 0, values between take the next definite state"),
    )
    closed_below: float = 0.05
    open_above: float = 0.95

    @model_validator(mode="after")
    def _check(self) -> GripperOptions:
        if self.open_value == self.closed_value:
            raise ValueError("open_value and closed_value must differ")
        if not self.closed_below < self.open_above:
            raise ValueError("closed_below must be smaller than open_above")
        return self


class Part(BaseModel):
    """One slice of the canonical state or action vector."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    key: str | None = Field(
        default=None, description="step-relative path, e.g. observation/state or action/world_vector"
    )
    slice: tuple[int, int] | None = Field(default=None, description="[start, stop) on the last axis")
    convert: Literal["quat_to_euler"] | None = Field(default=None, description="quaternion xyzw -> roll, pitch, yaw")
    decode: Literal["zlib_float32"] | None = Field(
        default=None, description="values stored as zlib-compressed raw float32 bytes (kuka); passes float data through"
    )
    gripper: GripperOptions | None = None
    const: float | None = Field(default=None, description="a constant part (padding) instead of a key")
    size: int | None = Field(default=None, ge=1, description="width of a const part")

    @model_validator(mode="after")
    def _check(self) -> Part:
        if (self.key is None) == (self.const is None):
            raise ValueError("a part needs exactly one of 'key' or 'const'")
        if self.const is not None and (self.size is None or self.slice or self.convert or self.decode or self.gripper):
            raise ValueError("a 'const' part takes only 'size'")
        if self.key is not None and self.size is not None:
            raise ValueError("'size' is only for 'const' parts")
        if self.slice is not None and not 0 <= self.slice[0] < self.slice[1]:
            raise ValueError(f"slice {list(self.slice)} must satisfy 0 <= start < stop")
        if self.convert == "quat_to_euler" and self.slice is not None and self.slice[1] - self.slice[0] != 4:
            raise ValueError("quat_to_euler needs a slice of width 4")
        if self.convert and self.gripper:
            raise ValueError("a part is either a rotation ('convert') or a 'gripper'")
        return self


class RldsOptions(BaseModel):
    """The ``reader:`` block of a ``source_format: rlds`` registry entry."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image_keys: dict[str, str] = Field(
        default_factory=dict, description="camera -> key under observation/ (default: the camera name)"
    )
    state: list[Part] = Field(
        default_factory=list, description="concatenated into the canonical state; empty: no state"
    )
    action: str | list[Part] | None = Field(
        default="action", description="a step-level tensor path, or parts; null: no action"
    )
    language: str = Field(
        default="step:language_instruction",
        description="step:PATH | observation:KEY | observation_codepoints:KEY | episode:PATH | none",
    )
    drop_first_step: bool = False
    drop_zero_action_steps: bool = False

    @model_validator(mode="after")
    def _check(self) -> RldsOptions:
        if not _LANGUAGE.match(self.language):
            raise ValueError(
                f"language '{self.language}' is not one of step:PATH, observation:KEY, "
                "observation_codepoints:KEY, episode:PATH, none"
            )
        if self.drop_zero_action_steps and self.action is None:
            raise ValueError("drop_zero_action_steps needs an action")
        return self

    @property
    def action_parts(self) -> list[Part]:
        if self.action is None:
            return []
        if isinstance(self.action, str):
            return [Part(key=self.action)]
        return list(self.action)


def parse_options(dataset_id: str, reader: dict[str, Any]) -> RldsOptions:
    """Validate a registry ``reader:`` dict; the error names the dataset and the field."""
    try:
        return RldsOptions.model_validate(reader or {})
    except ValidationError as exc:
        raise config_error(exc, "registry", f"{dataset_id}.reader") from None


def required_step_paths(opts: RldsOptions) -> set[str]:
    """Step-relative paths the options read (to decode only those)."""
    paths = {p.key for p in opts.state + opts.action_parts if p.key}
    kind, _, key = opts.language.partition(":")
    if kind == "step":
        paths.add(key)
    elif kind in ("observation", "observation_codepoints"):
        paths.add(f"observation/{key}")
    return paths


def resolve(tree: Any, path: str) -> Any:
    """Look up a '/'-path in nested mappings (dicts, tfds FeaturesDicts), preferring the longest key that
    exists (keys may contain '/')."""
    node, rest = tree, path
    while rest:
        if not hasattr(node, "keys"):
            raise KeyError(path)
        keys, parts = set(node.keys()), rest.split("/")
        for n in range(len(parts), 0, -1):
            cand = "/".join(parts[:n])
            if cand in keys:
                node, rest = node[cand], "/".join(parts[n:])
                break
        else:
            raise KeyError(path)
    return node


# --- conversions -----------------------------------------------------------------------------------


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Quaternions [..., 4] as (x, y, z, w) -> Euler [..., 3] (roll, pitch, yaw), R = Rz(yaw) Ry(pitch) Rx(roll)."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(norm > 0, norm, 1.0)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def decode_zlib_float32(values: np.ndarray, num_steps: int) -> np.ndarray:
    """Kuka's quirk: per-step zlib-compressed raw float32 bytes -> [T, D]. Float input passes through."""
    arr = np.asarray(values)
    if arr.dtype != object and arr.dtype.kind not in "SU":
        return arr
    rows = [np.frombuffer(zlib.decompress(bytes(v)), dtype=np.float32) for v in arr.reshape(num_steps)]
    return np.stack(rows) if rows else np.zeros((0, 0), np.float32)


def relative_to_absolute(cmd: np.ndarray, close_positive: bool, threshold: float) -> np.ndarray:
    """Relative ±1 gripper commands -> absolute state (1 = open, 0 = closed) after each step.

    A command holds until the next one. Before the first command the gripper is taken to be in the state
    opposite to it (a first 'close' implies it was open); with no command at all it is open.
    """
    c = np.asarray(cmd, dtype=np.float64).reshape(-1)
    closing, opening = (c > threshold, c < -threshold) if close_positive else (c < -threshold, c > threshold)
    target = np.where(opening, 1.0, np.where(closing, 0.0, np.nan))
    known = np.flatnonzero(~np.isnan(target))
    state = 1.0 if known.size == 0 else 1.0 - target[known[0]]
    out = np.empty_like(target)
    for t, v in enumerate(target):
        if not np.isnan(v):
            state = v
        out[t] = state
    return out


def binarize(g: np.ndarray, closed_below: float, open_above: float) -> np.ndarray:
    """Continuous gripper (1 open) -> {0, 1}; in-between values take the next definite state (scan backwards)."""
    g = np.asarray(g, dtype=np.float64).reshape(-1)
    out = np.empty_like(g)
    state = 1.0 if (g.size and g[-1] >= open_above) else 0.0
    for t in range(g.size - 1, -1, -1):
        if g[t] >= open_above:
            state = 1.0
        elif g[t] <= closed_below:
            state = 0.0
        out[t] = state
    return out


def normalize_gripper(x: np.ndarray, opt: GripperOptions) -> np.ndarray:
    """[T, k] raw gripper values -> [T, k] canonical (+1 open / 0 closed)."""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for j in range(x.shape[1]):
        v = x[:, j]
        if opt.relative:
            v = relative_to_absolute(v, opt.relative == "close_positive", opt.relative_threshold)
        else:
            v = (v - opt.closed_value) / (opt.open_value - opt.closed_value)
        if opt.clip:
            v = np.clip(v, 0.0, 1.0)
        if opt.binarize:
            v = binarize(v, opt.closed_below, opt.open_above)
        cols.append(v)
    return np.stack(cols, axis=1) if cols else x


# --- assembling canonical vectors ------------------------------------------------------------------


def _part_values(part: Part, steps: dict[str, Any], num_steps: int, where: str) -> np.ndarray:
    try:
        raw = resolve(steps, part.key)
    except KeyError:
        raise BadInput("missing_key", f"{where}: step key '{part.key}' not found") from None
    if part.decode == "zlib_float32":
        raw = decode_zlib_float32(raw, num_steps)
    arr = np.asarray(raw)
    if arr.dtype == object or arr.dtype.kind in "SU":
        raise BadInput(
            "bad_encoding", f"{where}: '{part.key}' holds bytes/strings, not numbers (set decode: zlib_float32?)"
        )
    arr = arr.astype(np.float64).reshape(num_steps, -1)
    if part.slice is not None:
        lo, hi = part.slice
        if hi > arr.shape[1]:
            raise BadInput(
                "length_mismatch", f"{where}: slice [{lo}, {hi}) of '{part.key}' exceeds its width {arr.shape[1]}"
            )
        arr = arr[:, lo:hi]
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise BadInput("non_finite", f"{where}: '{part.key}' has NaN/Inf at step {bad}")
    if part.convert == "quat_to_euler":
        if arr.shape[1] != 4:
            raise BadInput(
                "length_mismatch", f"{where}: quat_to_euler on '{part.key}' needs 4 values, got {arr.shape[1]}"
            )
        arr = quat_to_euler(arr)
    if part.gripper is not None:
        arr = normalize_gripper(arr, part.gripper)
    return arr


def build_vector(
    parts: list[Part], steps: dict[str, Any], num_steps: int, where: str
) -> tuple[np.ndarray | None, np.ndarray]:
    """Concatenate ``parts`` -> ([T, D] float32 or None, bool mask [D] of 'motion' dims: not gripper, not const)."""
    if not parts:
        return None, np.zeros(0, bool)
    cols, motion = [], []
    for part in parts:
        if part.const is not None:
            arr = np.full((num_steps, part.size), part.const, np.float64)
        else:
            arr = _part_values(part, steps, num_steps, where)
        cols.append(arr)
        motion.append(np.full(arr.shape[1], part.const is None and part.gripper is None))
    out = np.concatenate(cols, axis=1).astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise BadInput("non_finite", f"{where}: canonical vector has NaN/Inf after conversion")
    return out, np.concatenate(motion)


def _text(v: Any) -> str:
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).decode("utf-8", errors="replace")
    return str(v)


def episode_language(opts: RldsOptions, steps: dict[str, Any], episode: dict[str, Any], where: str) -> str:
    """The episode's instruction: the first non-empty value over the steps ('' for language: none)."""
    kind, _, key = opts.language.partition(":")
    if kind == "none":
        return ""
    try:
        if kind == "episode":
            return _text(resolve(episode, key)).strip()
        values = resolve(steps, key if kind == "step" else f"observation/{key}")
    except KeyError:
        raise BadInput("missing_key", f"{where}: language key '{key}' not found ({opts.language})") from None
    if kind == "observation_codepoints":
        for row in np.asarray(values).reshape(len(values), -1):
            cut = np.flatnonzero(row == 0)
            row = row[: cut[0]] if cut.size else row
            if row.size:
                try:
                    return "".join(chr(int(c)) for c in row).strip()
                except (ValueError, OverflowError):
                    raise BadInput("bad_encoding", f"{where}: '{key}' holds invalid code points") from None
        return ""
    for v in np.asarray(values, dtype=object).reshape(-1):
        s = _text(v).strip()
        if s:
            return s
    return ""
