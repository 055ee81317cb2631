"""Context-adaptive range coding of prediction residuals (constriction's range coder).

Residuals are `(V, C)` int64 rows in the stencils' processing order, columns = fields x 3
coordinates (column j is coordinate j % 3). Symbols are coded layer by layer, rows then columns
in C order. Each symbol's model is chosen by its coordinate and a context: the mean magnitude
of the residuals of the rows it was predicted from (same column, earlier layers, so the decoder
knows them). Each model is adaptive: a fixed prior plus the counts of all symbols coded with it
in earlier layers of the same chunk. Residuals beyond +-MAX_SYMBOL are coded as an escape symbol
and their value as a zig-zag LEB128 varint in a side stream. The payload is

    u32 n_words | n_words x u32 range-coder words | u32 n_bytes | n_bytes escape varints

all little-endian (docs/format.md gives the exact model arithmetic).
"""

from __future__ import annotations

import struct

import constriction
import numpy as np

from codec.errors import FormatError
from codec.prediction import Stencils

MAX_SYMBOL = 20
"""Residuals in [-MAX_SYMBOL, MAX_SYMBOL] are coded directly; others escape."""

ALPHABET = 2 * MAX_SYMBOL + 2
"""Symbol indices: r + MAX_SYMBOL for |r| <= MAX_SYMBOL, then the escape symbol."""

ESCAPE = ALPHABET - 1

CONTEXT_THRESHOLDS = np.array([1, 5, 9, 13, 21, 33, 49, 73, 105, 161, 257, 481], dtype=np.int64)
"""Context of a predicted symbol: 1 + number of thresholds <= floor(16 * sum|r| / terms)."""

CONTEXTS = len(CONTEXT_THRESHOLDS) + 2
"""Context 0 is for symbols without any term to look at."""

ACTIVITY_THRESHOLDS = np.array([4, 16, 48], dtype=np.int64)
"""Parent activity class: number of thresholds <= floor(16 * sum_fields |r| / fields) of the
same vertex and coordinate in the previous (coarser) chunk."""

ACTIVITY_CLASSES = len(ACTIVITY_THRESHOLDS) + 1

MODELS = 3 * CONTEXTS * ACTIVITY_CLASSES

PRIOR = np.array(
    [max(1, 32 >> abs(s)) for s in range(-MAX_SYMBOL, MAX_SYMBOL + 1)] + [1], dtype=np.int64
)
"""Initial counts of every model; each coded symbol then adds COUNT_STEP to its own."""

COUNT_STEP = 64

PRECISION = 24
"""Probabilities are integers summing to 2^PRECISION (constriction's range coder precision)."""

MAX_ESCAPE = 1 << 40
"""Largest escaped residual magnitude a decoder accepts."""

_FAMILY = constriction.stream.model.Categorical(perfect=False)


def _contexts(abs_rows: np.ndarray, st: Stencils, i0: int, i1: int) -> np.ndarray:
    """Context of every symbol of rows i0..i1, from |residuals| of their term rows."""
    t0, t1 = int(st.term_ptr[i0]), int(st.term_ptr[i1])
    gathered = abs_rows[st.term_row[t0:t1]]
    csum = np.zeros((t1 - t0 + 1, abs_rows.shape[1]), dtype=np.int64)
    np.cumsum(gathered, axis=0, out=csum[1:])
    ptr = st.term_ptr[i0 : i1 + 1] - t0
    total = csum[ptr[1:]] - csum[ptr[:-1]]
    cnt = np.diff(ptr)[:, None]
    level = (16 * total) // np.maximum(cnt, 1)
    ctx = 1 + np.searchsorted(CONTEXT_THRESHOLDS, level, side="right")
    return np.where(cnt > 0, ctx, 0)


def parent_activity(previous: np.ndarray | None, n_rows: int) -> np.ndarray:
    """`(V, 3)` activity classes from the previous chunk's `(V, 3K)` residuals (0 if none)."""
    if previous is None or previous.shape[1] == 0:
        return np.zeros((n_rows, 3), dtype=np.int64)
    k = previous.shape[1] // 3
    total = np.abs(previous).reshape(n_rows, k, 3).sum(axis=1)
    level = (16 * total) // k
    return np.searchsorted(ACTIVITY_THRESHOLDS, level, side="right").astype(np.int64)


def probability_tables(counts: np.ndarray) -> np.ndarray:
    """Exact integer probabilities q (each >= 1, rows summing to 2^24) from `(M, A)` counts.

    q = 1 + floor(c * (2^24 - A) / sum(c)); the rounding remainder goes to the first largest
    count. Returned as float64 `q - 1`: constriction's fast quantizer (perfect=False) then
    reproduces q exactly (its scale factor is exactly 1, see docs/format.md).
    """
    width = counts.shape[1]
    free = (1 << PRECISION) - width
    total = counts.sum(axis=1, keepdims=True)
    q = 1 + (counts * free) // total
    top = np.argmax(counts, axis=1)
    q[np.arange(len(q)), top] += (1 << PRECISION) - q.sum(axis=1)
    return (q - 1).astype(np.float64)


def _model_ids(ctx: np.ndarray, activity: np.ndarray) -> np.ndarray:
    """Model of each symbol: (coordinate, activity class, neighbour context)."""
    coord = np.arange(ctx.shape[1]) % 3
    act = activity[:, coord]  # (rows, C)
    return (coord[None, :] * ACTIVITY_CLASSES + act) * CONTEXTS + ctx


def _rows(counts: np.ndarray, models: np.ndarray) -> np.ndarray:
    """Per-symbol probability rows for the models used in one layer."""
    used, inverse = np.unique(models, return_inverse=True)
    return probability_tables(counts[used])[inverse]


def _zigzag_varints(values: np.ndarray) -> bytes:
    out = bytearray()
    for v in values.tolist():
        z = (v << 1) ^ (v >> 63)
        while True:
            byte = z & 0x7F
            z >>= 7
            if z:
                out.append(byte | 0x80)
            else:
                out.append(byte)
                break
    return bytes(out)


class _EscapeReader:
    """Sequential reader of the zig-zag varint side stream."""

    def __init__(self, data: bytes, where: str):
        self.data = data
        self.pos = 0
        self.where = where

    def take(self, count: int) -> np.ndarray:
        values = np.empty(count, dtype=np.int64)
        data, pos = self.data, self.pos
        for i in range(count):
            z = 0
            shift = 0
            while True:
                if pos >= len(data):
                    raise FormatError(f"escape stream truncated in {self.where}")
                b = data[pos]
                pos += 1
                z |= (b & 0x7F) << shift
                shift += 7
                if not b & 0x80:
                    break
                if shift > 42:
                    raise FormatError(f"escape value too long in {self.where}")
            v = (z >> 1) ^ -(z & 1)
            if abs(v) > MAX_ESCAPE:
                raise FormatError(f"escape value out of range in {self.where}")
            values[i] = v
        self.pos = pos
        return values

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise FormatError(f"{len(self.data) - self.pos} unused escape bytes in {self.where}")


def encode_residuals(
    residuals: np.ndarray, st: Stencils, activity: np.ndarray | None = None
) -> bytes:
    """Entropy-code `(V, C)` int64 residuals (rows in processing order).

    activity: `(V, 3)` parent activity classes (`parent_activity` of the previous chunk).
    """
    n_rows, n_cols = residuals.shape
    if n_rows != st.vertices:
        raise ValueError("residual rows do not match the stencils")
    act = parent_activity(None, n_rows) if activity is None else activity
    abs_rows = np.abs(residuals)
    sym_all = np.where(abs_rows <= MAX_SYMBOL, residuals + MAX_SYMBOL, ESCAPE)
    counts = np.tile(PRIOR, (MODELS, 1))
    encoder = constriction.stream.queue.RangeEncoder()
    escapes: list[np.ndarray] = []
    ls = st.layer_start
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        if i1 == i0 or n_cols == 0:
            continue
        models = _model_ids(_contexts(abs_rows, st, i0, i1), act[i0:i1]).ravel()
        sym = sym_all[i0:i1].ravel()
        encoder.encode(sym.astype(np.int32), _FAMILY, _rows(counts, models))
        counts += COUNT_STEP * np.bincount(
            models * ALPHABET + sym, minlength=MODELS * ALPHABET
        ).reshape(MODELS, ALPHABET)
        esc = sym == ESCAPE
        if esc.any():
            escapes.append(residuals[i0:i1].ravel()[esc])
    words = encoder.get_compressed().astype("<u4")
    esc_bytes = _zigzag_varints(np.concatenate(escapes)) if escapes else b""
    return b"".join(
        [
            struct.pack("<I", len(words)),
            words.tobytes(),
            struct.pack("<I", len(esc_bytes)),
            esc_bytes,
        ]
    )


def decode_residuals(
    payload: bytes,
    st: Stencils,
    n_cols: int,
    activity: np.ndarray | None = None,
    where: str = "",
) -> np.ndarray:
    """Inverse of `encode_residuals`; raises FormatError on malformed payloads."""
    if len(payload) < 4:
        raise FormatError(f"residual stream truncated in {where}")
    (n_words,) = struct.unpack_from("<I", payload, 0)
    end_words = 4 + 4 * n_words
    if end_words + 4 > len(payload):
        raise FormatError(f"range-coder word count {n_words} exceeds the payload in {where}")
    words = np.frombuffer(payload, dtype="<u4", count=n_words, offset=4).astype(np.uint32)
    (n_esc,) = struct.unpack_from("<I", payload, end_words)
    esc_data = payload[end_words + 4 :]
    if n_esc != len(esc_data):
        raise FormatError(
            f"escape stream length {n_esc} does not match the {len(esc_data)} bytes left in {where}"
        )
    n_rows = st.vertices
    act = parent_activity(None, n_rows) if activity is None else activity
    residuals = np.zeros((n_rows, n_cols), dtype=np.int64)
    abs_rows = np.zeros((n_rows, n_cols), dtype=np.int64)
    counts = np.tile(PRIOR, (MODELS, 1))
    decoder = constriction.stream.queue.RangeDecoder(words)
    escapes = _EscapeReader(esc_data, where)
    ls = st.layer_start
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        if i1 == i0 or n_cols == 0:
            continue
        models = _model_ids(_contexts(abs_rows, st, i0, i1), act[i0:i1]).ravel()
        try:
            sym = decoder.decode(_FAMILY, _rows(counts, models)).astype(np.int64)
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # constriction raises on invalid data
            raise FormatError(f"invalid range-coded data in {where}: {exc}") from None
        counts += COUNT_STEP * np.bincount(
            models * ALPHABET + sym, minlength=MODELS * ALPHABET
        ).reshape(MODELS, ALPHABET)
        block = sym - MAX_SYMBOL
        esc = np.flatnonzero(sym == ESCAPE)
        if len(esc):
            block[esc] = escapes.take(len(esc))
        residuals[i0:i1] = block.reshape(i1 - i0, n_cols)
        abs_rows[i0:i1] = np.abs(residuals[i0:i1])
    escapes.finish()
    return residuals
