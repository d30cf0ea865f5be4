"""Rank 0's training logs: ``metrics.jsonl`` (one JSON row per step) and ``tb/`` (TensorBoard events).

Both are appended to on local disk, where a log writer needs them: in the run folder itself when it
is local, else in a temporary folder whose files are uploaded to the run folder with every checkpoint
(:meth:`RunLogs.upload`) and when the loop ends, so the object store holds them.

A run resumed from step j first takes the stored ``metrics.jsonl``, drops its rows past j (they are
recomputed, identically) and appends. TensorBoard events go to a new event file (its name ends in
``.from-step-<j>``) that starts with ``purge_step = j + 1``, so TensorBoard discards the older files'
events from step j + 1 on; the older files stay as they are (on an object store, next to the new one).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from typing import Any

from tensorboardX import SummaryWriter

from .run_folder import METRICS_FILE, TB_DIR, RunFolder

log = logging.getLogger(__name__)


class RunLogs:
    def __init__(self, folder: RunFolder, start: int):
        self.folder = folder
        self._tmp = None if folder.local else tempfile.mkdtemp(prefix="villax-lam-logs-")
        self.dir = folder.path if folder.local else self._tmp
        os.makedirs(self.dir, exist_ok=True)
        self.metrics_path = os.path.join(self.dir, METRICS_FILE)
        old = (folder.read_bytes(METRICS_FILE) or b"").decode()
        rows = [line + "\n" for line in old.splitlines() if line.strip() and json.loads(line)["step"] <= start]
        with open(self.metrics_path + ".tmp", "w") as f:
            f.writelines(rows)
        os.replace(self.metrics_path + ".tmp", self.metrics_path)
        # tensorboardX names event files by the second they were opened: the start step keeps two
        # attempts of the same second apart (and orders them, as TensorBoard reads files by name).
        self.writer = SummaryWriter(
            os.path.join(self.dir, TB_DIR), purge_step=start + 1, filename_suffix=f".from-step-{start:06d}"
        )

    def write(self, row: dict[str, Any]) -> None:
        try:
            with open(self.metrics_path, "a") as f:
                f.write(json.dumps(row) + "\n")
        except OSError as exc:  # a full disk: name the file (a plain write error names none)
            raise OSError(exc.errno, exc.strerror or str(exc), exc.filename or self.metrics_path) from exc
        for k, v in row.items():
            if k != "step":
                self.writer.add_scalar(f"train/{k}", v, row["step"])

    def flush(self) -> None:
        self.writer.flush()

    def upload(self) -> None:
        """Copy the logs to an object-store run folder (nothing to do for a local one)."""
        self.writer.flush()
        if self.folder.local:
            return
        self.folder.upload(self.metrics_path, METRICS_FILE)
        tb = os.path.join(self.dir, TB_DIR)
        for name in sorted(os.listdir(tb)):  # only this attempt's event files; older ones stay on the store
            self.folder.upload(os.path.join(tb, name), f"{TB_DIR}/{name}")

    def close(self, failed: bool) -> None:
        """Close the writer and upload. After a failure the upload is best effort: the rows past the
        last checkpoint are recomputed on resume anyway, and the original error must not be masked."""
        self.writer.close()
        try:
            self.upload()
        except Exception as exc:  # noqa: BLE001 - see the docstring
            if not failed:
                raise
            log.warning("%s: logs not uploaded after the failure (%s)", self.folder.uri, exc)
        finally:
            if self._tmp:
                shutil.rmtree(self._tmp, ignore_errors=True)
