"""pipeline.engine.training.train_run: the LAM and ACT jobs' shared run, on the real ACT trainer and Ray Train.

A run and its rerun (resume, nothing trained twice) are checked through the jobs that use it:
tests/pipeline/stages/test_act_train_stage.py and tests/pipeline/lam/test_lam_train.py."""

from __future__ import annotations

import errno

import pytest

from pipeline import storage
from pipeline.engine.training import train_run
from tests.villax_models.act.factories import make_samples, tiny_config
from villax_models.act import train as act_train
from villax_models.act.batches import ActTrainData
from villax_models.act.train_config import ActTrainConfig


def _settings(**kw) -> ActTrainConfig:
    base = dict(overrides=tiny_config(depth=1).model_dump(), steps=4, batch_size=4, checkpoint_every=2, threads=1)
    return ActTrainConfig(**{**base, **kw})


def _data() -> ActTrainData:
    return ActTrainData(make_samples(), stats={"robot": {"action": {"mean": [0.0, 0.0]}}}, names=("memory",))


def disk_full() -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def bad_content() -> None:
    raise ValueError("a content fault, not storage")


@pytest.mark.slow
def test_a_storage_failure_is_one_storage_error_and_a_content_fault_is_itself(ray_cluster, tmp_path):
    out = str(tmp_path / "full")
    with pytest.raises(storage.StorageError, match=r"full.*training.*No space left"):
        train_run(act_train, _settings(max_failures=0), _data(), out, label="x", unit="samples", guard=disk_full)
    with pytest.raises(Exception) as info:
        train_run(
            act_train, _settings(max_failures=0), _data(), str(tmp_path / "bad"), label="x", unit="s", guard=bad_content
        )
    assert not isinstance(info.value, storage.StorageError) and "a content fault" in str(info.value)
