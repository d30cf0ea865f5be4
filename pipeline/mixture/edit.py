"""Round-trip edits of a mixture spec's text: set a weight, add or remove a dataset.

Edits are surgical: the YAML is composed (PyYAML keeps the position of every node), and only the
characters of the changed scalar, or the lines of the added/removed list item, change. Comments,
key order, quoting and the formatting of everything else stay as they were. The ``datasets`` list
must be in block style (``- {...}`` or ``- dataset_id: ...`` items); a comment above an item is
left in place when the item is removed (it may head a group of items).

Every edit is validated (:func:`pipeline.mixture.spec.parse_spec`) before anything is written; with
a declared ``weights_sum``, ``renormalize=True`` rescales the other weights so the sum still holds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pipeline import storage
from pipeline.errors import ConfigError
from pipeline.mixture.spec import parse_spec, resolve_path


def fmt_number(x: float) -> str:
    """Shortest faithful text for a weight: integers without '.0', else up to 6 decimals."""
    r = round(float(x), 6)
    return str(int(r)) if r == int(r) else repr(r)


def _compose(text: str, path: str):
    try:
        root = yaml.compose(text)
    except yaml.YAMLError as exc:
        raise ConfigError(path, "<yaml>", f"not valid YAML: {exc}") from None
    if not isinstance(root, yaml.MappingNode):
        raise ConfigError(path, "<root>", "expected a mapping")
    return root


def _top(root, key: str):
    for k, v in root.value:
        if k.value == key:
            return v
    return None


def _items(root, path: str) -> list[Any]:
    seq = _top(root, "datasets")
    if not isinstance(seq, yaml.SequenceNode):
        raise ConfigError(path, "datasets", "expected a list")
    if seq.flow_style:
        raise ConfigError(path, "datasets", "editing needs a block-style list (one '- ...' item per dataset)")
    return seq.value


def _field(item, key: str):
    if not isinstance(item, yaml.MappingNode):
        return None
    for k, v in item.value:
        if k.value == key:
            return v
    return None


def _find(items, dataset_id: str, path: str):
    for i, item in enumerate(items):
        node = _field(item, "dataset_id")
        if node is not None and node.value == dataset_id:
            return i, item
    known = [(_field(it, "dataset_id").value if _field(it, "dataset_id") is not None else "?") for it in items]
    raise ConfigError(path, "datasets", f"no dataset '{dataset_id}' in the mixture (has: {', '.join(known)})")


def _last_line(node) -> int:
    """Last line holding the node's own text (block collections end where the next token starts)."""
    if isinstance(node, yaml.ScalarNode) or getattr(node, "flow_style", False):
        m = node.end_mark
        return m.line - 1 if m.column == 0 and m.line > node.start_mark.line else m.line
    children = node.value if isinstance(node, yaml.SequenceNode) else [v for _, v in node.value]
    return max([node.start_mark.line] + [_last_line(c) for c in children])


def _replace_spans(text: str, spans: list[tuple[int, int, str]]) -> str:
    for a, b, new in sorted(spans, reverse=True):
        text = text[:a] + new + text[b:]
    return text


def _weights_sum(root) -> float | None:
    node = _top(root, "weights_sum")
    if node is None or node.value in ("", "null", "~"):
        return None
    return float(node.value)


def _rescale_spans(items, skip: str | None, target_others: float, path: str) -> list[tuple[int, int, str]]:
    """Spans rewriting every weight except ``skip``'s so they sum to ``target_others``."""
    nodes = [(it, _field(it, "weight")) for it in items if _field(it, "dataset_id").value != skip]
    total = sum(float(w.value) for _, w in nodes)
    if target_others < 0:
        raise ConfigError(path, "weight", "the new weight exceeds weights_sum: nothing left for the others")
    if total <= 0:
        raise ConfigError(path, "weight", "the other weights are all 0: cannot renormalise them")
    f = target_others / total
    return [(w.start_mark.index, w.end_mark.index, fmt_number(float(w.value) * f)) for _, w in nodes]


def set_weight(text: str, dataset_id: str, weight: float, renormalize: bool = False, path: str = "<spec>") -> str:
    root = _compose(text, path)
    items = _items(root, path)
    _, item = _find(items, dataset_id, path)
    node = _field(item, "weight")
    if node is None:
        raise ConfigError(path, f"{dataset_id}.weight", "the item has no weight to set")
    spans = [(node.start_mark.index, node.end_mark.index, fmt_number(weight))]
    if renormalize:
        total = _weights_sum(root)
        if total is None:
            raise ConfigError(
                path, "weights_sum", "--renormalize needs a declared weights_sum (weights are relative otherwise)"
            )
        spans += _rescale_spans(items, dataset_id, total - weight, path)
    return _replace_spans(text, spans)


def remove_dataset(text: str, dataset_id: str, renormalize: bool = False, path: str = "<spec>") -> str:
    root = _compose(text, path)
    items = _items(root, path)
    _, item = _find(items, dataset_id, path)
    if renormalize:
        total = _weights_sum(root)
        if total is None:
            raise ConfigError(path, "weights_sum", "--renormalize needs a declared weights_sum")
        text = _replace_spans(text, _rescale_spans(items, dataset_id, total, path))
        root = _compose(text, path)
        _, item = _find(_items(root, path), dataset_id, path)
    lines = text.splitlines(keepends=True)
    first, last = item.start_mark.line, _last_line(item)
    return "".join(lines[:first] + lines[last + 1 :])


def _flow_value(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(str(x) for x in v) + "]"
    if isinstance(v, float):
        return fmt_number(v)
    return str(v)


def add_dataset(
    text: str, dataset_id: str, weight: float, renormalize: bool = False, path: str = "<spec>", **fields: Any
) -> str:
    """Append ``{dataset_id, weight, **fields}`` (None fields omitted) after the last item, in its style."""
    root = _compose(text, path)
    items = _items(root, path)
    if any(_field(it, "dataset_id") is not None and _field(it, "dataset_id").value == dataset_id for it in items):
        raise ConfigError(path, "datasets", f"'{dataset_id}' is already in the mixture (use set-weight)")
    if renormalize:
        total = _weights_sum(root)
        if total is None:
            raise ConfigError(path, "weights_sum", "--renormalize needs a declared weights_sum")
        text = _replace_spans(text, _rescale_spans(items, None, total - weight, path))
        root = _compose(text, path)
        items = _items(root, path)
    entry = {"dataset_id": dataset_id, "weight": weight, **{k: v for k, v in fields.items() if v is not None}}
    lines = text.splitlines(keepends=True)
    last = items[-1]
    line = lines[last.start_mark.line]
    dash = line[: last.start_mark.column].rstrip().rfind("-")
    indent = " " * (dash if dash >= 0 else 2)
    if last.flow_style:
        body = ", ".join(f"{k}: {_flow_value(v)}" for k, v in entry.items())
        new = [f"{indent}- {{{body}}}\n"]
    else:
        inner = " " * last.start_mark.column
        kv = [f"{k}: {_flow_value(v)}" for k, v in entry.items()]
        new = [f"{indent}- {kv[0]}\n"] + [f"{inner}{x}\n" for x in kv[1:]]
    at = _last_line(last) + 1
    if at > 0 and at <= len(lines) and not lines[at - 1].endswith("\n"):
        lines[at - 1] += "\n"
    return "".join(lines[:at] + new + lines[at:])


def edit_file(path: str, edit, registry=None, dry_run: bool = False, **kwargs: Any) -> str:
    """Apply ``edit(text, ..., path=path)`` to the spec file, validate the result, then write it atomically."""
    p = resolve_path(path)
    if p != str(path):
        raise ConfigError(path, "<file>", "builtin mixtures are read-only: copy the file and edit the copy")
    if not Path(p).is_file():
        raise ConfigError(p, "<file>", "mixture spec not found")
    text = Path(p).read_text(encoding="utf-8")
    new = edit(text, path=p, **kwargs)
    parse_spec(new, p, registry)
    if not dry_run:
        storage.write_text(str(Path(p).resolve()), new)
    return new
