"""Parsers for the annotation files of egocentric video datasets -> :class:`ClipRow` lists (no video access).

Formats (layouts as written by the fixtures in ``pipeline/fixtures/video.py``):
Ego4D ``narration.json``, EPIC-KITCHENS-100 ``EPIC_100_*.csv``, Something-Something V2 ``*-train.json``,
and a generic ``manifest.csv`` / ``manifest.jsonl`` (columns path, start, end, caption; optional id).

Encoding policy (``bad_encoding``): manifests must be UTF-8. Invalid bytes fail only the rows whose
fields hold them (each becomes a BadInput naming the manifest and the byte offset); the other rows are
ingested. A manifest that is UTF-16 (byte-order mark) fails as a whole, as does one that is not
parseable JSON/CSV at all (``bad_manifest``) or lacks a required column (``missing_key``). Rationale:
one mangled caption among millions should cost one clip, not the dataset; a file in the wrong
encoding or syntax has no trustworthy rows.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from typing import Any

from pipeline import storage
from pipeline.errors import BadInput


@dataclass(frozen=True)
class ClipRow:
    video: str  # video path relative to the dataset root ("" = row names no video)
    clip_id: str  # unique within the video: drives the stable source_key
    start_s: float | None = None  # None: 0
    end_s: float | None = None  # None: to the end of the video
    point_s: float | None = None  # Ego4D point narration: the window is built around it
    caption: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    error: tuple[str, str] | None = None  # (reason, message) found while parsing
    order: int = 0  # position in the manifest
    fps: float | None = None  # the frame rate the manifest declares for the video (checked, never used as the rate)


# --- bytes, text and offsets -----------------------------------------------------------------------


def read_text(path: str) -> tuple[str, bytes]:
    """(text, raw bytes) of a manifest (a local path or a URI: one GET); invalid UTF-8 bytes survive as lone
    surrogates (surrogateescape). A manifest that cannot be fetched raises StorageError."""
    try:
        data = storage.read_bytes(path) if storage.is_remote(path) or os.path.isfile(path) else None
    except FileNotFoundError:
        data = None
    if data is None:
        raise BadInput("missing_file", f"{path}: manifest not found", path)
    if not data:
        raise BadInput("zero_byte", f"{path}: manifest is empty (0 bytes)", path)
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise BadInput(
            "bad_encoding", f"{path}: UTF-16 byte-order mark at byte offset 0; manifests must be UTF-8", path
        )
    text = data.decode("utf-8", errors="surrogateescape")
    return (text[1:] if text.startswith("\ufeff") else text), data


def _bad_index(s: str) -> int | None:
    if s.isascii():
        return None
    try:
        s.encode("utf-8")
        return None
    except UnicodeEncodeError as exc:
        return exc.start


def first_invalid_offset(data: bytes, start: int = 0) -> int:
    try:
        data[start:].decode("utf-8")
        return -1
    except UnicodeDecodeError as exc:
        return start + exc.start


def encoding_error(path: str, data: bytes, where: str, fields: dict[str, Any]) -> tuple[str, str] | None:
    """('bad_encoding', message with the byte offset) if a string field holds invalid UTF-8, else None."""
    for name, value in fields.items():
        if not isinstance(value, str):
            continue
        i = _bad_index(value)
        if i is None:
            continue
        raw = value.encode("utf-8", "surrogateescape")
        pos = data.find(raw)
        off = pos + len(value[:i].encode("utf-8", "surrogateescape")) if pos >= 0 else first_invalid_offset(data)
        return "bad_encoding", f"{path}: invalid UTF-8 at byte offset {off} ({where}, field '{name}')"
    return None


# --- values --------------------------------------------------------------------------------------

_HMS = re.compile(r"^\s*(\d+):([0-5]?\d):(\d{1,2}(?:\.\d+)?)\s*$")


def parse_hms(value: str) -> float:
    """EPIC-KITCHENS ``HH:mm:ss.SS`` -> seconds, exact to the digits written (ValueError if malformed)."""
    m = _HMS.match(str(value))
    if not m:
        raise ValueError(f"'{value}' is not HH:mm:ss.SS")
    h, mi, s = m.groups()
    return float(Decimal(h) * 3600 + Decimal(mi) * 60 + Decimal(s))


def parse_seconds(value: Any) -> float | None:
    """A number of seconds from JSON or CSV; None for empty/null; ValueError if not a finite number."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is not a number")
    try:
        x = float(value) if not isinstance(value, str) else float(Decimal(value.strip()))
    except (ValueError, TypeError, InvalidOperation):
        raise ValueError(f"{value!r} is not a number") from None
    if not math.isfinite(x):
        raise ValueError(f"{value!r} is not finite")
    return x


def time_error(path: str, where: str, start: float | None, end: float | None) -> tuple[str, str] | None:
    if start is not None and start < 0:
        return "bad_range", f"{path}: {where}: start {start} s is before the video starts"
    if end is not None and end <= (start or 0.0):
        return "non_monotonic_time", f"{path}: {where}: end {end} s is not after start {start or 0.0} s"
    return None


def _json(path: str, text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput("bad_manifest", f"{path}: not valid JSON ({exc})", path) from None


# --- formats -------------------------------------------------------------------------------------

_TAG = re.compile(r"(?:^|\s)#\w+")


def clean_narration(text: str) -> str:
    """Ego4D narration -> caption: drop '#C', '#O', '#unsure', ... tags, collapse spaces."""
    return " ".join(_TAG.sub(" ", text).split())


def parse_ego4d(path: str, passes: list[str], locate: Callable[[str], str], strip_tags: bool = True) -> list[ClipRow]:
    """``narration.json``: {video_uid: {narration_pass_N: {narrations: [{timestamp_sec, narration_text, ...}]}}}.

    A narration with ``clip_start``/``clip_end`` (EgoClip style) uses them; otherwise it is a point event
    (``point_s``) and the reader builds the window. ``locate(video_uid)`` -> relative video path.
    """
    text, data = read_text(path)
    doc = _json(path, text)
    if not isinstance(doc, dict):
        raise BadInput("bad_manifest", f"{path}: expected an object keyed by video_uid", path)
    rows: list[ClipRow] = []
    for uid in sorted(doc):
        video = doc[uid] if isinstance(doc[uid], dict) else {}
        rel = locate(uid)
        for p in passes:
            narrations = (video.get(p) or {}).get("narrations") if isinstance(video.get(p), dict) else None
            for i, n in enumerate(narrations or []):
                n = n if isinstance(n, dict) else {}
                ann = n.get("annotation_uid")
                cid = f"{p}/{ann if isinstance(ann, str) and ann else i}"
                where = f"{uid} {cid}"
                raw = n.get("narration_text", "")
                err = encoding_error(
                    path, data, where, {"video_uid": uid, "narration_text": raw, "annotation_uid": ann}
                )
                extra = dict(
                    video_uid=uid,
                    narration_pass=p,
                    annotation_uid=ann,
                    narration_text=raw,
                    timestamp_sec=n.get("timestamp_sec"),
                    timestamp_frame=n.get("timestamp_frame"),
                )
                start = end = point = None
                if err is None:
                    try:
                        if "clip_start" in n and "clip_end" in n:
                            start, end = parse_seconds(n["clip_start"]), parse_seconds(n["clip_end"])
                            err = time_error(path, where, start, end)
                        elif "timestamp_sec" not in n:
                            err = ("missing_key", f"{path}: {where}: no timestamp_sec")
                        else:
                            point = parse_seconds(n["timestamp_sec"])
                            if point is None:
                                err = ("missing_key", f"{path}: {where}: empty timestamp_sec")
                    except ValueError as exc:
                        err = ("bad_value", f"{path}: {where}: {exc}")
                caption = clean_narration(raw) if strip_tags and isinstance(raw, str) else str(raw)
                rows.append(ClipRow(rel, cid, start, end, point, caption, extra, err, len(rows)))
    return rows


_EPIC_REQUIRED = ("video_id", "start_timestamp", "stop_timestamp", "narration")
_EPIC_EXTRA = (
    "narration_id",
    "participant_id",
    "narration_timestamp",
    "start_frame",
    "stop_frame",
    "verb",
    "verb_class",
    "noun",
    "noun_class",
    "all_nouns",
    "all_noun_classes",
)


def _csv_rows(path: str, text: str, required: tuple[str, ...]):
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        header = reader.fieldnames or []
    except csv.Error as exc:
        raise BadInput("bad_manifest", f"{path}: not valid CSV ({exc})", path) from None
    missing = [c for c in required if c not in header]
    if missing:
        raise BadInput("missing_key", f"{path}: missing column(s) {missing} (has {header})", path)
    try:
        for row in reader:
            yield reader.line_num, row
    except csv.Error as exc:
        raise BadInput("bad_manifest", f"{path}: not valid CSV at line {reader.line_num} ({exc})", path) from None


def parse_epic(path: str, locate: Callable[[str, str], str]) -> list[ClipRow]:
    """``EPIC_100_train.csv``: one narration per row, times ``HH:mm:ss.SS``. ``locate(pid, video_id)`` -> path."""
    text, data = read_text(path)
    rows: list[ClipRow] = []
    for line, r in _csv_rows(path, text, _EPIC_REQUIRED):
        vid = (r.get("video_id") or "").strip()
        pid = (r.get("participant_id") or "").strip() or vid.split("_")[0]
        cid = (r.get("narration_id") or "").strip() or f"row{line}"
        where = f"line {line}, narration {cid}"
        err = encoding_error(path, data, where, {k: v for k, v in r.items() if k is not None})
        start = end = None
        if err is None and not vid:
            err = ("missing_key", f"{path}: {where}: empty video_id")
        if err is None:
            try:
                start, end = parse_hms(r["start_timestamp"]), parse_hms(r["stop_timestamp"])
                err = time_error(path, where, start, end)
            except ValueError as exc:
                err = ("bad_value", f"{path}: {where}: {exc}")
        extra = {k: r.get(k) for k in _EPIC_EXTRA if k in r}
        rows.append(
            ClipRow(
                locate(pid, vid) if vid else "",
                cid,
                start,
                end,
                None,
                (r.get("narration") or "").strip(),
                extra,
                err,
                len(rows),
            )
        )
    return rows


def parse_ssv2(path: str, locate: Callable[[str], str], labels_path: str | None = None) -> list[ClipRow]:
    """SSv2 ``*-train.json``: [{id, label, template, placeholders}]; one clip = the whole video."""
    text, data = read_text(path)
    doc = _json(path, text)
    if not isinstance(doc, list):
        raise BadInput("bad_manifest", f"{path}: expected a list of {{id, label, template, placeholders}}", path)
    classes: dict[str, Any] = {}
    if labels_path:
        ltext, _ = read_text(labels_path)
        classes = _json(labels_path, ltext)
    rows: list[ClipRow] = []
    for i, item in enumerate(doc):
        item = item if isinstance(item, dict) else {}
        vid = str(item.get("id", "")).strip()
        where = f"item {i}, id {vid or '?'}"
        err = encoding_error(path, data, where, {k: item.get(k) for k in ("id", "label", "template")})
        if err is None and not vid:
            err = ("missing_key", f"{path}: {where}: no id")
        template = item.get("template", "")
        extra = dict(id=vid, template=template, placeholders=item.get("placeholders", []))
        if classes and isinstance(template, str):
            key = template.replace("[", "").replace("]", "")
            extra["label_index"] = int(classes[key]) if key in classes else None
        rows.append(
            ClipRow(
                locate(vid) if vid else "",
                vid or f"item{i}",
                0.0,
                None,
                None,
                str(item.get("label", "")).strip(),
                extra,
                err,
                len(rows),
            )
        )
    return rows


def parse_generic(path: str, locate: Callable[[str], str]) -> list[ClipRow]:
    """``manifest.csv`` (header: path[, start, end, caption, id, ...]) or ``manifest.jsonl`` (same keys).

    start defaults to 0, end to the end of the video, caption to ""; an optional ``fps`` is the frame rate
    the manifest declares (the reader checks it against the video's frame times); other columns go to
    ``extra``. The clip id is the ``id`` column, else the row's position among the rows of the same video.
    """
    text, data = read_text(path)
    if path.endswith(".jsonl"):
        items = []
        pos = 0
        for line_no, raw_line in enumerate(data.split(b"\n"), start=1):
            offset, pos = pos, pos + len(raw_line) + 1
            if not raw_line.strip():
                continue
            line = raw_line.decode("utf-8", "surrogateescape")
            try:
                obj = json.loads(line)
                obj = obj if isinstance(obj, dict) else {"__error__": "not a JSON object"}
            except json.JSONDecodeError as exc:
                obj = {"__error__": f"not valid JSON ({exc.msg})"}
            bad = first_invalid_offset(raw_line)
            if bad >= 0:
                obj["__encoding__"] = offset + bad
            items.append((f"line {line_no}", obj))
    else:
        items = [(f"line {n}", r) for n, r in _csv_rows(path, text, ("path",))]
    rows: list[ClipRow] = []
    per_video: dict[str, int] = {}
    for where, r in items:
        p = r.get("path")
        p = p.strip() if isinstance(p, str) else ""
        rel = locate(p) if p else ""
        if "__encoding__" in r:
            err = ("bad_encoding", f"{path}: invalid UTF-8 at byte offset {r['__encoding__']} ({where})")
        elif "__error__" in r:
            err = ("bad_value", f"{path}: {where}: {r['__error__']}")
        else:
            err = encoding_error(path, data, where, {k: v for k, v in r.items() if k is not None})
        if err is None and not p:
            err = ("missing_key", f"{path}: {where}: no 'path'")
        k = per_video.get(rel, 0)
        per_video[rel] = k + 1
        cid = str(r.get("id")).strip() if r.get("id") not in (None, "") else str(k)
        start = end = fps = None
        if err is None:
            try:
                start, end = parse_seconds(r.get("start")), parse_seconds(r.get("end"))
                err = time_error(path, f"{where} ({p})", start, end)
                fps = parse_seconds(r.get("fps"))  # a positive finite number, like a time
                if fps is not None and fps <= 0:
                    err = ("bad_value", f"{path}: {where}: fps {fps:g} is not positive")
            except ValueError as exc:
                err = ("bad_value", f"{path}: {where}: {exc}")
        extra = {
            k2: v
            for k2, v in r.items()
            if k2 not in ("path", "start", "end", "caption", "id", "fps")
            and k2 is not None
            and not str(k2).startswith("__")
        }
        caption = r.get("caption")
        rows.append(
            ClipRow(
                rel, cid, start, end, None, "" if caption is None else str(caption).strip(), extra, err, len(rows), fps
            )
        )
    return rows
