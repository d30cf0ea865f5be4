"""Source readers, one module per source format; :func:`reader_for` picks one from the registry."""

from __future__ import annotations

import importlib
import inspect
import sys

from pipeline.errors import ConfigError
from pipeline.registry import DatasetSpec

# source_format -> module holding the reader class (the class whose ``format`` attribute matches). Loaded on
# first use, by name: the readers import tensorflow-datasets, h5py and mcap, 0.31 s together (measured), which
# every process that imports the stage registry (`villax --help` included) would pay for formats it never reads.
READER_MODULES = {
    "rlds": "pipeline.ingest.rlds",
    "agibot": "pipeline.ingest.agibot",
    "mcap": "pipeline.ingest.mcap_logs",
    "lerobot": "pipeline.ingest.lerobot",
    "ego4d": "pipeline.ingest.egocentric",
    "epic_kitchens": "pipeline.ingest.egocentric",
    "ssv2": "pipeline.ingest.egocentric",
    "video_manifest": "pipeline.ingest.egocentric",
}


def reader_class(fmt: str) -> type:
    if fmt not in READER_MODULES:
        raise ConfigError(
            "registry", "source_format", f"no reader for format '{fmt}' (known: {', '.join(sorted(READER_MODULES))})"
        )
    module = importlib.import_module(READER_MODULES[fmt])
    for _, obj in inspect.getmembers(module, inspect.isclass):
        if getattr(obj, "format", None) == fmt and hasattr(obj, "read_unit") and obj.__module__ == module.__name__:
            return obj
    raise ConfigError(READER_MODULES[fmt], "format", f"module defines no reader with format = '{fmt}'")


def reader_for(spec: DatasetSpec, fmt: str | None = None):
    """Build the reader for a dataset (its registry format unless ``fmt`` overrides it)."""
    return reader_class(fmt or spec.source_format)(spec)


def clear_caches() -> None:
    """Forget what the loaded readers cache per process and file version (parsed metadata, manifests,
    probes), so that a benchmark pass starts as cold as a fresh worker."""
    for name in set(READER_MODULES.values()):
        module = sys.modules.get(name)
        for obj in vars(module).values() if module is not None else ():
            if callable(getattr(obj, "cache_clear", None)) and hasattr(obj, "cache_info"):
                obj.cache_clear()
