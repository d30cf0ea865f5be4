"""A label set on disk: its unit ledger, the files readers take, and pruning what the plan no longer has.

    <root>/labels/<set>/manifest.json                          checkpoint hash, config, codebook, counts
    <root>/labels/<set>/dataset_id=<id>/part-<unit>.parquet    schema latent_label, one part per unit
    <root>/labels/<set>/_quarantine/part-<unit>.parquet        schema quarantine (stage "label"), if any
    <root>/labels/<set>/_units/<unit>.json                     the unit's marker, written last

(paths: the ``labels.*`` templates of :mod:`pipeline.layout`). A unit's marker (:mod:`pipeline.engine.ledger`)
lists its label part (table ``labels``) and its quarantine part (table ``quarantine``, only when it had
bad episodes), with counts ``read`` = frames eligible, ``written`` = labelled, ``quarantined``, and
details: dataset, group, phase, stride, checkpoint hash, mode, sequences, episodes, quarantined
episodes, reasons, fast-mode agreement. Readers take files from the markers (:func:`label_files`),
never from a listing: a part that a killed job wrote before its marker is invisible, and the rerun
overwrites it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pipeline import storage
from pipeline.engine import UnitLedger
from pipeline.layout import StoreLayout, unit_id_of

LABELS, QUARANTINE = "labels", "quarantine"  # the tables a unit's marker lists


def ledger(root: str, label_set: str) -> UnitLedger:
    layout = StoreLayout(root)
    return UnitLedger(layout.label_units(label_set), base=layout.label_set_dir(label_set))


def dataset_of(marker: dict[str, Any]) -> str | None:
    return (marker.get("details") or {}).get("dataset_id")


def phase_of(marker: dict[str, Any]) -> int | None:
    return (marker.get("details") or {}).get("phase")


def _select(markers: dict[str, dict[str, Any]], datasets: Iterable[str] | None) -> dict[str, dict[str, Any]]:
    if datasets is None:
        return markers
    want = set(datasets)
    return {u: m for u, m in markers.items() if dataset_of(m) in want}


def label_files(root: str, label_set: str, datasets: Iterable[str] | None = None) -> list[str]:
    """URIs of the committed label parts of the set (of ``datasets`` only, if given), in unit-id order."""
    led = ledger(root, label_set)
    return led.files(LABELS, _select(led.markers(), datasets))


def quarantine_files(root: str, label_set: str, datasets: Iterable[str] | None = None) -> list[str]:
    """URIs of the committed quarantine parts of the set (schema quarantine, stage ``label``)."""
    led = ledger(root, label_set)
    return led.files(QUARANTINE, _select(led.markers(), datasets))


def prune(
    root: str, label_set: str, planned: dict[str, tuple[set[str], set[int]]], markers: dict[str, dict[str, Any]]
) -> dict[str, int]:
    """Remove units the plan no longer has, for the datasets and phases being run; returns removals per dataset.

    ``planned``: dataset -> (unit ids of its plan, phases being run). A committed unit of such a dataset
    and phase that is not planned is deleted, marker first, then its files. Units of other datasets, or of
    phases labelled by an earlier run with other ``phases``, stay. Part files with no marker that no
    planned unit owns (left by a killed run whose plan has changed since) are deleted too."""
    led = ledger(root, label_set)
    layout = StoreLayout(root)
    keep = set(markers)
    removed: dict[str, int] = {ds: 0 for ds in planned}
    for uid, m in markers.items():
        ds = dataset_of(m)
        if ds in planned and uid not in planned[ds][0] and phase_of(m) in planned[ds][1]:
            keep.discard(uid)
            removed[ds] += 1
    led.prune(keep, markers)
    all_planned = set().union(*(ids for ids, _ in planned.values())) if planned else set()
    for ds in planned:
        for part in storage.list_files(layout.label_dataset_dir(label_set, ds), ".parquet"):
            uid = unit_id_of(part)
            if uid in markers or uid in all_planned:
                continue
            storage.delete(part)
            storage.delete(layout.label_quarantine(label_set, uid))
            storage.delete(led.marker_uri(uid))  # a marker of an older format, if any
            removed[ds] += 1
    return removed
