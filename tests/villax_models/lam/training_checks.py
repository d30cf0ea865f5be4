"""Comparisons the training tests share (here and in tests/pipeline/lam): weights, metrics rows, TensorBoard."""

from __future__ import annotations

import os
import struct

import torch
from safetensors.torch import load_file
from tensorboardX.proto import event_pb2


def same_weights(a: str, b: str) -> None:
    """Two local checkpoint folders hold bit-identical weights."""
    for name in ("model.safetensors", "extensions.safetensors"):
        x, y = load_file(os.path.join(a, name)), load_file(os.path.join(b, name))
        assert x.keys() == y.keys()
        for k in x:
            assert torch.equal(x[k], y[k]), f"{name}:{k} differs"


def strip_timing(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


def tb_scalars(folder: str) -> dict[str, list[tuple[int, float]]]:
    """Scalars of the tensorboardX event files in a local folder (TFRecord framing: u64 length, u32 crc,
    data, u32 crc), in file order."""
    out: dict[str, list] = {}
    for name in sorted(os.listdir(folder)):
        data = open(os.path.join(folder, name), "rb").read()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i : i + 8])
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.setdefault(v.tag, []).append((ev.step, v.simple_value))
    return out
