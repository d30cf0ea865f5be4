"""Where the training loop runs: in this process (:class:`LocalSession`) or as a Ray Train worker
(:class:`RaySession`). A session says which rank this is, on which device, where to resume from, and
how a finished checkpoint folder is persisted. A session's ``guard`` (a callable that raises when the run may
no longer write its folder, e.g. it lost its lease) is called before every checkpoint is persisted."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from typing import Any

import ray.train
import ray.train.torch
import torch

from .run_folder import RunFolder, latest_checkpoint_name


@contextlib.contextmanager
def _fetched(folder: RunFolder, name: str | None) -> Iterator[str | None]:
    """Checkpoint ``name`` of the folder as a local directory (downloaded from an object store)."""
    if name is None:
        yield None
    elif folder.local:
        yield folder.join(name)
    else:
        with tempfile.TemporaryDirectory(prefix="villax-lam-resume-") as tmp:
            yield folder.fetch(name, tmp)


class LocalSession:
    """In-process run: rank 0 of 1; checkpoints go straight into the run folder."""

    rank, world = 0, 1

    def __init__(self, folder: RunFolder, guard: Callable[[], None] | None = None):
        self.folder, self.guard = folder, guard

    def device(self) -> torch.device:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")

    def resume_dir(self) -> contextlib.AbstractContextManager[str | None]:
        return _fetched(self.folder, latest_checkpoint_name(self.folder))

    def prepare(self, model: torch.nn.Module) -> torch.nn.Module:
        return model

    def report(self, metrics: dict[str, Any], ckpt_dir: str | None, name: str) -> None:
        if ckpt_dir is None:
            return
        if self.guard is not None:
            self.guard()
        if self.folder.local:
            target = self.folder.join(name)
            shutil.rmtree(target, ignore_errors=True)
            os.replace(ckpt_dir, target)  # same file system: ckpt_dir was made inside the run folder
            return
        self.folder.delete_tree(name)  # a half-uploaded copy of an earlier attempt
        self.folder.upload(ckpt_dir, name)
        shutil.rmtree(ckpt_dir, ignore_errors=True)


class RaySession:
    """A Ray Train worker: Ray persists checkpoints into its run folder (the same folder)."""

    def __init__(self, folder: RunFolder, guard: Callable[[], None] | None = None):
        ctx = ray.train.get_context()
        self.folder, self.guard = folder, guard
        self.rank, self.world = ctx.get_world_rank(), ctx.get_world_size()

    def device(self) -> torch.device:
        return ray.train.torch.get_device()

    def resume_dir(self) -> contextlib.AbstractContextManager[str | None]:
        ckpt = ray.train.get_checkpoint()  # the latest reported one, after a restart or from the snapshot
        if ckpt is not None:
            return ckpt.as_directory()
        return _fetched(self.folder, latest_checkpoint_name(self.folder))

    def prepare(self, model: torch.nn.Module) -> torch.nn.Module:
        return ray.train.torch.prepare_model(model, move_to_device=False) if self.world > 1 else model

    def report(self, metrics: dict[str, Any], ckpt_dir: str | None, name: str) -> None:
        # Every rank calls report (a barrier); only rank 0 hands over a folder.
        if ckpt_dir and self.guard is not None:
            self.guard()
        ckpt = ray.train.Checkpoint.from_directory(ckpt_dir) if ckpt_dir else None
        try:
            ray.train.report(metrics, checkpoint=ckpt, checkpoint_dir_name=name)
        finally:  # also when Ray could not copy it (a full disk): the temporary copy would hold the space
            if ckpt_dir:
                shutil.rmtree(ckpt_dir, ignore_errors=True)
