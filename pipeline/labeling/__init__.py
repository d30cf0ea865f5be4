"""Batch latent-action labelling: kept segments -> decode at stride K -> IDM actor pool -> versioned Parquet.

    villax label --checkpoint DIR|URI --root ROOT --label-set NAME [--datasets a,b] [--mode exact|fast] \
        [--phases 0,1|all]

    from pipeline.labeling import open_manifest, expand_codes, label_files
    man = open_manifest(root, "quickstart")          # checkpoint hash, LamConfig, codebook, counts
    vecs = expand_codes(man, codes)                  # codes [..., n] -> [..., n*d] without the model
    files = label_files(root, "quickstart")          # the committed label parts (from the unit markers)

Modules, in the order the job uses them: ``checkpoint`` (load a folder or URI; what actors load),
``manifest`` (label-set identity and counts), ``plan`` (units, frame sequences, eligibility, the agreement
sample), ``decode`` (CPU decode tasks, window plans), ``infer`` (``IdmActor`` / ``IdmLabeler``), ``writer``
(a unit's parts through the engine's marker-last commit), ``labelset`` (the set's ledger, its readers,
pruning), ``job`` (the Ray Data pipeline). This package is light to import: torch, Ray and the model load
with ``job``. Stage: ``pipeline.stages.label``; command: ``pipeline.cli.label``.
"""

from pipeline.labeling.labelset import label_files, quarantine_files
from pipeline.labeling.manifest import expand_codes
from pipeline.labeling.manifest import read as open_manifest

__all__ = ["expand_codes", "label_files", "open_manifest", "quarantine_files"]
