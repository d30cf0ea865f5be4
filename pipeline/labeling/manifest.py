"""The label-set manifest (``<root>/labels/<set>/manifest.json``): which model made the labels, and how many.

A label set belongs to exactly one checkpoint: ``checkpoint.hash`` (:mod:`pipeline.labeling.checkpoint`).
Writing into a set with another hash, or in another mode, is refused (:func:`check_compatible`); label
sets of different checkpoints live side by side under ``labels/``. The manifest also carries the
LamConfig, the code version, the codebook (``codebook.vectors[k]`` is code k's d-vector, float32 values,
so ``codes`` expand to vectors without loading the model), per-dataset/per-phase counts and, in fast
mode, the measured agreement with exact mode. Written atomically; the identity part first (before any
label is written), the counts after each run.
"""

from __future__ import annotations

import json
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline import __version__, schema, storage
from pipeline.errors import VillaxError
from pipeline.labeling.plan import LABEL_FORMAT
from pipeline.layout import StoreLayout

if TYPE_CHECKING:  # the checkpoint module loads torch; readers of a manifest need none of it
    from pipeline.labeling.checkpoint import LoadedCheckpoint

MANIFEST_VERSION = 1


class LabelSetMismatch(VillaxError):
    """The label set exists and was made by another checkpoint (or in another mode)."""


def code_info() -> dict[str, Any]:
    out: dict[str, Any] = {"villax_pipeline": __version__, "label_format": LABEL_FORMAT}
    try:
        here = Path(__file__).resolve().parent
        out["git_commit"] = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def read(root: str, label_set: str) -> dict[str, Any] | None:
    """The set's manifest, None when the set does not exist yet."""
    uri = StoreLayout(root).label_manifest(label_set)
    try:
        return json.loads(storage.read_text(uri))
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as exc:
        raise VillaxError(f"{uri}: not valid JSON ({exc}); the label set's manifest is damaged") from None


def read_manifest(uri: str, label_set: str | None = None) -> dict[str, Any]:
    """A manifest by its file URI (``.../labels/<set>/manifest.json``), or by (root, label_set)."""
    if label_set is not None:
        m = read(uri, label_set)
        if m is None:
            raise VillaxError(f"{StoreLayout(uri).label_manifest(label_set)}: no such label-set manifest")
        return m
    try:
        return json.loads(storage.read_text(uri))
    except FileNotFoundError:
        raise VillaxError(f"{uri}: no such label-set manifest") from None
    except json.JSONDecodeError as exc:
        raise VillaxError(f"{uri}: not valid JSON ({exc}); the label set's manifest is damaged") from None


def write(root: str, label_set: str, manifest: dict[str, Any]) -> None:
    text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
    storage.write_text(StoreLayout(root).label_manifest(label_set), text)


def identity(
    label_set: str, ckpt: LoadedCheckpoint, mode: str, store_vectors: bool, store_tokens: bool
) -> dict[str, Any]:
    """The part of the manifest fixed at creation: checkpoint, config, codebook, mode."""
    cfg = ckpt.model.config
    book = ckpt.model.vq.embedding.weight.detach().float().cpu().numpy()
    return dict(
        manifest_version=MANIFEST_VERSION,
        label_set=label_set,
        mode=mode,
        checkpoint=dict(
            path=ckpt.path,
            hash=ckpt.hash,
            architecture=ckpt.meta.get("architecture"),
            version=ckpt.meta.get("version"),
            description=ckpt.meta.get("description", ""),
        ),
        lam_config=cfg.model_dump(mode="json"),
        n_tokens=cfg.num_learned_tokens,
        code_dim=cfg.action_latent_dim,
        d_t=cfg.d_t,
        codebook=dict(
            n_codes=int(book.shape[0]), dim=int(book.shape[1]), vectors=[[float(v) for v in row] for row in book]
        ),
        schema=dict(id="latent_label", version=schema.load("latent_label").version),
        columns=dict(code_vectors=store_vectors, tokens=store_tokens),
        code_version=code_info(),
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        datasets={},
        agreement=None,
    )


def check_compatible(existing: dict[str, Any], ckpt_hash: str, mode: str, root: str, label_set: str) -> None:
    uri = StoreLayout(root).label_manifest(label_set)
    have = (existing.get("checkpoint") or {}).get("hash")
    if have != ckpt_hash:
        raise LabelSetMismatch(
            f"{uri}: label set '{label_set}' was made by checkpoint {have[:12] if have else '?'}... "
            f"({(existing.get('checkpoint') or {}).get('path', '?')}); this checkpoint hashes to {ckpt_hash[:12]}... "
            f"Refusing to mix labels of two models: choose another --label-set"
        )
    if existing.get("mode") != mode:
        raise LabelSetMismatch(
            f"{uri}: label set '{label_set}' holds mode '{existing.get('mode')}' labels; "
            f"refusing to add mode '{mode}' labels to it: choose another --label-set"
        )


def codebook(manifest: dict[str, Any]) -> np.ndarray:
    """numpy float32 [n_codes, d] from a manifest."""
    return np.asarray(manifest["codebook"]["vectors"], dtype=np.float32)


def expand_codes(manifest: dict[str, Any], codes):
    """codes [..., n] int -> post-VQ vectors [..., n*d] float32 (token-major, like ``idm``), no model needed."""
    book = codebook(manifest)
    c = np.asarray(codes)
    return book[c].reshape(*c.shape[:-1], c.shape[-1] * book.shape[1])
