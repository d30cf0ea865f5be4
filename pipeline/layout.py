"""The store layout: the only code that builds paths under a root (and under a workdir's run state).

    layout = StoreLayout("s3://bucket/store")
    layout.part("episodes", "steps", dataset="bridge", unit=uid)   # .../episodes/bridge/steps/part-<uid>.parquet
    layout.units("labels", label_set="v1")                          # .../labels/v1/_units  (completion markers)

Every path is one of :data:`TEMPLATES`; ``docs/store.md`` draws the same tree and a test keeps the two
equal. A template's ``<name>`` fields are filled from keyword arguments; a value that could climb out of
its folder (``..``, ``/``, empty) is refused, so no dataset id or label-set name escapes the root.
Tables (``episodes``, ``steps``, ...) are folders of part files, one per work unit, visible to readers
only through the unit's marker under the scope's ``_units/`` folder (:mod:`pipeline.engine.commit`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from pipeline import storage

# name -> (template relative to the root, what it holds). Order = the order docs/store.md draws them.
TEMPLATES: dict[str, tuple[str, str]] = {
    "episodes.table": (
        "episodes/<dataset>/<table>/part-<unit>.parquet",
        "tables episodes | steps | quarantine (schemas episode, step, quarantine), a part per unit",
    ),
    "episodes.video": ("episodes/<dataset>/videos/<camera>/<episode>.mp4", "image streams encoded once (H.264)"),
    "episodes.media": (
        "episodes/<dataset>/media/<source_path>",
        "byte copies of local source videos referenced in place, when the root is remote",
    ),
    "episodes.units": ("episodes/<dataset>/_units/<unit>.json", "ingest unit markers: files, counts, reasons"),
    "episodes.lease": ("episodes/<dataset>/_lease.json", "the lease of the run writing this dataset (one writer)"),
    "quality.table": (
        "quality/<dataset>/<table>/part-<unit>.parquet",
        "tables scores | segments (schemas quality, segment), one part per quality unit",
    ),
    "quality.units": ("quality/<dataset>/_units/<unit>.json", "decide-pass unit markers"),
    "quality.measure": ("quality/<dataset>/_work/measure/part-<unit>.parquet", "measure-pass per-frame metrics"),
    "quality.measure_units": ("quality/<dataset>/_work/_units/<unit>.json", "measure-pass unit markers"),
    "quality.done": ("quality/<dataset>/_done.json", "the dataset's quality record, written last"),
    "quality.lease": ("quality/<dataset>/_lease.json", "the lease of the run scoring this dataset"),
    "mixtures.manifest": ("mixtures/<mixture>/manifest.json", "schema mixture_manifest, written last"),
    "mixtures.stats": ("mixtures/<mixture>/stats.json", "per-dataset normalisation statistics"),
    "mixtures.shard": ("mixtures/<mixture>/shards/<shard>.tar", "WebDataset shards <split>-NNNNNN"),
    "mixtures.shard_index": (
        "mixtures/<mixture>/shards/<shard>.index.json",
        "each shard's member offsets, written with it (random access without a scan)",
    ),
    "mixtures.units": ("mixtures/<mixture>/_units/<shard>.json", "shard markers: fingerprint, files, sha256, counts"),
    "mixtures.dataset_units": (
        "mixtures/<mixture>/_datasets/<dataset>.json",
        "per-dataset preparation markers: clip index file, statistics, clip report",
    ),
    "mixtures.clip_index": (
        "mixtures/<mixture>/clip_index/<dataset>-<fingerprint>.parquet",
        "per-dataset clip index (a cache: safe to delete)",
    ),
    "mixtures.lease": ("mixtures/<mixture>/_lease.json", "the lease of the run building this mixture"),
    "lam.run": ("lam/<run>/", "LAM training runs: step-NNNNNN/ and final/ checkpoints, metrics.jsonl, tb/"),
    "lam.lease": ("lam/<run>/_lease.json", "the lease of the run training into this folder"),
    "labels.manifest": ("labels/<label_set>/manifest.json", "checkpoint hash, config, codebook, counts"),
    "labels.part": ("labels/<label_set>/dataset_id=<dataset>/part-<unit>.parquet", "schema latent_label"),
    "labels.quarantine": ("labels/<label_set>/_quarantine/part-<unit>.parquet", "schema quarantine (stage label)"),
    "labels.units": ("labels/<label_set>/_units/<unit>.json", "label unit markers"),
    "labels.lease": ("labels/<label_set>/_lease.json", "the lease of the run writing this label set"),
    "cache.query": (
        "_cache/query/<label_set>/<dataset>/<part>.npz",
        "code counts kept by villax query (safe to delete)",
    ),
    "root.lease": ("_lease.json", "the lease of the DAG run writing this root: holder host, pid, start, command"),
}

# Under a workdir (the DAG runner's state, on the driver's disk or a URI).
RUN_TEMPLATES: dict[str, tuple[str, str]] = {
    "runs.node": (".villax/dags/<dag>/_units/<node>.json", "node markers: fingerprint + stage result"),
    "runs.record": (".villax/runs/<run_id>.parquet", "run records (schema run_record)"),
    "runs.latest": (".villax/runs/LATEST", "the newest run id"),
    "runs.lease": (".villax/_lease.json", "the lease of the DAG run using this workdir"),
}

EPISODE_TABLES = ("episodes", "steps", "quarantine")
QUALITY_TABLES = ("scores", "segments")
_FIELD = re.compile(r"<([a-z_]+)>")
_SAFE = re.compile(r"^[A-Za-z0-9_.=+@-]+$")


def _fill(template: str, values: dict[str, str]) -> str:
    def one(m: re.Match) -> str:
        name = m.group(1)
        if name not in values:
            raise KeyError(f"layout template '{template}' needs '{name}'")
        v = str(values[name])
        if name == "source_path":  # a relative path inside a dataset root: each component checked
            parts = v.split("/")
        else:
            parts = [v]
        for p in parts:
            ok = _SAFE.match(p) if name != "source_path" else "\x00" not in p
            if not p or p in (".", "..") or not ok:
                raise ValueError(f"layout: {name}={v!r} is not a safe path component")
        return v

    return _FIELD.sub(one, template)


def _inside(templates: dict[str, tuple[str, str]], name: str, scope: str, base: str, **values: str) -> str:
    """Template ``name`` relative to its scope folder (the template's first ``scope`` components), under ``base``."""
    parts = templates[name][0].rstrip("/").split("/")
    depth = len(scope.split("/"))
    assert "/".join(parts[:depth]) == scope, (name, scope)
    return storage.join(base, _fill("/".join(parts[depth:]), values))


def _units_pattern(template: str) -> re.Pattern:
    folder = template.rsplit("/", 1)[0]
    return re.compile("(?:^|/)" + _FIELD.sub("[^/]+", re.escape(folder).replace(r"\<", "<").replace(r"\>", ">")) + "$")


# Marker folders by kind ("episodes", "quality.measure", ...): what a failpoint name and a log line call a scope.
_UNITS_KINDS = [
    ("runs" if name == "runs.node" else name.removesuffix("units").rstrip("._"), _units_pattern(t))
    for name, (t, _) in {**TEMPLATES, **RUN_TEMPLATES}.items()
    if name.endswith("units") or name == "runs.node"
]


def scope_kind(units_dir: str) -> str:
    """The kind of marker folder ``units_dir`` is (``episodes``, ``quality.measure``, ``labels``, ``runs`` ...),
    from the templates; ``units`` for a folder no template names (tests' own scopes)."""
    path = units_dir.rstrip("/")
    for kind, pattern in _UNITS_KINDS:
        if pattern.search(path):
            return kind
    return "units"


@dataclass(frozen=True)
class StoreLayout:
    """Paths under one store root (a local path or a URI)."""

    root: str

    def path(self, name: str, **values: str) -> str:
        rel = _fill(TEMPLATES[name][0], values)
        return storage.join(self.root, rel)

    def folder(self, name: str, **values: str) -> str:
        """The folder that holds template ``name``'s files (the template up to its last component)."""
        template = TEMPLATES[name][0].rstrip("/")
        head = template.rsplit("/", 1)[0] if "/" in template else ""
        return storage.join(self.root, _fill(head, values))

    # ---- episode store
    def dataset_dir(self, dataset: str) -> str:
        return storage.join(self.root, "episodes", _fill("<dataset>", dict(dataset=dataset)))

    def datasets_dir(self) -> str:
        return storage.join(self.root, "episodes")

    def episode_part(self, table: str, dataset: str, unit: str) -> str:
        assert table in EPISODE_TABLES, table
        return self.path("episodes.table", dataset=dataset, table=table, unit=unit)

    def video(self, dataset: str, camera: str, episode: str) -> str:
        return self.path("episodes.video", dataset=dataset, camera=camera, episode=episode)

    def media(self, dataset: str, source_path: str) -> str:
        return self.path("episodes.media", dataset=dataset, source_path=source_path)

    def ingest_units(self, dataset: str) -> str:
        return self.folder("episodes.units", dataset=dataset)

    def dataset_lease(self, dataset: str) -> str:
        return self.path("episodes.lease", dataset=dataset)

    # ---- quality
    def quality_dir(self, dataset: str) -> str:
        return self.folder("quality.done", dataset=dataset)

    def quality_root(self) -> str:
        return storage.join(self.root, "quality")

    def quality_part(self, table: str, dataset: str, unit: str) -> str:
        assert table in QUALITY_TABLES, table
        return self.path("quality.table", dataset=dataset, table=table, unit=unit)

    def quality_table_dir(self, table: str, dataset: str) -> str:
        return self.folder("quality.table", dataset=dataset, table=table)

    def quality_units(self, dataset: str) -> str:
        return self.folder("quality.units", dataset=dataset)

    def measure_part(self, dataset: str, unit: str) -> str:
        return self.path("quality.measure", dataset=dataset, unit=unit)

    def measure_units(self, dataset: str) -> str:
        return self.folder("quality.measure_units", dataset=dataset)

    def quality_done(self, dataset: str) -> str:
        return self.path("quality.done", dataset=dataset)

    def quality_lease(self, dataset: str) -> str:
        return self.path("quality.lease", dataset=dataset)

    # ---- mixtures
    def mixtures_root(self) -> str:
        return storage.join(self.root, "mixtures")

    def mixture_dir(self, mixture: str) -> str:
        return self.folder("mixtures.manifest", mixture=mixture)

    # ---- LAM runs
    def lam_run(self, run: str) -> str:
        return self.path("lam.run", run=run).rstrip("/")

    # ---- labels
    def labels_root(self) -> str:
        return storage.join(self.root, "labels")

    def label_set_dir(self, label_set: str) -> str:
        return self.folder("labels.manifest", label_set=label_set)

    def label_manifest(self, label_set: str) -> str:
        return self.path("labels.manifest", label_set=label_set)

    def label_part(self, label_set: str, dataset: str, unit: str) -> str:
        return self.path("labels.part", label_set=label_set, dataset=dataset, unit=unit)

    def label_dataset_dir(self, label_set: str, dataset: str) -> str:
        return self.folder("labels.part", label_set=label_set, dataset=dataset)

    def label_quarantine(self, label_set: str, unit: str) -> str:
        return self.path("labels.quarantine", label_set=label_set, unit=unit)

    def label_units(self, label_set: str) -> str:
        return self.folder("labels.units", label_set=label_set)

    def label_lease(self, label_set: str) -> str:
        return self.path("labels.lease", label_set=label_set)

    # ---- the DAG run's lease on the whole root
    def lease(self) -> str:
        return self.path("root.lease")

    # ---- caches
    def query_cache(self, label_set: str, dataset: str, part: str) -> str:
        return self.path("cache.query", label_set=label_set, dataset=dataset, part=part)


@dataclass(frozen=True)
class MixtureLayout:
    """Paths inside one mixture folder (``<root>/mixtures/<name>``, or any ``--out`` folder)."""

    dir: str

    def _p(self, name: str, **values: str) -> str:
        return _inside(TEMPLATES, name, "mixtures/<mixture>", self.dir, **values)

    @property
    def manifest(self) -> str:
        return self._p("mixtures.manifest")

    @property
    def stats(self) -> str:
        return self._p("mixtures.stats")

    @property
    def units(self) -> str:
        return storage.parent(self._p("mixtures.units", shard="x"))

    def shard(self, shard: str) -> str:
        return self._p("mixtures.shard", shard=shard)

    @property
    def shards_dir(self) -> str:
        return storage.parent(self.shard("x"))

    def shard_index(self, shard: str) -> str:
        return self._p("mixtures.shard_index", shard=shard)

    @property
    def dataset_units(self) -> str:
        return storage.parent(self._p("mixtures.dataset_units", dataset="x"))

    @property
    def lease(self) -> str:
        return self._p("mixtures.lease")

    def rel(self, uri: str) -> str:
        """A path inside the mixture folder, relative to it (what the manifest records)."""
        prefix = self.dir.rstrip("/") + "/"
        if not uri.startswith(prefix):
            raise ValueError(f"{uri} is not inside the mixture folder {self.dir}")
        return uri[len(prefix) :]

    def resolve(self, rel: str) -> str:
        """A path a manifest names, relative to the mixture folder (absolute paths and URIs as they are)."""
        if storage.is_remote(rel) or rel.startswith("/"):
            return rel
        return storage.join(self.dir, rel)

    def clip_index(self, dataset: str, fingerprint: str) -> str:
        return self._p("mixtures.clip_index", dataset=dataset, fingerprint=fingerprint)

    @property
    def clip_index_dir(self) -> str:
        return storage.parent(self.clip_index("x", "y"))


@dataclass(frozen=True)
class RunLayout:
    """The DAG runner's state under a workdir."""

    workdir: str

    def node_units(self, dag: str) -> str:
        return storage.parent(
            _inside(RUN_TEMPLATES, "runs.node", ".villax", storage.join(self.workdir, ".villax"), dag=dag, node="x")
        )

    def run_record(self, run_id: str) -> str:
        return _inside(RUN_TEMPLATES, "runs.record", ".villax", storage.join(self.workdir, ".villax"), run_id=run_id)

    def latest(self) -> str:
        return _inside(RUN_TEMPLATES, "runs.latest", ".villax", storage.join(self.workdir, ".villax"))

    def lease(self) -> str:
        return _inside(RUN_TEMPLATES, "runs.lease", ".villax", storage.join(self.workdir, ".villax"))


# Every lease is this file in the folder it guards (a root, a workdir's .villax, a stage's output folder).
LEASE_FILE = TEMPLATES["root.lease"][0]


def lease_at(folder: str) -> str:
    """The lease object of ``folder`` (any scope folder, also an ``--out`` folder outside a root)."""
    return storage.join(folder, LEASE_FILE)


def lam_lease(run_dir: str) -> str:
    """The lease of a LAM run folder (``lam/<run>`` under a root, or any ``--out`` folder)."""
    return _inside(TEMPLATES, "lam.lease", "lam/<run>", run_dir)


def unit_id_of(path: str) -> str:
    """'.../part-<id>.parquet' or '.../<id>.json' -> '<id>'."""
    base = storage.basename(path).split(".", 1)[0]
    return base[5:] if base.startswith("part-") else base


def shard_index_of(shard_uri: str) -> str:
    """The member index written beside a shard (templates ``mixtures.shard`` and ``mixtures.shard_index``
    share their folder), for a shard anywhere: a mixture's, or a list of tars given by hand."""
    shard_tail = TEMPLATES["mixtures.shard"][0].rsplit("/", 1)[1]  # <shard>.tar
    index_tail = TEMPLATES["mixtures.shard_index"][0].rsplit("/", 1)[1]  # <shard>.index.json
    suffix = shard_tail.replace("<shard>", "")
    name = storage.basename(shard_uri)
    if not name.endswith(suffix):
        raise ValueError(f"{shard_uri}: a shard's name ends in '{suffix}'")
    return storage.join(storage.parent(shard_uri), index_tail.replace("<shard>", name[: -len(suffix)]))


def render() -> str:
    """The layout as docs/store.md draws it (``python -m pipeline.layout`` prints it; a test compares)."""

    def block(title: str, templates: dict[str, tuple[str, str]]) -> list[str]:
        width = max(len(t) for t, _ in templates.values()) + 2
        return [title, *(f"  {t:<{width}}{d}" for t, d in templates.values())]

    return "\n".join(block("<root>/", TEMPLATES) + [""] + block("<workdir>/", RUN_TEMPLATES))


if __name__ == "__main__":
    print(render())
