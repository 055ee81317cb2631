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
from codec.stencils import Stencils
from codec.varint import read_uvarint, unzigzag, write_uvarint, zigzag

MAX_SYMBOL = 20
"""Residuals in [-MAX_SYMBOL, MAX_SYMBOL] are coded directly; others escape."""

ALPHABET = 2 * MAX_SYMBOL + 2
"""Symbol indices: r + MAX_SYMBOL for |r| <= MAX_SYMBOL, then the escape symbol."""

ESCAPE = ALPHABET - 1

CONTEXT_THRESHOLDS = np.array([1, 5, 9, 13, 21, 33, 49, 73, 105, 161, 257, 481], dtype=np.int64)
"""Context of a predicted symbol: 1 + number of thresholds <= floor(16 * sum|r| / terms)."""

CONTEXTS = len(CONTEXT_THRESHOLDS) + 2
"""Context 0 is for symbols without any term to look at."""

ACTIVITY_THRESHOLDS = np.array([2, 6, 16, 40, 96], dtype=np.int64)
"""Parent activity class: number of thresholds <= floor(16 * sum_fields |r| / fields) of the
same vertex and coordinate in the previous (coarser) chunk."""

ACTIVITY_CLASSES = len(ACTIVITY_THRESHOLDS) + 1

MODELS = CONTEXTS * ACTIVITY_CLASSES
"""Models per chunk: (activity class, neighbour context); the coordinates share them."""

COUNT_STEP = 64
"""Each coded symbol adds COUNT_STEP to its model's count."""

PRIOR_DECAY = np.array(
    [128, 23, 40, 78, 104, 132, 161, 184, 203, 217, 229, 238, 245, 250], dtype=np.int64
)
"""Per neighbour context, the prior's ratio between the counts of |r| and |r| + 1, in 1/256."""

PRIOR_WEIGHT = 8 * COUNT_STEP
"""Total prior count of a model (worth 8 coded symbols)."""


def _prior_table() -> np.ndarray:
    """`(CONTEXTS, ALPHABET)` int64 prior counts: two-sided geometric shapes, integers only."""
    out = np.zeros((CONTEXTS, ALPHABET), dtype=np.int64)
    for ctx, num in enumerate(PRIOR_DECAY.tolist()):
        mag = [1 << 20]
        for _ in range(MAX_SYMBOL + 1):
            mag.append(mag[-1] * num // 256)
        shape = [mag[abs(s)] for s in range(-MAX_SYMBOL, MAX_SYMBOL + 1)]
        shape.append(mag[MAX_SYMBOL + 1] * 256 // (256 - num))  # the escape's tail mass
        total = sum(shape)
        out[ctx] = [max(1, x * PRIOR_WEIGHT // total) for x in shape]
    return out


PRIOR = _prior_table()
"""Initial counts of the models of each neighbour context."""

PRECISION = 24
"""Probabilities are integers summing to 2^PRECISION (constriction's range coder precision)."""

MAX_ESCAPE = 1 << 46
"""Largest escaped residual magnitude (quantization indices stay below 2^40, and a prediction
residual below four times that)."""

_FAMILY = constriction.stream.model.Categorical(perfect=False)


_CONTEXT_OF_LEVEL = 1 + np.searchsorted(
    CONTEXT_THRESHOLDS, np.arange(int(CONTEXT_THRESHOLDS[-1]) + 1), side="right"
)
"""Lookup table level -> context (levels beyond the last threshold map to the last entry)."""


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
    ctx = _CONTEXT_OF_LEVEL[np.minimum(level, len(_CONTEXT_OF_LEVEL) - 1)]
    return np.where(cnt > 0, ctx, 0)


def parent_activity(previous: np.ndarray | None, n_rows: int) -> np.ndarray:
    """`(V, 3)` activity classes from the previous chunk's `(V, 3K)` residuals (0 if none)."""
    if previous is None or previous.shape[1] == 0:
        return np.zeros((n_rows, 3), dtype=np.int64)
    k = previous.shape[1] // 3
    total = np.abs(previous).reshape(n_rows, k, 3).sum(axis=1)
    level = (16 * total) // k
    return np.searchsorted(ACTIVITY_THRESHOLDS, level, side="right").astype(np.int64)


def initial_counts(n_chunks: int) -> np.ndarray:
    """`(n_chunks * MODELS, ALPHABET)` int64 starting counts of every model."""
    return PRIOR[np.arange(n_chunks * MODELS) % CONTEXTS]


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
    return (q - 1).astype(np.float32)


def _model_ids(ctx: np.ndarray, activity: np.ndarray) -> np.ndarray:
    """Model of each symbol: activity class of its vertex and coordinate, neighbour context."""
    coord = np.arange(ctx.shape[1]) % 3
    return activity[:, coord] * CONTEXTS + ctx


def _rows(counts: np.ndarray, models: np.ndarray) -> np.ndarray:
    """Per-symbol probability rows for the models used in one layer."""
    used, inverse = np.unique(models, return_inverse=True)
    return probability_tables(counts[used])[inverse]


def _zigzag_varints(values: np.ndarray) -> bytes:
    out = bytearray()
    for v in values.tolist():
        write_uvarint(out, zigzag(v))
    return bytes(out)


class _EscapeReader:
    """Sequential reader of the zig-zag varint side stream."""

    def __init__(self, data: bytes, where: str):
        self.data = data
        self.pos = 0
        self.where = where

    def take(self, count: int) -> np.ndarray:
        values = np.empty(count, dtype=np.int64)
        pos = self.pos
        for i in range(count):
            z, pos = read_uvarint(
                self.data, pos, limit=2 * MAX_ESCAPE, max_bytes=8, chunk=self.where
            )
            values[i] = unzigzag(z)
        self.pos = pos
        return values

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise FormatError(f"{len(self.data) - self.pos} unused escape bytes in {self.where}")


def _pack(words: np.ndarray, escapes: list[np.ndarray]) -> bytes:
    esc_bytes = _zigzag_varints(np.concatenate(escapes)) if escapes else b""
    w = words.astype("<u4")
    return b"".join(
        [struct.pack("<I", len(w)), w.tobytes(), struct.pack("<I", len(esc_bytes)), esc_bytes]
    )


def _unpack(payload: bytes, where: str) -> tuple[np.ndarray, bytes]:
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
    return words, esc_data


def _offsets(n_cols: list[int]) -> list[int]:
    out = [0]
    for c in n_cols:
        out.append(out[-1] + c)
    return out


def encode_chunks(
    residuals: list[np.ndarray], st: Stencils, activity: np.ndarray | None = None
) -> list[bytes]:
    """Entropy-code consecutive chunks' `(V, C_b)` int64 residuals (rows in processing order).

    Chunk b's parent activity comes from chunk b-1 (`activity` for chunk 0, default 0). The
    chunks are coded in one pass over the layers; each gets its own range coder and models.
    """
    n_rows = st.vertices
    for r in residuals:
        if r.shape[0] != n_rows:
            raise ValueError("residual rows do not match the stencils")
    n_cols = [r.shape[1] for r in residuals]
    if not residuals:
        return []
    offs = _offsets(n_cols)
    r_all = np.concatenate(residuals, axis=1)
    a_all = np.abs(r_all)
    if a_all.size and int(a_all.max()) > MAX_ESCAPE:
        raise ValueError(f"residual magnitude above {MAX_ESCAPE} cannot be coded")
    sym_all = np.where(a_all <= MAX_SYMBOL, r_all + MAX_SYMBOL, ESCAPE)
    acts = [parent_activity(None, n_rows) if activity is None else activity]
    acts += [parent_activity(r, n_rows) for r in residuals[:-1]]
    n_chunks = len(residuals)
    counts = initial_counts(n_chunks)
    encoders = [constriction.stream.queue.RangeEncoder() for _ in residuals]
    escapes: list[list[np.ndarray]] = [[] for _ in residuals]
    ls = st.layer_start
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        if i1 == i0 or r_all.shape[1] == 0:
            continue
        ctx = _contexts(a_all, st, i0, i1)  # per layer: bounded memory
        models = np.concatenate(
            [
                b * MODELS + _model_ids(ctx[:, offs[b] : offs[b + 1]], acts[b][i0:i1])
                for b in range(n_chunks)
            ],
            axis=1,
        )
        sym = sym_all[i0:i1]
        used, inverse = np.unique(models, return_inverse=True)
        probs = probability_tables(counts[used])
        inverse = inverse.reshape(models.shape)
        for b in range(n_chunks):
            c0, c1 = offs[b], offs[b + 1]
            if c0 == c1:
                continue
            sb = sym[:, c0:c1].ravel()
            encoders[b].encode(sb.astype(np.int32), _FAMILY, probs[inverse[:, c0:c1].ravel()])
            esc = sb == ESCAPE
            if esc.any():
                escapes[b].append(r_all[i0:i1, c0:c1].ravel()[esc])
        counts += COUNT_STEP * np.bincount(
            (models * ALPHABET + sym).ravel(), minlength=n_chunks * MODELS * ALPHABET
        ).reshape(n_chunks * MODELS, ALPHABET)
    return [_pack(e.get_compressed(), esc) for e, esc in zip(encoders, escapes, strict=True)]


def decode_chunks(
    payloads: list[bytes],
    st: Stencils,
    n_cols: list[int],
    activity: np.ndarray | None = None,
    where: list[str] | None = None,
) -> list[np.ndarray]:
    """Inverse of `encode_chunks`; raises FormatError on malformed payloads."""
    names = where if where is not None else [f"chunk {b}" for b in range(len(payloads))]
    unpacked = [_unpack(p, w) for p, w in zip(payloads, names, strict=True)]
    n_rows = st.vertices
    n_chunks = len(payloads)
    offs = _offsets(n_cols)
    r_all = np.zeros((n_rows, offs[-1]), dtype=np.int64)
    a_all = np.zeros((n_rows, offs[-1]), dtype=np.int64)
    act0 = parent_activity(None, n_rows) if activity is None else activity
    counts = initial_counts(n_chunks)
    decoders = [constriction.stream.queue.RangeDecoder(w) for w, _ in unpacked]
    escapes = [_EscapeReader(e, w) for (_, e), w in zip(unpacked, names, strict=True)]
    ls = st.layer_start
    probs = probability_tables(counts)
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        if i1 == i0 or offs[-1] == 0:
            continue
        ctx = _contexts(a_all, st, i0, i1)
        keys = []
        for b in range(n_chunks):
            c0, c1 = offs[b], offs[b + 1]
            if c0 == c1:
                continue
            if b == 0:
                act = act0[i0:i1]
            else:
                act = parent_activity(r_all[i0:i1, offs[b - 1] : c0], i1 - i0)
            models = b * MODELS + _model_ids(ctx[:, c0:c1], act)
            try:
                sym = decoders[b].decode(_FAMILY, probs[models.ravel()]).astype(np.int64)
            except (KeyboardInterrupt, SystemExit):
                raise
            except BaseException as exc:  # constriction raises on invalid data
                raise FormatError(f"invalid range-coded data in {names[b]}: {exc}") from None
            keys.append(models.ravel() * ALPHABET + sym)
            block = sym - MAX_SYMBOL
            esc = np.flatnonzero(sym == ESCAPE)
            if len(esc):
                block[esc] = escapes[b].take(len(esc))
            block = block.reshape(i1 - i0, c1 - c0)
            r_all[i0:i1, c0:c1] = block
            a_all[i0:i1, c0:c1] = np.abs(block)
        if keys:
            all_keys = np.concatenate(keys)
            counts += COUNT_STEP * np.bincount(
                all_keys, minlength=n_chunks * MODELS * ALPHABET
            ).reshape(n_chunks * MODELS, ALPHABET)
            changed = np.flatnonzero(np.bincount(all_keys // ALPHABET, minlength=len(probs)))
            probs[changed] = probability_tables(counts[changed])
    for e in escapes:
        e.finish()
    return [r_all[:, offs[b] : offs[b + 1]] for b in range(n_chunks)]


def encode_residuals(
    residuals: np.ndarray, st: Stencils, activity: np.ndarray | None = None
) -> bytes:
    """Entropy-code one chunk's `(V, C)` int64 residuals (rows in processing order).

    activity: `(V, 3)` parent activity classes (`parent_activity` of the previous chunk).
    """
    return encode_chunks([residuals], st, activity)[0]


def decode_residuals(
    payload: bytes,
    st: Stencils,
    n_cols: int,
    activity: np.ndarray | None = None,
    where: str = "",
) -> np.ndarray:
    """Inverse of `encode_residuals`; raises FormatError on malformed payloads."""
    return decode_chunks([payload], st, [n_cols], activity, [where])[0]
