"""Versioned Arrow schemas from ``schemas/*.json``, checked at every stage boundary.

A schema file is data: ``{"id", "version": "MAJOR.MINOR", "fields": [{"name", "type", "nullable"}]}``
with Arrow type strings (``int64``, ``list<float32>``, ``struct<a: string, b: int32>``). Every Parquet
file a stage writes carries ``villax.schema`` and ``villax.schema_version`` in its metadata. A reader
accepts the same major version at an equal or older minor (columns added later are filled with
nulls); a newer minor or another major is refused with a message naming the file.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import storage
from pipeline.errors import SchemaError

_PRIMITIVES = {
    "string": pa.string(),
    "bool": pa.bool_(),
    "binary": pa.binary(),
    "int8": pa.int8(),
    "int16": pa.int16(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "uint8": pa.uint8(),
    "float32": pa.float32(),
    "float64": pa.float64(),
}


def parse_type(text: str) -> pa.DataType:
    """Arrow type from its string form; raises ValueError naming the bad piece."""
    text = text.strip()
    if text in _PRIMITIVES:
        return _PRIMITIVES[text]
    if text.startswith("list<") and text.endswith(">"):
        return pa.list_(parse_type(text[5:-1]))
    if text.startswith("struct<") and text.endswith(">"):
        fields = []
        for part in _split_top(text[7:-1]):
            name, _, sub = part.partition(":")
            fields.append(pa.field(name.strip(), parse_type(sub)))
        return pa.struct(fields)
    raise ValueError(f"unknown type '{text}'")


def _split_top(body: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in body:
        depth += ch == "<"
        depth -= ch == ">"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return parts + [cur] if cur.strip() else parts


@dataclass(frozen=True)
class VersionedSchema:
    id: str
    version: str
    arrow: pa.Schema
    added_in: dict[str, str]  # column -> minor version that added it (columns without it: x.0)

    @property
    def major(self) -> int:
        return int(self.version.split(".")[0])

    @property
    def minor(self) -> int:
        return int(self.version.split(".")[1])

    def metadata(self) -> dict[bytes, bytes]:
        return {b"villax.schema": self.id.encode(), b"villax.schema_version": self.version.encode()}


@cache
def load(schema_id: str) -> VersionedSchema:
    path = f"schemas/{schema_id}.json"
    try:
        doc = json.loads(resources.files("schemas").joinpath(f"{schema_id}.json").read_text())
    except FileNotFoundError:
        raise SchemaError(path, None, "no such schema") from None
    fields, added = [], {}
    for i, f in enumerate(doc["fields"]):
        try:
            fields.append(pa.field(f["name"], parse_type(f["type"]), nullable=bool(f.get("nullable", False))))
        except (KeyError, ValueError) as exc:
            raise SchemaError(path, f.get("name", f"#{i}"), f"bad field definition: {exc}") from None
        if "added_in" in f:
            added[f["name"]] = f["added_in"]
    return VersionedSchema(doc["id"], doc["version"], pa.schema(fields), added)


def validate(table: pa.Table, schema_id: str, source: str, columns: Iterable[str] | None = None) -> pa.Table:
    """Return ``table`` with exactly the schema's columns (or ``columns`` of it), order and types, or raise
    SchemaError.

    Extra columns are refused (a typo would otherwise silently vanish); integer/float widths are cast
    only when the cast is lossless.
    """
    schema = load(schema_id).arrow
    if columns is not None:
        unknown = [c for c in columns if c not in schema.names]
        if unknown:
            raise SchemaError(source, unknown[0], f"not in schema '{schema_id}'")
        schema = pa.schema([schema.field(c) for c in columns])
    extra = set(table.column_names) - set(schema.names)
    if extra:
        raise SchemaError(source, sorted(extra)[0], f"not in schema '{schema_id}'")
    cols = []
    for field in schema:
        if field.name not in table.column_names:
            if not field.nullable:
                raise SchemaError(source, field.name, f"missing (required by schema '{schema_id}')")
            cols.append(pa.nulls(len(table), field.type))
            continue
        col = table.column(field.name)
        if not col.type.equals(field.type):
            try:
                col = col.cast(field.type, safe=True)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
                raise SchemaError(
                    source, field.name, f"type {col.type} where schema '{schema_id}' wants {field.type} ({exc})"
                ) from None
        if not field.nullable and col.null_count:
            raise SchemaError(source, field.name, f"{col.null_count} null value(s) in a non-nullable column")
        cols.append(col)
    return pa.Table.from_arrays(cols, schema=schema)


def table_from_rows(rows: list[dict[str, Any]], schema_id: str, source: str) -> pa.Table:
    """Build a validated table from Python dicts (the common way stages produce rows)."""
    schema = load(schema_id).arrow
    for i, row in enumerate(rows):
        extra = set(row) - set(schema.names)
        if extra:
            raise SchemaError(f"{source} row {i}", sorted(extra)[0], f"not in schema '{schema_id}'")
    try:
        table = pa.Table.from_pylist(rows, schema=schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as exc:
        raise SchemaError(source, _guess_column(rows, schema), str(exc)) from None
    return validate(table, schema_id, source)


def _guess_column(rows: list[dict[str, Any]], schema: pa.Schema) -> str | None:
    for field in schema:
        try:
            pa.array([r.get(field.name) for r in rows], type=field.type)
        except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError):
            return field.name
    return None


def write(table: pa.Table, uri: str, schema_id: str, **parquet_kwargs: Any) -> None:
    """Validate, stamp the schema id/version into the file metadata and write atomically."""
    table = validate(table, schema_id, uri)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **load(schema_id).metadata()})
    storage.write_with(uri, lambda fs, path: pq.write_table(table, path, filesystem=fs, **parquet_kwargs))


def _open(uri: str, schema_id: str) -> tuple[pa.NativeFile, pq.ParquetFile]:
    fs, path = storage.filesystem(uri)
    try:
        f = storage.call("open", uri, lambda: fs.open_input_file(path))
        pf = storage.call("read", uri, lambda: pq.ParquetFile(f))
    except (storage.StorageError, FileNotFoundError):
        raise
    except (OSError, pa.ArrowInvalid) as exc:
        raise SchemaError(uri, None, f"cannot read Parquet: {exc}") from None
    check_metadata(pf.schema_arrow.metadata or {}, schema_id, uri)
    return f, pf


def open_parquet(uri: str, schema_id: str) -> pq.ParquetFile:
    """A Parquet file checked to hold ``schema_id``. Storage failures raise StorageError (after retries),
    a missing file FileNotFoundError, unreadable content SchemaError naming the file.

    The file is opened once (one HEAD on an object store); later reads of it are ranged GETs."""
    return _open(uri, schema_id)[1]


def read(uri: str, schema_id: str, columns: Iterable[str] | None = None, filters: Any = None) -> pa.Table:
    """Read one Parquet file written under ``schema_id``, upgrading older minor versions.

    ``columns`` selects (and validates) only those columns; ``filters`` (a pyarrow compute expression)
    is pushed into the scan, so row groups that cannot match are not read. One open of the file."""
    f, pf = _open(uri, schema_id)
    if columns is None and filters is None:
        return validate(storage.call("read", uri, pf.read), schema_id, uri)
    names = list(columns) if columns is not None else load(schema_id).arrow.names
    present = [c for c in names if c in pf.schema_arrow.names]
    table = storage.call("read", uri, lambda: pq.read_table(f, columns=present, filters=filters))
    return validate(table, schema_id, uri, columns=names)


def check_metadata(meta: dict[bytes, bytes], schema_id: str, source: str) -> None:
    want = load(schema_id)
    got_id = meta.get(b"villax.schema", b"").decode()
    got_v = meta.get(b"villax.schema_version", b"").decode()
    if got_id != schema_id:
        raise SchemaError(source, None, f"file holds schema '{got_id or 'none'}', expected '{schema_id}'")
    major, minor = (int(x) for x in got_v.split("."))
    if major != want.major or minor > want.minor:
        raise SchemaError(
            source,
            None,
            f"schema '{schema_id}' version {got_v} is not readable by this code "
            f"(reads {want.major}.0 to {want.version}); upgrade villax-pipeline",
        )


def validate_record(record: dict[str, Any], schema_id: str, source: str) -> dict[str, Any]:
    """Check one JSON-like document (manifest, sample metadata) against a schema."""
    return table_from_rows([record], schema_id, source).to_pylist()[0]
