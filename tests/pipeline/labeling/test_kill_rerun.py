"""Exactly once: SIGKILL a real ``villax label`` process at several points, rerun, compare with an uninterrupted run.

The job runs as ``python -m pipeline.cli label ...`` (the installed ``villax`` entry point's module) joined
to the session's Ray cluster with ``--address``. Kill points: (1) as soon as the manifest exists (before
any unit), (2) between a unit's Parquet part and its marker, after >= 2 committed units (a commit delay is
injected through ``VILLAX_LABEL_COMMIT_DELAY_S`` so that window is wide enough to hit), (3) after half of
the units. A final run completes the set. Every kill must interrupt an unfinished job, and what readers
see after a kill (files from the unit markers) is only committed units: the part written before the
killed marker is not visible. Each process start costs ~10 s on 2 shared cores (imports, model load,
Ray Data actor start), hence three kills, not more.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pytest
import ray
import torch

from pipeline import schema, storage
from pipeline.engine import RunContext
from pipeline.labeling import label_files, quarantine_files
from pipeline.labeling.writer import COMMIT_DELAY_ENV
from pipeline.layout import StoreLayout
from pipeline.stages.label import LabelConfig, LabelStage
from tests.pipeline.labeling.factory import build_store, tiny_checkpoint

REPO = Path(__file__).resolve().parents[3]


def _rows(root: str, label_set: str) -> list[tuple]:
    """The rows readers see: files from the unit markers."""
    files = label_files(root, label_set)
    if not files:
        return []
    t = pa.concat_tables([schema.read(f, "latent_label") for f in files])
    cols = ("dataset_id", "episode_id", "segment_index", "phase", "t", "t_next", "codes")
    return sorted(zip(*(t[c].to_pylist() for c in cols)), key=lambda r: r[:5])


def _counts(root: str, label_set: str) -> tuple[int, int]:
    """(part files on disk, markers on disk): what a kill leaves behind, readers or not."""
    layout = StoreLayout(root)
    parts = sum(
        len(storage.list_files(layout.label_dataset_dir(label_set, ds), ".parquet"))
        for ds in ("lab_robot", "lab_human")
    )
    return parts, len(storage.list_files(layout.label_units(label_set), ".json"))


@pytest.mark.slow
def test_sigkill_at_several_points_then_rerun_equals_uninterrupted(tmp_path, ray_cluster):
    info = build_store(tmp_path, n_robot=4)
    ck = tiny_checkpoint(tmp_path / "ckpt", seed=5)
    root = info["root"]
    common = dict(root=root, checkpoint=ck, phases="all", episodes_per_unit=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        ref = LabelStage().run(
            LabelConfig(label_set="ref", **common),
            RunContext(workdir=str(tmp_path), registry_files=(info["registry"],), quiet=True),
        )
    finally:
        torch.set_num_threads(threads)
    n_units = ref.details["units"]
    assert n_units >= 16

    address = ray.get_runtime_context().gcs_address
    cmd = [
        sys.executable,
        "-m",
        "pipeline.cli",
        "label",
        "--checkpoint",
        ck,
        "--root",
        root,
        "--label-set",
        "run",
        "--phases",
        "all",
        "--episodes-per-unit",
        "1",
        "--registry",
        info["registry"],
        "--address",
        address,
        "--quiet",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), COMMIT_DELAY_ENV: "0.2", "VILLAX_LABEL_THREADS": "1"}

    def until(cond, what, timeout=90.0):
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t0 = time.monotonic()
        try:
            while not cond():
                if proc.poll() is not None:
                    raise AssertionError(
                        f"{what}: the job ended (rc {proc.returncode}) before the kill point: "
                        f"{proc.stderr.read().decode()[-2000:]}"
                    )
                if time.monotonic() - t0 > timeout:
                    raise AssertionError(f"{what}: kill point not reached in {timeout}s")
                time.sleep(0.02)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        return _counts(root, "run")

    manifest = StoreLayout(root).label_manifest("run")
    kills = [until(lambda: storage.exists(manifest), "manifest written")]
    kills.append(until(lambda: (lambda p, m: m >= 2 and p > m)(*_counts(root, "run")), "part written, marker not yet"))
    visible = label_files(root, "run")  # the part without its marker is not among them
    assert len(visible) == kills[1][1] < kills[1][0]
    assert {r[:5] for r in _rows(root, "run")} <= {r[:5] for r in _rows(root, "ref")}
    kills.append(until(lambda: _counts(root, "run")[1] >= n_units // 2, "half the units"))
    assert kills[0] == (0, 0)  # the first kill came before any unit
    assert all(m < n_units for _, m in kills), kills  # every kill interrupted an unfinished job
    assert kills[1][0] > kills[1][1] >= 2  # one landed between a part and its marker

    env[COMMIT_DELAY_ENV] = "0"
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "units run" in done.stderr

    got, want = _rows(root, "run"), _rows(root, "ref")
    assert len(got) == len(want) == ref.count_out
    assert len({r[:5] for r in got}) == len(got)  # no duplicate (dataset, episode, segment, phase, t)
    assert [r[:6] for r in got] == [r[:6] for r in want]  # no missing row, none extra
    assert got == want  # and the same codes
    assert _counts(root, "run") == (n_units, n_units)
    q = lambda s: sorted(Path(f).name for f in quarantine_files(root, s))  # noqa: E731
    assert q("run") == q("ref") and len(q("run")) == 3  # 'broken' in each of its 3 phase units
    on_disk = storage.list_files(storage.parent(quarantine_files(root, "run")[0]), ".parquet")
    assert sorted(Path(f).name for f in on_disk) == q("run")  # and no leftover of a killed attempt
