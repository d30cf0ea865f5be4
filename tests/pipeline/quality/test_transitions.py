"""A clip too short for one latent-action transition at its dataset's stride is dropped by quality, with a
reason, on real files: an egocentric manifest over a real MP4, ingested and scored in this process."""

from __future__ import annotations

import csv

import numpy as np

from pipeline.engine import RunContext
from pipeline.engine.executors import InProcess
from pipeline.fixtures.video import write_timed_video
from pipeline.ingest.job import run_ingest
from pipeline.quality import results
from pipeline.quality.config import load_config
from pipeline.quality.job import run_dataset
from pipeline.registry import DatasetSpec
from pipeline.store import EpisodeStore

# nominal 30 Hz: stride K = 10, so a transition (frame t -> t + 10) needs 11 frames
SPEC = DatasetSpec(
    dataset_id="t_short_clips",
    index=9811,
    kind="human",
    source_format="video_manifest",
    control_hz=30,
    embodiment="human",
    cameras=["ego"],
)


class _Here(RunContext):
    def tasks(self, num_cpus=1.0, *, local_source=None, max_in_flight=None, in_process=False):
        return super().tasks(num_cpus, local_source=local_source, max_in_flight=max_in_flight, in_process=True)


def _decisions(root: str, config: str | None = None) -> dict[str, tuple[str, str]]:
    """source key -> (decision, reason) of a quality run over the ingested store."""
    run_dataset(root, SPEC, load_config(config), lambda _: InProcess(), episodes_per_unit=8, quiet=True)
    keys = {e["episode_id"]: e["source_key"] for e in EpisodeStore(root).episodes(SPEC.dataset_id).to_pylist()}
    return {
        keys[r["episode_id"]]: (r["decision"], r["reason"])
        for r in results.quality_table(root, SPEC.dataset_id).to_pylist()
    }


def test_clip_shorter_than_one_transition_is_dropped(tmp_path):
    src = tmp_path / "src"
    # 6 fps, 5 s: the first clip holds 9 frames (1.5 s: long enough for min_duration_s, short of K + 1)
    write_timed_video(str(src / "videos/pan.mp4"), np.arange(30) / 6, declared_fps=6, size=(120, 160), seed=2)
    with open(src / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "id", "start", "end", "caption"])
        w.writerow(["videos/pan.mp4", "short", 0.0, 1.5, "the person pans across the table"])
        w.writerow(["videos/pan.mp4", "long", 1.5, 5.0, "the person pans across the table"])
    root = str(tmp_path / "store")
    r = run_ingest(SPEC, str(src), root, _Here(workdir=root, quiet=True))
    assert (r.count_out, r.count_quarantined) == (2, 0)  # nothing implausible: a fact for quality to judge
    steps = {e["source_key"]: e["num_steps"] for e in EpisodeStore(root).episodes(SPEC.dataset_id).to_pylist()}
    assert steps == {"videos/pan.mp4#short": 9, "videos/pan.mp4#long": 21} and SPEC.frame_stride == 10

    got = _decisions(root)
    assert got["videos/pan.mp4#short"] == ("drop", "too_few_transitions")
    assert got["videos/pan.mp4#long"] == ("keep", "")

    off = tmp_path / "off.yaml"  # the setting is the only thing dropping it: 9 frames pass every other rule
    off.write_text("version: 1\ndatasets:\n  t_short_clips:\n    thresholds: {min_transitions: null}\n")
    assert _decisions(root, str(off))["videos/pan.mp4#short"] == ("keep", "")
