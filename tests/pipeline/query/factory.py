"""Small roots for the query / report / probe / ACT tests, written with the real writers and schemas.

World (``make_world``):
    bridge      robot, 5 Hz (K=2), camera image, state 3 / action 2; 4 episodes, the last one dropped
    jaco_play   robot, 10 Hz (K=3), cameras image + image_wrist, state 4 / action 3; 2 episodes
    demo_ego    human, 10 Hz (K=3), camera ego, no state / action; 2 episodes

Frames tell what they show: red = (8 * step + 40) % 256, green = the dataset's GREEN (+100 on the
wrist camera), blue = 40 * episode number. States / actions encode (episode, step, dim) exactly.
Labels: one per kept t with t + K inside the segment; codes from ``code_fn`` (default below).

Every table is committed as the stages commit it: parts first, then the unit's marker (episodes through
EpisodeStore, quality through pipeline.quality.results, labels through a label-set ledger), at paths
from pipeline.layout, so ``root`` may be a local folder or a URI (``s3://...``).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
import yaml

from pipeline import schema, storage
from pipeline.engine import Counts, UnitOutcome, WorkUnit, commit_unit
from pipeline.ingest.base import RawEpisode
from pipeline.ingest.writer import EpisodeWriter
from pipeline.labeling import labelset
from pipeline.labeling.writer import code_columns
from pipeline.layout import StoreLayout
from pipeline.mixture.build import build_mixture as _build
from pipeline.mixture.spec import parse_spec
from pipeline.quality import results as quality_results
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore, unit_id_for
from villax_models.lam import LamConfig, LatentActionModel

SIZE = (32, 64)  # width a multiple of 32: decord serves random access (it fails on 48-wide frames)
GREEN = {"bridge": 60, "jaco_play": 90, "demo_ego": 120}
N_CODES, CODE_DIM, N_TOK = 16, 4, 2


def step_value(i: int) -> int:
    return (8 * i + 40) % 256


def frames_for(dataset_id: str, ep: int, n: int, wrist: bool = False) -> np.ndarray:
    f = np.zeros((n, *SIZE, 3), np.uint8)
    for i in range(n):
        f[i, :, :, 0] = step_value(i)
        f[i, :, :, 1] = GREEN[dataset_id] + (100 if wrist else 0)
        f[i, :, :, 2] = 40 * ep
    return f


def state_for(ep: int, n: int, dim: int) -> np.ndarray:
    return (ep * 100 + np.arange(n)[:, None] + 0.1 * np.arange(dim)[None, :]).astype(np.float32)


def action_for(ep: int, n: int, dim: int) -> np.ndarray:
    return (-(ep * 10) - 0.5 * np.arange(n)[:, None] - np.arange(dim)[None, :]).astype(np.float32)


@dataclass
class DsSpec:
    dataset_id: str
    lengths: list[int]
    state_dim: int = 0
    action_dim: int = 0
    cameras: tuple[str, ...] = ()
    # per episode: list of (start, end) kept segments; None = dropped
    segments: list[list[tuple[int, int]] | None] = field(default_factory=list)
    action_fn: Callable | None = None  # (ep, n, dim) -> float32 [n, dim]; default action_for


WORLD = [
    DsSpec("bridge", [12, 10, 9, 8], 3, 2, ("image",), [[(0, 12)], [(0, 4), (5, 10)], [(1, 9)], None]),
    DsSpec("jaco_play", [14, 11], 4, 3, ("image", "image_wrist"), [[(0, 14)], [(0, 11)]]),
    DsSpec("demo_ego", [12, 10], 0, 0, ("ego",), [[(0, 12)], [(0, 10)]]),
]


@dataclass
class World:
    root: str
    ids: dict[str, list[str]]  # dataset -> episode ids in episode-number order
    specs: dict[str, DsSpec]
    strides: dict[str, int]

    def ep_number(self, dataset_id: str, episode_id: str) -> int:
        return self.ids[dataset_id].index(episode_id)


def make_world(root: str, datasets: list[DsSpec] | None = None, with_frames: bool = True) -> World:
    reg = load_registry()
    store = EpisodeStore(str(root))
    ids: dict[str, list[str]] = {}
    specs = {d.dataset_id: d for d in (datasets or WORLD)}
    for ds in specs.values():
        spec = reg.get(ds.dataset_id)
        unit = f"{ds.dataset_id}/unit-0"
        w = EpisodeWriter(store, spec, unit)
        for k, n in enumerate(ds.lengths):
            frames = {}
            if with_frames:
                for ci, cam in enumerate(ds.cameras):
                    frames[cam] = frames_for(ds.dataset_id, k, n, wrist=ci > 0)
            w.add(
                RawEpisode(
                    dataset_id=ds.dataset_id,
                    source_key=f"ep{k}",
                    source_uri=f"mem://{ds.dataset_id}#{k}",
                    language=f"task {k} of {ds.dataset_id}",
                    timestamps=np.arange(n) / spec.control_hz if not frames else None,
                    states=state_for(k, n, ds.state_dim) if ds.state_dim else None,
                    actions=(ds.action_fn or action_for)(k, n, ds.action_dim) if ds.action_dim else None,
                    frames=frames,
                )
            )
        store.commit_unit(ds.dataset_id, unit, w.episodes, w.steps, [], dict(written=len(w.episodes)))
        ids[ds.dataset_id] = [e["episode_id"] for e in w.episodes]
        write_quality(str(root), ds.dataset_id, ids[ds.dataset_id], ds)
    return World(str(root), ids, specs, {d: reg.get(d).frame_stride for d in specs})


def write_quality(root: str, dataset_id: str, eids: list[str], ds: DsSpec) -> None:
    scores, segs = [], []
    for k, (eid, n) in enumerate(zip(eids, ds.lengths)):
        kept = ds.segments[k] if k < len(ds.segments) else [(0, n)]
        decision = "drop" if kept is None else ("keep" if kept == [(0, n)] else ("split" if len(kept) > 1 else "trim"))
        scores.append(
            dict(
                dataset_id=dataset_id,
                episode_id=eid,
                num_steps=n,
                decision=decision,
                reason="" if decision == "keep" else f"test_{decision}",
                blur=100.0 + k,
                brightness=120.0,
                has_language=True,
            )
        )
        for i, (a, b) in enumerate(kept or []):
            segs.append(
                dict(
                    dataset_id=dataset_id,
                    episode_id=eid,
                    segment_index=i,
                    start_step=a,
                    end_step=b,
                    reason="whole" if decision == "keep" else ("split" if decision == "split" else "trimmed"),
                )
            )
    quality_results.commit_result(root, dataset_id, dataset_id, scores, segs, fingerprint="test")
    quality_results.write_done(root, dataset_id, dict(fingerprint="test", episodes=len(eids)))


def default_code_fn(dataset_index: int, ep: int, t: int) -> list[int]:
    return [(t + 3 * ep) % N_CODES, (dataset_index + t // 2) % N_CODES]


def world_labels(
    world: World,
    label_set: str,
    code_fn: Callable = default_code_fn,
    datasets: list[str] | None = None,
    codebook: np.ndarray | None = None,
    tokens_fn: Callable | None = None,
) -> dict[str, list[dict]]:
    """Label rows (schema latent_label) for every kept t of the world with t + K inside its segment."""
    reg = load_registry()
    out: dict[str, list[dict]] = {}
    for ds_id in datasets or list(world.specs):
        ds, K, idx = world.specs[ds_id], world.strides[ds_id], reg.get(ds_id).index
        rows = []
        for k, eid in enumerate(world.ids[ds_id]):
            for si, seg in enumerate(ds.segments[k] or []):
                a, b = seg
                for t in range(a, b - K):
                    codes = list(code_fn(idx, k, t))
                    row = dict(
                        label_set=label_set,
                        dataset_id=ds_id,
                        episode_id=eid,
                        segment_index=si,
                        t=t,
                        t_next=t + K,
                        stride=K,
                        phase=(t - a) % K,
                        codes=codes,
                        checkpoint_hash="ckpt-" + label_set,
                        unit=f"{ds_id}/unit-0",
                    )
                    if codebook is not None:
                        row["code_vectors"] = np.concatenate([codebook[c] for c in codes]).astype(np.float32).tolist()
                    if tokens_fn is not None:
                        row["tokens"] = np.asarray(tokens_fn(idx, k, t), np.float32).tolist()
                    rows.append(row)
        out[ds_id] = rows
    return out


def with_code_columns(table: pa.Table) -> pa.Table:
    """The per-position columns code_0 ... as the label writer fills them (labels of one n only; a part
    whose labels hold different numbers of codes keeps them NULL, and is read from ``codes``)."""
    lens = set(pc.list_value_length(table["codes"]).to_pylist())
    if len(lens) != 1:
        return table
    cols = code_columns(np.asarray(pc.list_flatten(table["codes"]).to_numpy(), np.int16), lens.pop())
    for name, col in cols.items():
        table = table.set_column(table.schema.get_field_index(name), name, col)
    return table


def write_labels(
    root: str, label_set: str, dataset_id: str, rows: list[dict], parts: int = 1, commit: bool = True
) -> list[str]:
    """Rows into ``<root>/labels/<set>/dataset_id=<id>/part-<unit>.parquet`` (split into ``parts`` units),
    each part then its unit's marker; ``commit=False`` writes the parts only (a unit killed before its marker)."""
    layout, uris = StoreLayout(root), []
    for p in range(parts):
        chunk = rows[p::parts]
        unit = WorkUnit(unit_id_for(f"{dataset_id}/{p}"), f"{dataset_id}/{p}", f"test-{label_set}")
        uri = layout.label_part(label_set, dataset_id, unit.id)

        def work(_: WorkUnit, chunk=chunk, uri=uri) -> UnitOutcome:
            schema.write(with_code_columns(schema.table_from_rows(chunk, "latent_label", uri)), uri, "latent_label")
            return UnitOutcome(
                files={labelset.LABELS: [uri]},
                counts=Counts(read=len(chunk), written=len(chunk)),
                details=dict(dataset_id=dataset_id),
            )

        if commit:
            commit_unit(labelset.ledger(root, label_set), work, unit)
        else:
            work(unit)
        uris.append(uri)
    return uris


def write_label_manifest(
    root: str,
    label_set: str,
    codebook: np.ndarray,
    counts: dict[str, int],
    checkpoint: str | None = None,
    n_tokens: int = N_TOK,
    strides: dict[str, int] | None = None,
) -> str:
    """The manifest in pipeline.labeling.manifest's layout (identity + per-dataset counts)."""
    cb = np.asarray(codebook, np.float32)
    doc = dict(
        manifest_version=1,
        label_set=label_set,
        mode="exact",
        checkpoint=dict(
            path=checkpoint or "", hash="ckpt-" + label_set, architecture="IgorModel", version=0, description="test"
        ),
        lam_config=dict(num_learned_tokens=n_tokens, n_codes=int(cb.shape[0]), action_latent_dim=int(cb.shape[1])),
        n_tokens=n_tokens,
        code_dim=int(cb.shape[1]),
        d_t=4,
        codebook=dict(n_codes=int(cb.shape[0]), dim=int(cb.shape[1]), vectors=cb.tolist()),
        schema=dict(id="latent_label", version="1.0"),
        columns=dict(code_vectors=True, tokens=False),
        code_version=dict(villax_pipeline="test", label_format=1),
        created_at="2026-01-01T00:00:00+00:00",
        datasets={
            d: dict(
                stride=(strides or {}).get(d, 1),
                eligible=n,
                labeled=n,
                quarantined=0,
                units=1,
                phases={},
                not_eligible={},
            )
            for d, n in counts.items()
        },
        agreement=None,
    )
    uri = StoreLayout(root).label_manifest(label_set)
    storage.write_text(uri, json.dumps(doc, indent=1, sort_keys=True))
    return uri


def make_codebook(seed: int = 0, k: int = N_CODES, d: int = CODE_DIM) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(k, d)).astype(np.float32)


def label_world(
    world: World,
    label_set: str = "v1",
    code_fn: Callable = default_code_fn,
    codebook: np.ndarray | None = None,
    checkpoint: str | None = None,
    with_vectors: bool = True,
    tokens_fn: Callable | None = None,
    parts: int = 1,
) -> dict[str, list[dict]]:
    cb = make_codebook() if codebook is None else codebook
    rows = world_labels(world, label_set, code_fn, codebook=cb if with_vectors else None, tokens_fn=tokens_fn)
    for ds, r in rows.items():
        write_labels(world.root, label_set, ds, r, parts=parts)
    write_label_manifest(
        world.root,
        label_set,
        cb,
        {d: len(r) for d, r in rows.items()},
        checkpoint,
        n_tokens=len(code_fn(0, 0, 0)),
        strides=world.strides,
    )
    return rows


def build_mixture(
    root: str, name: str, entries: list[dict], *, val: float = 0.0, seed: int = 0, clip_frames: int = 3
) -> str:
    """A real mixture build (no Ray) over the world: manifest.json, stats.json and shards."""
    doc = dict(
        name=name,
        seed=seed,
        clip_frames=clip_frames,
        image=dict(size=[16, 16], encoding="jpeg", quality=90),
        split=dict(train=1.0 - val, val=val),
        datasets=entries,
    )
    reg = load_registry()
    spec = parse_spec(yaml.safe_dump(doc), f"{name}.yaml", reg)
    _build(spec, reg, str(root), quiet=True, log=lambda m: None)
    return StoreLayout(str(root)).mixture_dir(name)


DOC_MIXTURE = [
    dict(dataset_id="bridge", weight=2),
    dict(dataset_id="jaco_play", weight=1),
    dict(dataset_id="demo_ego", weight=1),
]


def make_doc_world(root: str) -> World:
    """The root docs/query.md's examples run against: the world, label sets lam-v3 and lam-v2 (made with the
    tiny checkpoint under the root, which their manifests name) and the mixture ``pretrain``."""
    w = make_world(root)
    ck, cb = make_checkpoint(root)
    label_world(w, "lam-v3", codebook=cb, checkpoint=ck)
    label_world(w, "lam-v2", code_fn=lambda i, e, t: [(t + 3 * e) % 16, (i + t) % 16], codebook=cb, checkpoint=ck)
    build_mixture(root, "pretrain", DOC_MIXTURE)
    return w


def make_checkpoint(root: str, seed: int = 0) -> tuple[str, np.ndarray]:
    """A tiny LAM saved under <root>/lam/tiny/final (uploaded when the root is a URI); returns (path, its
    codebook [16, 16])."""
    torch.manual_seed(seed)
    model = LatentActionModel(LamConfig.preset("tiny", use_proprio_fdm=False)).eval()
    path = storage.join(StoreLayout(str(root)).lam_run("tiny"), "final")
    if storage.is_remote(path):
        with tempfile.TemporaryDirectory(prefix="villax-ckpt-") as d:
            model.save_pretrained(d)
            storage.copy_tree(d, path)
    else:
        model.save_pretrained(path)
    return path, model.vq.embedding.weight.detach().numpy().astype(np.float32).copy()
