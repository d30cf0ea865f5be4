"""Progress on the console for long work (rich), quiet when not attached to a terminal or asked."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
from rich.progress import Progress as RichProgress


class Progress:
    def __init__(self, description: str, total: int | None, unit: str, quiet: bool = False):
        self.description, self.total, self.unit = description, total, unit
        self.done, self.items, self.t0 = 0, 0, time.monotonic()
        self._rich = None
        if not quiet and sys.stderr.isatty():
            self._rich = RichProgress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[rate]}"),
                TimeRemainingColumn(),
                transient=False,
            )
            self._rich.start()
            self._task = self._rich.add_task(description, total=total, rate="")
        self._quiet, self._last = quiet, 0.0

    def advance(self, n: int = 1, items: int = 0) -> None:
        self.done += n
        self.items += items
        rate = self.rate
        if self._rich is not None:
            self._rich.update(self._task, advance=n, rate=f"{rate:.1f} {self.unit}/s")
        elif not self._quiet and time.monotonic() - self._last > 5:
            self._last = time.monotonic()
            eta = self.eta_s
            print(
                f"  {self.description}: {self.done}/{self.total} ({rate:.1f} {self.unit}/s"
                f"{f', ETA {eta:.0f}s' if eta is not None else ''})",
                file=sys.stderr,
            )

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    @property
    def rate(self) -> float:
        return self.items / max(self.elapsed, 1e-9)

    @property
    def eta_s(self) -> float | None:
        if not self.total or not self.done:
            return None
        return self.elapsed / self.done * (self.total - self.done)

    def close(self) -> None:
        if self._rich is not None:
            self._rich.stop()


@contextmanager
def progress(description: str, total: int | None, unit: str = "items", quiet: bool = False) -> Iterator[Progress]:
    p = Progress(description, total, unit, quiet)
    try:
        yield p
    finally:
        p.close()
