"""TFRecord framing, read and checked without TensorFlow: length, masked CRC32C of the length, data,
masked CRC32C of the data, per record (``iter_tfrecord``). CRC32C is computed with numpy, vectorised
over 256-byte chunks (the pinned environment has no C CRC32C package).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

_POLY = 0x82F63B78  # reflected Castagnoli polynomial


def _make_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        table[i] = c
    return table


_TABLE = _make_table()
_TABLE_LIST = [int(v) for v in _TABLE]
_CHUNK = 256
_SHIFT_CACHE: dict[int, np.ndarray] = {}


def _crc_reg_py(data: bytes, reg: int = 0) -> int:
    t = _TABLE_LIST
    for b in data:
        reg = t[(reg ^ b) & 0xFF] ^ (reg >> 8)
    return reg


def _shift_tables(nbytes: int) -> np.ndarray:
    """[4, 256] tables of the linear map 'feed nbytes zero bytes' applied to each byte lane of a register.

    nbytes is _CHUNK * 2**k: the map for 2n is the map for n applied twice (built on the 32 basis vectors).
    """
    tabs = _SHIFT_CACHE.get(nbytes)
    if tabs is None:
        basis = (np.uint32(1) << np.arange(32, dtype=np.uint32)).astype(np.uint32)
        if nbytes <= _CHUNK:
            for _ in range(nbytes):
                basis = _TABLE[basis & 0xFF] ^ (basis >> 8)
        else:
            half = _shift_tables(nbytes // 2)
            basis = _apply_shift(_apply_shift(basis, half), half)
        bits = ((np.arange(256)[:, None] >> np.arange(8)[None, :]) & 1).astype(bool)
        tabs = np.zeros((4, 256), dtype=np.uint32)
        for lane in range(4):
            img = basis[lane * 8 : (lane + 1) * 8]
            tabs[lane] = np.bitwise_xor.reduce(np.where(bits, img[None, :], np.uint32(0)), axis=1)
        _SHIFT_CACHE[nbytes] = tabs
    return tabs


def _apply_shift(reg: np.ndarray, tabs: np.ndarray) -> np.ndarray:
    return tabs[0][reg & 0xFF] ^ tabs[1][(reg >> 8) & 0xFF] ^ tabs[2][(reg >> 16) & 0xFF] ^ tabs[3][reg >> 24]


def crc32c(data: bytes) -> int:
    """CRC32C vectorised over 256-byte chunks, combined by GF(2) shifts (no per-byte Python loop)."""
    n = len(data)
    if n < 4096:
        return _crc_reg_py(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    # init 0xFFFFFFFF == zero init with the first 4 bytes complemented (reflected CRC); leading zero
    # bytes do not change a zero register, so the buffer is left-padded to whole chunks.
    buf = np.frombuffer(data, dtype=np.uint8).copy()
    buf[:4] ^= 0xFF
    pad = (-n) % _CHUNK
    buf = np.concatenate([np.zeros(pad, np.uint8), buf]).reshape(-1, _CHUNK).T.copy()
    reg = np.zeros(buf.shape[1], dtype=np.uint32)
    for j in range(_CHUNK):
        reg = _TABLE[(reg ^ buf[j]) & 0xFF] ^ (reg >> 8)
    span = _CHUNK
    while reg.size > 1:
        if reg.size % 2:
            reg = np.concatenate([np.zeros(1, np.uint32), reg])
        reg = _apply_shift(reg[0::2], _shift_tables(span)) ^ reg[1::2]
        span *= 2
    return int(reg[0]) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC: rotate right by 15 and add 0xa282ead8 (mod 2**32)."""
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


class CorruptRecord(Exception):
    def __init__(self, index: int, offset: int, problem: str):
        self.index, self.offset, self.problem = index, offset, problem
        super().__init__(f"record {index} at byte offset {offset}: {problem}")


def iter_tfrecord(path: str | Path, check_crc: bool = True) -> Iterator[tuple[int, int, bytes]]:
    """Yield (index, byte offset, data) per record; raise CorruptRecord on a bad length/CRC or truncation."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        index = offset = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise CorruptRecord(index, offset, f"truncated header ({len(header)} of 12 bytes)")
            length, length_crc = struct.unpack("<QI", header)
            if check_crc and masked_crc32c(header[:8]) != length_crc:
                raise CorruptRecord(index, offset, "length CRC32C mismatch")
            if offset + 16 + length > size:
                raise CorruptRecord(
                    index, offset, f"truncated record (needs {length + 16} bytes, {size - offset} left)"
                )
            data = f.read(length)
            (data_crc,) = struct.unpack("<I", f.read(4))
            if check_crc and masked_crc32c(data) != data_crc:
                raise CorruptRecord(index, offset, "data CRC32C mismatch")
            yield index, offset, data
            index += 1
            offset += 16 + length
