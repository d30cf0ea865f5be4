"""Errors with enough context to act on: which file, which field, what is wrong."""

from __future__ import annotations

from collections.abc import Callable

from pydantic import ValidationError


class VillaxError(Exception):
    """Base for errors the CLI reports as one line (no traceback) with a non-zero exit."""


class ConfigError(VillaxError):
    """A YAML/JSON config (DAG, registry, mixture, quality, ...) failed validation."""

    def __init__(self, path: str, field: str, problem: str):
        self.path, self.field, self.problem = str(path), field, problem
        super().__init__(f"{path}: field '{field}': {problem}")


class SchemaError(VillaxError):
    """A table read or written by a stage does not match its versioned Arrow schema."""

    def __init__(self, source: str, column: str | None, problem: str):
        self.source, self.column, self.problem = str(source), column, problem
        where = f"column '{column}': " if column else ""
        super().__init__(f"{source}: {where}{problem}")


class BadInput(VillaxError):
    """One source item (file, episode, clip) cannot be ingested. Becomes a quarantine row.

    ``reason`` is a short machine-readable slug (``missing_file``, ``zero_byte``, ``undecodable_video``,
    ``corrupt_tfrecord``, ``missing_key``, ``non_finite``, ``length_mismatch``, ``non_monotonic_time``,
    ``bad_encoding``, ``path_escape``, and for timelines that cannot be believed ``implausible_rate``,
    ``rate_mismatch``, ``time_gap``, ``duration_mismatch``, ``frame_count_mismatch``: see
    :mod:`pipeline.ingest.timing`, ...). ``message`` is for humans and names the file.
    """

    def __init__(self, reason: str, message: str, path: str = "", episode: str = ""):
        self.reason, self.message, self.path, self.episode = reason, message, str(path), episode
        super().__init__(f"{reason}: {message}")


def config_error(
    exc: ValidationError, source: str, prefix: str = "", *, field: Callable[[tuple], str] | None = None, note: str = ""
) -> ConfigError:
    """The one mapping from a pydantic ``ValidationError`` to a ConfigError naming the file and the field.

    ``prefix`` is where the validated object sits inside ``source`` (``nodes.ingest.params``, ``reader``),
    so the field reads as the user wrote it: ``<source>: field 'nodes.ingest.params.crf': ...``. ``field``
    spells the error's location another way (a CLI option, a dataset's name beside its list index);
    ``note`` is appended to the problem. The first error is reported; pydantic's ``[key]`` location parts
    (an invalid mapping key) and its "Value error, " prefix say nothing to the user and are dropped."""
    err = exc.errors()[0]
    loc = tuple(p for p in err["loc"] if p != "[key]")
    name = field(loc) if field is not None else ".".join(str(p) for p in loc)
    return ConfigError(
        source, ".".join(p for p in (prefix, name) if p) or "<root>", err["msg"].removeprefix("Value error, ") + note
    )


class LeaseHeld(VillaxError):
    """Another run holds the lease on an output scope (a root, a workdir, a dataset, a label set, ...): this run is
    refused before it writes anything. ``holder`` is the holder's record (host, pid, started_at, what, command)."""

    def __init__(self, scope: str, holder: dict | None, message: str):
        self.scope, self.holder = scope, holder
        super().__init__(message)

    def __reduce__(self):  # Ray ships exceptions between processes by pickling them
        return (type(self), (self.scope, self.holder, str(self)))


class LeaseLost(VillaxError):
    """This run's lease on an output scope expired unrenewed or was taken over: the run stops, loudly, rather
    than write beside the new holder."""

    def __init__(self, scope: str, holder: dict | None, message: str):
        self.scope, self.holder = scope, holder
        super().__init__(message)

    def __reduce__(self):
        return (type(self), (self.scope, self.holder, str(self)))
