"""Lossless coding of integer vectors for the baselines: the smallest of three methods.

`pack_ints(vectors)` codes a list of 1-D integer arrays (lengths known to the decoder) with
  * `LAPLACE`: one ANS stream (constriction 0.5) with a quantized-Laplace model fitted per
    vector (integer median and float16 scale; zig-zag varint range as side info),
  * `ZSTD`: zstandard level 19 of the concatenated ints in the narrowest int dtype,
  * `XZ`: lzma preset 9 | EXTREME of the same bytes,
and keeps the smallest (one method byte up front). `unpack_ints` inverts it. Every byte of
side info is inside the returned bytes.
"""

from __future__ import annotations

import lzma
import math
import struct
from collections.abc import Sequence
from enum import IntEnum

import constriction
import numpy as np
import zstandard

from codec.varint import read_uvarint as _read_uvarint
from codec.varint import unzigzag, write_uvarint, zigzag


class Method(IntEnum):
    LAPLACE = 0
    ZSTD = 1
    XZ = 2


XZ_PRESET = 9 | lzma.PRESET_EXTREME
ZSTD_LEVEL = 19


def xz_compress(raw: bytes) -> bytes:
    """xz (LZMA2, preset 9 | extreme) of `raw`, the dictionary capped at the input size.

    A dictionary larger than the input cannot find more matches, so the output equals plain
    `lzma.compress(raw, preset=9 | PRESET_EXTREME)` up to the header's dictionary-size field;
    the cap only saves allocating preset 9's 64 MiB dictionary (~0.7 GB of match finder).
    """
    dict_size = max(1 << 12, 1 << max(len(raw) - 1, 1).bit_length())
    dict_size = min(dict_size, 64 << 20)
    filt = [{"id": lzma.FILTER_LZMA2, "preset": XZ_PRESET, "dict_size": dict_size}]
    return lzma.compress(raw, format=lzma.FORMAT_XZ, filters=filt)


# ---------------------------------------------------------------- varints and small ints
def read_uvarint(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    """Read an unsigned LEB128 varint at `pos`; return (value, new pos)."""
    return _read_uvarint(bytes(buf), pos, limit=(1 << 63) - 1, max_bytes=9, chunk="baseline")


def write_svarint(out: bytearray, value: int) -> None:
    write_uvarint(out, zigzag(int(value)))


def read_svarint(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    u, pos = read_uvarint(buf, pos)
    return unzigzag(u), pos


# ---------------------------------------------------------------- Laplace model fitting
_LN2 = np.log(2.0)


def _laplace_cdf(u: np.ndarray, scale: float) -> np.ndarray:
    return np.where(u < 0, 0.5 * np.exp(np.minimum(u, 0) / scale),
                    1 - 0.5 * np.exp(-np.maximum(u, 0) / scale))


def laplace_bits(x: np.ndarray, mean: float, scale: float) -> float:
    """Ideal code length in bits of ints `x` under a unit-bin quantized Laplace(mean, scale)."""
    vals, counts = np.unique(np.asarray(x, dtype=np.int64), return_counts=True)
    return _hist_bits(vals, counts, mean, scale)


def _hist_bits(vals: np.ndarray, counts: np.ndarray, mean: float, scale: float) -> float:
    z = vals.astype(np.float64) - mean
    p = _laplace_cdf(z + 0.5, scale) - _laplace_cdf(z - 0.5, scale)
    return float(-np.sum(counts * np.log2(np.maximum(p, 2.0**-24))))


def _histogram(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distinct values, counts) of ints `x`."""
    x = np.asarray(x, dtype=np.int64)
    lo, hi = int(x.min()), int(x.max())
    if hi - lo < 4 * x.size + 1024:
        c = np.bincount(x - lo)
        nz = np.nonzero(c)[0]
        return nz + lo, c[nz]
    return np.unique(x, return_counts=True)


def fit_laplace(x: np.ndarray) -> tuple[float, float]:
    """(mean, scale): integer median and a float16 scale minimising the code length of `x`.

    Starts from the two-sided-geometric MLE `theta = (sqrt(1 + m^2) - 1) / m`, `m` the mean
    absolute deviation, `scale = -1 / ln theta`, and keeps the best of three scales near it.
    """
    if x.size == 0:
        return 0.0, 1.0
    vals, counts = _histogram(x)
    cum = np.cumsum(counts)
    median = float(vals[np.searchsorted(cum, (cum[-1] + 1) // 2)])
    m = float(np.sum(counts * np.abs(vals - median)) / cum[-1])
    if m <= 1e-6:
        return median, 0.02
    theta = (math.sqrt(1 + m * m) - 1) / m
    b0 = -1.0 / math.log(theta) if theta > 1e-12 else 0.02
    best = (np.inf, b0)
    for f in (0.85, 1.0, 1.18):
        s = float(np.float16(min(max(b0 * f, 0.02), 65000.0)))
        bits = _hist_bits(vals, counts, median, s)
        if bits < best[0]:
            best = (bits, s)
    return median, best[1]


# ---------------------------------------------------------------- the three methods
_DTYPES: tuple[type[np.signedinteger], ...] = (np.int8, np.int16, np.int32)


def _narrow(x: np.ndarray) -> tuple[int, np.ndarray]:
    """(dtype code, array) in the narrowest signed dtype holding `x`: 0=int8, 1=int16, 2=int32."""
    if x.size == 0:
        return 0, x.astype(np.int8)
    lo, hi = int(x.min()), int(x.max())
    for code, dt in enumerate(_DTYPES):
        info = np.iinfo(np.dtype(dt))
        if info.min <= lo and hi <= info.max:
            return code, x.astype(dt)
    raise ValueError("integer out of int32 range")




LAPLACE_MAX_RANGE = 1 << 16
"""Wider vectors code `(x - lo) >> s` with the Laplace model and the low `s` bits uniformly."""


def _shift_for(rng: int) -> int:
    s = 0
    while (rng >> s) >= LAPLACE_MAX_RANGE:
        s += 1
    return s


def _pack_laplace(vectors: Sequence[np.ndarray]) -> bytes:
    out = bytearray()
    params: list[tuple[np.ndarray, np.ndarray | None, int, int, float, float] | None] = []
    for v in vectors:
        if v.size == 0:
            params.append(None)
            continue
        lo, hi = int(v.min()), int(v.max())
        write_svarint(out, lo)
        write_uvarint(out, hi - lo)
        if lo == hi:
            params.append(None)
            continue
        sh = _shift_for(hi - lo)
        y = v - lo
        low = (y & ((1 << sh) - 1)) if sh else None
        y = y >> sh
        mean, scale = fit_laplace(y)
        write_uvarint(out, int(mean))
        out += struct.pack("<e", scale)
        params.append((y, low, sh, (hi - lo) >> sh, mean, scale))
    coder = constriction.stream.stack.AnsCoder()
    for prm in reversed(params):
        if prm is None:
            continue
        y, low, sh, top, mean, scale = prm
        if low is not None:
            coder.encode_reverse(low.astype(np.int32),
                                 constriction.stream.model.Uniform(1 << sh))
        model = constriction.stream.model.QuantizedLaplace(0, top, mean, scale)
        coder.encode_reverse(y.astype(np.int32), model)
    words = coder.get_compressed()
    return bytes(out) + words.astype("<u4").tobytes()


def _unpack_laplace(buf: memoryview, lengths: Sequence[int]) -> list[np.ndarray]:
    pos = 0
    params: list[tuple[int, int, int, float, float] | int | None] = []
    for n in lengths:
        if n == 0:
            params.append(None)
            continue
        lo, pos = read_svarint(buf, pos)
        rng, pos = read_uvarint(buf, pos)
        if rng == 0:
            params.append(lo)
            continue
        mean, pos = read_uvarint(buf, pos)
        (scale,) = struct.unpack_from("<e", buf, pos)
        pos += 2
        sh = _shift_for(rng)
        params.append((lo, sh, rng >> sh, float(mean), float(scale)))
    words = np.frombuffer(bytes(buf[pos:]), dtype="<u4").astype(np.uint32)
    coder = constriction.stream.stack.AnsCoder(words)
    out = []
    for n, prm in zip(lengths, params, strict=True):
        if prm is None:
            out.append(np.zeros(0, dtype=np.int64))
        elif isinstance(prm, int):
            out.append(np.full(n, prm, dtype=np.int64))
        else:
            lo, sh, top, mu, b = prm
            model = constriction.stream.model.QuantizedLaplace(0, top, mu, b)
            y = coder.decode(model, n).astype(np.int64) << sh
            if sh:
                y |= coder.decode(constriction.stream.model.Uniform(1 << sh), n).astype(np.int64)
            out.append(y + lo)
    return out


def _pack_generic(vectors: Sequence[np.ndarray], method: Method) -> bytes:
    flat = np.concatenate([np.asarray(v, dtype=np.int64) for v in vectors]) if vectors else \
        np.zeros(0, dtype=np.int64)
    code, arr = _narrow(flat)
    raw = arr.astype(arr.dtype.newbyteorder("<")).tobytes()
    comp = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(raw) if method == Method.ZSTD \
        else xz_compress(raw)
    return bytes([code]) + comp


def _unpack_generic(buf: memoryview, lengths: Sequence[int], method: Method) -> list[np.ndarray]:
    dt = np.dtype(_DTYPES[buf[0]]).newbyteorder("<")
    body = bytes(buf[1:])
    total = int(sum(lengths))
    if method == Method.ZSTD:
        raw = zstandard.ZstdDecompressor().decompress(body, max_output_size=total * dt.itemsize)
    else:
        raw = lzma.decompress(body)
    flat = np.frombuffer(raw, dtype=dt).astype(np.int64)
    return np.split(flat, np.cumsum(lengths)[:-1]) if lengths else []


def pack_ints(vectors: Sequence[np.ndarray], methods: Sequence[Method] | None = None) -> bytes:
    """Smallest coding of `vectors` (1-D int arrays) among `methods` (default: all three)."""
    vecs = [np.asarray(v, dtype=np.int64).ravel() for v in vectors]
    best: bytes | None = None
    for m in methods if methods is not None else list(Method):
        body = _pack_laplace(vecs) if m == Method.LAPLACE else _pack_generic(vecs, m)
        cand = bytes([int(m)]) + body
        if best is None or len(cand) < len(best):
            best = cand
    assert best is not None
    return best


def unpack_ints(data: bytes | memoryview, lengths: Sequence[int]) -> list[np.ndarray]:
    """Inverse of `pack_ints` given the vector lengths."""
    buf = memoryview(data)
    m = Method(buf[0])
    if m == Method.LAPLACE:
        return _unpack_laplace(buf[1:], lengths)
    return _unpack_generic(buf[1:], lengths, m)


def method_of(data: bytes) -> str:
    """Name of the method a `pack_ints` result used."""
    return Method(data[0]).name.lower()
