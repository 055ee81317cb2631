"""Byte-level building blocks of the connectivity payload (see docs/format.md §7).

Varints, static frequency tables turned into exact 24-bit integer probabilities, one
range-coded section holding several i.i.d. symbol streams, exp-Golomb integers (bucket
symbol + raw bits) and the MSB-first raw-bit section. Every reader takes untrusted bytes and
raises `FormatError` with the byte offset within the payload.

The range-coded section is written by constriction's `RangeEncoder` and read by a numba
kernel implementing the decoder arithmetic of §7.2.3 (the same u64/u32/24-bit coder, so it
decodes constriction's output symbol for symbol without constriction's per-call cost).
"""

from __future__ import annotations

from collections.abc import Sequence

import constriction  # type: ignore[import-untyped]
import numpy as np

from codec.errors import FormatError
from codec.jit import kernel
from codec.varint import read_uvarint, write_uvarint

PRECISION = 24
"""Fixed-point precision of every categorical model: probabilities are integers / 2**24."""

MAX_FREQ = 4095
"""Largest transmitted frequency; the encoder scales its counts down to this."""

EG_ALPHABET = 40
"""Exp-Golomb bucket alphabet: bucket b carries b raw bits, so values below 2**40 - 1."""

CHUNK = "CONNECTIVITY"


def fail(msg: str, offset: int) -> FormatError:
    """A FormatError for the connectivity chunk at `offset` bytes into the payload."""
    return FormatError(msg, chunk=CHUNK, offset=offset)


# ---------------------------------------------------------------- varints


CORNERS_PER_BYTE = 1024
"""Density bound of the entropy-coded methods (ADJACENCY §7.3.1, TRAVERSAL §7.6): a decoder
rejects n_corners > CORNERS_PER_BYTE * len(payload), so its work follows the input's size."""


def read_envelope(
    payload: bytes, n_corners: int, method: str, n_counts: int
) -> tuple[list[int], int]:
    """The opening of an ADJACENCY or TRAVERSAL payload: the density bound, the method and
    flags bytes (flags 0), then `n_counts` varints (each <= n_corners); returns them and the
    offset after them. FormatError names `method` and the offset."""
    if n_corners > CORNERS_PER_BYTE * len(payload):
        raise fail(
            f"{n_corners} corners cannot come from a {len(payload)}-byte {method} payload", 0
        )
    if len(payload) < 2:
        raise fail(f"truncated {method} header", len(payload))
    if payload[1] != 0:
        raise fail(f"unknown {method} flags {payload[1]}", 1)
    pos = 2
    counts = []
    for _ in range(n_counts):
        n, pos = read_varint(payload, pos, n_corners)
        counts.append(n)
    return counts, pos


def write_varint(out: bytearray, value: int) -> None:
    """Append unsigned LEB128 `value` (7 bits per byte, low group first)."""
    write_uvarint(out, value)


def read_varint(buf: bytes, pos: int, limit: int = (1 << 63) - 1) -> tuple[int, int]:
    """Read an unsigned LEB128 of at most 9 bytes at `pos`; return (value, new pos)."""
    return read_uvarint(buf, pos, limit=limit, max_bytes=9, chunk=CHUNK)


# ---------------------------------------------------------------- frequency tables


def scale_counts(counts: np.ndarray) -> np.ndarray:
    """Frequencies to transmit: counts scaled so the largest is <= MAX_FREQ, zeros kept zero."""
    c = np.asarray(counts, dtype=np.int64)
    top = int(c.max()) if len(c) else 0
    if top <= MAX_FREQ:
        return c.copy()
    f = (c * MAX_FREQ + top - 1) // top  # ceil: every used symbol keeps frequency >= 1
    return np.where(c > 0, np.maximum(f, 1), 0)


def quantize(freqs: np.ndarray) -> np.ndarray:
    """Exact integer probabilities q (sum 2**24, every q >= 1) from frequencies (docs §2.2)."""
    f = np.asarray(freqs, dtype=np.int64)
    n = len(f)
    total = int(f.sum())
    free = (1 << PRECISION) - n
    q = 1 + (f * free) // total
    q[int(np.argmax(f))] += (1 << PRECISION) - int(q.sum())
    return q


def model_of(q: np.ndarray) -> constriction.stream.model.Categorical:
    """A constriction model that reproduces the integer probabilities `q` exactly.

    constriction's fast quantizer (perfect=False) gives symbol i the weight
    floor(S_{i+1} * s) - floor(S_i * s) + 1 where S are the running sums of the float inputs
    and s = (2**24 - n) / sum. Passing p_i = q_i - 1 makes sum = 2**24 - n, s = 1 and all
    sums exact integers below 2**24, so the weights are exactly q.
    """
    return constriction.stream.model.Categorical((q - 1).astype(np.float64), perfect=False)


def write_table(out: bytearray, freqs: np.ndarray) -> None:
    """Sparse table: varint K, then K pairs (varint index gap, varint frequency >= 1)."""
    nz = np.flatnonzero(freqs)
    write_varint(out, len(nz))
    prev = -1
    for i in nz.tolist():
        write_varint(out, i - prev - 1)
        write_varint(out, int(freqs[i]))
        prev = i


def read_table(buf: bytes, pos: int, alphabet: int) -> tuple[np.ndarray | None, int]:
    """Read a sparse table over `alphabet` symbols; None when it is empty (K = 0)."""
    start = pos
    k, pos = read_varint(buf, pos, alphabet)
    if k == 0:
        return None, pos
    freqs = np.zeros(alphabet, dtype=np.int64)
    idx = -1
    for _ in range(k):
        at = pos
        gap, pos = read_varint(buf, pos, alphabet)
        idx += gap + 1
        if idx >= alphabet:
            raise fail(f"frequency table index {idx} outside alphabet {alphabet}", at)
        at = pos
        f, pos = read_varint(buf, pos, MAX_FREQ)
        if f == 0:
            raise fail("zero frequency in a sparse table", at)
        freqs[idx] = f
    del start
    return freqs, pos


# ---------------------------------------------------------------- exp-Golomb split / merge


@kernel
def _eg_buckets(x: np.ndarray, b: np.ndarray) -> None:
    """b[i] = floor(log2(x[i])) for x `(n,)` int64 >= 1, exactly (integer bit length - 1)."""
    for i in range(len(x)):
        v = x[i] >> 1
        n = 0
        while v:
            v >>= 1
            n += 1
        b[i] = n


def eg_split(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Non-negative ints `(n,)` -> (bucket b = floor(log2(x + 1)), raw payload x + 1 - 2**b,
    width b), each `(n,)` int64."""
    x = np.ascontiguousarray(values, dtype=np.int64) + 1
    if len(x) and (int(x.max()) >= (1 << (EG_ALPHABET - 1)) or int(x.min()) < 1):
        raise ValueError("value outside the exp-Golomb alphabet")
    b = np.empty(len(x), dtype=np.int64)
    _eg_buckets(x, b)
    return b, x - np.left_shift(1, b), b


def eg_merge(buckets: np.ndarray, raw: np.ndarray) -> np.ndarray:
    """Inverse of eg_split: 2**b - 1 + raw."""
    return np.left_shift(1, buckets) - 1 + raw


def zigzag(d: np.ndarray) -> np.ndarray:
    """Signed -> unsigned: 0, -1, 1, -2, ... -> 0, 1, 2, 3, ..."""
    d = np.asarray(d, dtype=np.int64)
    return np.where(d >= 0, 2 * d, -2 * d - 1)


def unzigzag(z: np.ndarray) -> np.ndarray:
    """Inverse of zigzag."""
    z = np.asarray(z, dtype=np.int64)
    return np.where(z & 1, -(z >> 1) - 1, z >> 1)


# ---------------------------------------------------------------- raw bits (MSB first)


@kernel
def _write_bits(values: np.ndarray, widths: np.ndarray, out: np.ndarray) -> None:
    """Write value i's widths[i] (<= 56) low bits, MSB first, into `out` (uint8, sized for
    all bits), bytes in order; a last partial byte is zero-padded."""
    acc = 0  # the pending nacc < 8 bits
    nacc = 0
    pos = 0
    for i in range(len(values)):
        w = widths[i]
        acc = (acc << w) | (values[i] & ((1 << w) - 1))
        nacc += w
        while nacc >= 8:
            nacc -= 8
            out[pos] = (acc >> nacc) & 0xFF
            pos += 1
        acc &= (1 << nacc) - 1
    if nacc:
        out[pos] = (acc << (8 - nacc)) & 0xFF


def pack_bits(values: np.ndarray, widths: np.ndarray) -> bytes:
    """Concatenate each value's `width` (0..56) low bits, most significant first, zero-padded
    bytes. values, widths: `(n,)` ints."""
    w = np.ascontiguousarray(widths, dtype=np.int64)
    if len(w) and not 0 <= int(w.min()) <= int(w.max()) <= 56:
        raise ValueError("bit widths must lie in [0, 56]")
    out = np.zeros((int(w.sum()) + 7) // 8, dtype=np.uint8)
    _write_bits(np.ascontiguousarray(values, dtype=np.int64), w, out)
    return out.tobytes()


@kernel
def _read_bits(data: np.ndarray, bit: int, widths: np.ndarray, out: np.ndarray) -> int:
    """Read value i of `widths[i]` (<= 56) bits MSB first from `data` (uint8) at bit `bit`
    into `out[i]`. The caller checks that `bit + sum(widths)` bits exist; returns the bit
    position after."""
    pos = bit >> 3
    nacc = 8 - (bit & 7)  # unread bits of data[pos - 1] held in acc
    acc = 0
    if bit & 7:
        acc = data[pos] & ((1 << nacc) - 1)
        pos += 1
    else:
        nacc = 0
    for i in range(len(widths)):
        w = widths[i]
        while nacc < w:
            acc = (acc << 8) | data[pos]
            pos += 1
            nacc += 8
        nacc -= w
        out[i] = acc >> nacc
        acc &= (1 << nacc) - 1
        bit += w
    return bit


class BitReader:
    """Sequential reader of the raw-bit section `buf[pos:]` (MSB first, groups of widths)."""

    def __init__(self, buf: bytes, pos: int):
        self.pos = pos
        self.data = np.frombuffer(buf, dtype=np.uint8, offset=pos)
        self.nbytes = len(self.data)
        self.used = 0

    def read(self, widths: np.ndarray) -> np.ndarray:
        """`(n,)` int64: the next n = len(widths) values, value i taking widths[i] (0..56) bits."""
        w = np.ascontiguousarray(widths, dtype=np.int64)
        out = np.zeros(len(w), dtype=np.int64)
        total = int(w.sum())
        if total == 0:
            return out
        if not 0 <= int(w.min()) <= int(w.max()) <= 56:
            raise ValueError("bit widths must lie in [0, 56]")
        if self.used + total > 8 * self.nbytes:
            raise fail("raw-bit section is truncated", self.pos + self.nbytes)
        self.used = _read_bits(self.data, self.used, w, out)
        return out

    def finish(self) -> None:
        """Check the section is exactly ceil(used / 8) bytes with zero padding."""
        need = (self.used + 7) // 8
        if self.nbytes != need:
            raise fail(f"raw-bit section has {self.nbytes} bytes, expected {need}", self.pos)
        if self.used % 8 and int(self.data[need - 1]) & ((1 << (8 - self.used % 8)) - 1):
            raise fail("non-zero padding bits in the raw-bit section", self.pos + need - 1)


# ---------------------------------------------------------------- range-coded section


def range_encode(
    streams: Sequence[tuple[np.ndarray, np.ndarray | None]],
    adaptive: tuple[np.ndarray, np.ndarray] | None = None,
) -> bytes:
    """Encode each (symbols, integer probabilities q) in order into one range-coded section,
    then, if given, `adaptive` = (symbols `(n,)`, q - 1 of each symbol's own model `(n, m)`
    float64, exact integers as in `model_of`)."""
    enc = constriction.stream.queue.RangeEncoder()
    for symbols, q in streams:
        if len(symbols):
            assert q is not None
            enc.encode(np.asarray(symbols, dtype=np.int32), model_of(q))
    if adaptive is not None and len(adaptive[0]):
        family = constriction.stream.model.Categorical(perfect=False)
        enc.encode(np.asarray(adaptive[0], dtype=np.int32), family, adaptive[1])
    words = enc.get_compressed()
    return np.asarray(words, dtype="<u4").tobytes()


_U24 = np.uint64(PRECISION)
_U32 = np.uint64(32)
_ONE24 = np.uint64(1 << PRECISION)
_ONE32 = np.uint64(1 << 32)


@kernel
def _range_decode(
    words: np.ndarray, state: np.ndarray, cdf: np.ndarray, count: int, out: np.ndarray
) -> int:
    """Decode `count` symbols into `out` (docs §7.2.3), updating `state` in place.

    words: `(W,)` uint32, the section; state: `(4,)` uint64 = point, lower, range, index of
    the next word (words past the end read as 0; the index still counts them); cdf:
    `(n + 1,)` uint64, increasing, cdf[0] = 0, cdf[n] = 2**24; out: `(>= count,)` int64.
    Returns the number of symbols decoded: less than `count` only when the data is invalid
    (quantile >= 2**24).
    """
    point, lower, rng, nxt = state[0], state[1], state[2], state[3]
    nwords = np.uint64(len(words))
    n = len(cdf) - 1
    done = 0
    while done < count:
        scale = rng >> _U24
        quantile = (point - lower) // scale
        if quantile >= _ONE24:
            break
        lo = 0
        hi = n
        while hi - lo > 1:  # cdf[lo] <= quantile < cdf[hi]
            mid = (lo + hi) >> 1
            if cdf[mid] <= quantile:
                lo = mid
            else:
                hi = mid
        out[done] = lo
        done += 1
        lower = lower + scale * cdf[lo]
        rng = scale * (cdf[lo + 1] - cdf[lo])
        if rng < _ONE32:
            lower = lower << _U32
            rng = rng << _U32
            point = point << _U32
            if nxt < nwords:
                point = point | np.uint64(words[nxt])
            nxt += np.uint64(1)  # counts renormalizations past the end too (§7.6.3 checks it)
    state[0], state[1], state[2], state[3] = point, lower, rng, nxt
    return done


decode_symbols = _range_decode
"""The decoding kernel, for kernels that decode symbol by symbol with changing models."""


class RangeDecoder:
    """Decoder state over one range-coded section (docs §7.2.3)."""

    def __init__(self, words: np.ndarray):
        self.words = np.ascontiguousarray(words, dtype=np.uint32)
        w = [int(x) for x in self.words[:2]] + [0, 0]
        self.state = np.array([(w[0] << 32) | w[1], 0, (1 << 64) - 1, 2], dtype=np.uint64)


def range_decoder(buf: bytes, pos: int, nbytes: int) -> RangeDecoder:
    """A decoder over the little-endian u32 words `buf[pos:pos + nbytes]`."""
    if nbytes % 4:
        raise fail(f"range-coded section length {nbytes} is not a multiple of 4", pos)
    if pos + nbytes > len(buf):
        raise fail("range-coded section runs past the end of the payload", pos)
    return RangeDecoder(np.frombuffer(buf, dtype="<u4", count=nbytes // 4, offset=pos))


def range_decode(dec: RangeDecoder, q: np.ndarray | None, count: int, pos: int) -> np.ndarray:
    """`(count,)` int64: the next `count` i.i.d. symbols with integer probabilities `q`."""
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    if q is None:
        raise fail(f"{count} symbols to decode but the frequency table is empty", pos)
    cdf = np.zeros(len(q) + 1, dtype=np.uint64)
    cdf[1:] = np.cumsum(q)
    out = np.empty(count, dtype=np.int64)
    if _range_decode(dec.words, dec.state, cdf, count, out) < count:
        raise fail("invalid range-coded data (quantile outside the model)", pos)
    return out
