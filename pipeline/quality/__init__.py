"""Quality filtering and segmentation: scores for every episode, keep/trim/split/drop with a reason, kept segments.

Readers for later stages::

    from pipeline.quality import kept_segments, quality_table
    segs = kept_segments(root, "bridge")      # schema segment, sorted by episode_id, segment_index
    q = quality_table(root, "bridge")         # schema quality, one row per episode, sorted by episode_id

Both raise :class:`VillaxError` when the quality stage has not completed for the dataset (no
``_done.json``), so a half-written or stale result is never read as if it were complete; files are
taken from the decide pass's unit markers (:mod:`pipeline.quality.results`).

The modules, in the order the stage uses them: :mod:`~pipeline.quality.config` (settings),
:mod:`~pipeline.quality.plan` (units, fingerprints), :mod:`~pipeline.quality.scan` (pass 1: measure),
:mod:`~pipeline.quality.metrics`, :mod:`~pipeline.quality.context` (dataset-wide context,
:mod:`~pipeline.quality.dedup`), :mod:`~pipeline.quality.finalize` (pass 2: decide),
:mod:`~pipeline.quality.facts`, :mod:`~pipeline.quality.rules`, :mod:`~pipeline.quality.decide`,
:mod:`~pipeline.quality.results` (outputs), :mod:`~pipeline.quality.job` (one dataset, both passes),
:mod:`~pipeline.quality.report` (the HTML report).
"""

from __future__ import annotations

from pipeline.quality.results import datasets, done_record, kept_segments, quality_table

__all__ = ["kept_segments", "quality_table", "done_record", "datasets"]
