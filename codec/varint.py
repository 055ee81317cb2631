"""LEB128 variable-length integers shared by the payload coders (docs/format.md 6.5, 7.1)."""

from __future__ import annotations

import numpy as np

from codec.errors import FormatError
from codec.jit import kernel


def write_uvarint(out: bytearray, value: int) -> None:
    """Append unsigned LEB128 `value` (7 bits per byte, low group first)."""
    if value < 0:
        raise ValueError("varint must be non-negative")
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return


def read_uvarint(
    buf: bytes, pos: int, *, limit: int, max_bytes: int, chunk: str, base: int = 0
) -> tuple[int, int]:
    """Read an unsigned LEB128 of at most `max_bytes` bytes at `pos`; returns (value, new pos).

    Raises FormatError naming `chunk` and the offset `base + pos` on truncation, overlong
    encodings or values above `limit`.
    """
    start = pos
    value = 0
    shift = 0
    while True:
        if pos >= len(buf):
            raise FormatError("truncated varint", chunk=chunk, offset=base + start)
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            break
        shift += 7
        if shift >= 7 * max_bytes:
            raise FormatError(
                f"varint longer than {max_bytes} bytes", chunk=chunk, offset=base + start
            )
    if value > limit:
        raise FormatError(
            f"value {value} exceeds the limit {limit}", chunk=chunk, offset=base + start
        )
    return value, pos


def zigzag(value: int) -> int:
    """Signed to unsigned: 0, -1, 1, -2 ... -> 0, 1, 2, 3 ..."""
    return (value << 1) ^ (value >> 63)


def unzigzag(value: int) -> int:
    """Inverse of `zigzag`."""
    return (value >> 1) ^ -(value & 1)


@kernel
def _zigzag_leb128_kernel(values: np.ndarray, out: np.ndarray) -> int:
    n = 0
    for v in values:
        z = np.uint64((v << 1) ^ (v >> 63))
        while z >= np.uint64(0x80):
            out[n] = np.uint8((z & np.uint64(0x7F)) | np.uint64(0x80))
            z >>= np.uint64(7)
            n += 1
        out[n] = np.uint8(z)
        n += 1
    return n


def zigzag_varints(values: np.ndarray) -> bytes:
    """`(N,)` int64 values as consecutive zig-zag LEB128 varints (`write_uvarint(zigzag(v))`
    for each, in one compiled pass)."""
    vals = np.ascontiguousarray(values, dtype=np.int64)
    out = np.empty(10 * len(vals), dtype=np.uint8)
    return out[: _zigzag_leb128_kernel(vals, out)].tobytes()
