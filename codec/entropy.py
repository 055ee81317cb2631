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
from codec.jit import kernel
from codec.stencils import Stencils
from codec.varint import zigzag_varints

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
    count (the coder's own arithmetic, `_fill_cdf`). Returned as float32 `q - 1`:
    constriction's fast quantizer (perfect=False) then reproduces q exactly (its scale factor
    is exactly 1, see docs/format.md).
    """
    c = np.ascontiguousarray(counts, dtype=np.int64)
    cdf = np.zeros((c.shape[0], c.shape[1] + 1), dtype=np.int64)
    for m in range(c.shape[0]):
        _fill_cdf(c, m, cdf)
    return (np.diff(cdf, axis=1) - 1).astype(np.float32)


def _pack(words: np.ndarray, escapes: list[np.ndarray]) -> bytes:
    esc_bytes = zigzag_varints(np.concatenate(escapes)) if escapes else b""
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


@kernel
def _model_kernel(
    vals: np.ndarray,
    sym: np.ndarray,
    layer_start: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    offs: np.ndarray,
    act0: np.ndarray,
    counts: np.ndarray,
    ctx_lut: np.ndarray,
    act_thresholds: np.ndarray,
    want_rows: bool,
    row_ids: np.ndarray,
    tables: np.ndarray,
    bits: np.ndarray,
) -> int:
    """The encoder's side of `_decode_kernel`: the model of every symbol of `sym` `(V, C)`
    (symbol indices of residuals `vals`), layer by layer with the same adaptation.

    bits[b]: ideal code length of chunk b (sum of -log2 q / 2^24). With want_rows, row_ids[i, j]
    is the row of `tables` (q - 1 as float32) holding the model used for symbol (i, j); returns
    the number of table rows written.
    """
    n_chunks = len(offs) - 1
    n_models, width = counts.shape
    cdf = np.empty((n_models, width + 1), dtype=np.int64)
    logq = np.empty((n_models, width), dtype=np.float64)
    current = np.empty(n_models, dtype=np.int64)
    n_rows = 0
    for m in range(n_models):
        n_rows = _publish(counts, m, cdf, logq, want_rows, tables, current, n_rows)
    n_cols = offs[n_chunks]
    act = np.zeros(3, dtype=np.int64)
    acc = np.zeros(n_cols, dtype=np.int64)
    max_layer = 0
    for k in range(len(layer_start) - 1):
        max_layer = max(max_layer, layer_start[k + 1] - layer_start[k])
    mods = np.zeros((max_layer, n_cols), dtype=np.int64)  # the layer's model ids
    changed = np.zeros(n_models, dtype=np.bool_)
    for k in range(len(layer_start) - 1):
        i0, i1 = layer_start[k], layer_start[k + 1]
        for b in range(n_chunks):
            c0, c1 = offs[b], offs[b + 1]
            if c0 == c1:
                continue
            for i in range(i0, i1):
                mrow = mods[i - i0]
                _row_models(
                    vals,
                    i,
                    b,
                    offs,
                    term_ptr,
                    term_row,
                    act0,
                    ctx_lut,
                    act_thresholds,
                    acc,
                    act,
                    mrow,
                )
                for j in range(c0, c1):
                    m = mrow[j]
                    bits[b] += logq[m, sym[i, j]]
                    if want_rows:
                        row_ids[i, j] = current[m]
        for i in range(i0, i1):  # adapt after the layer
            for j in range(n_cols):
                m = mods[i - i0, j]
                counts[m, sym[i, j]] += COUNT_STEP
                changed[m] = True
        for m in range(n_models):
            if changed[m]:
                changed[m] = False
                n_rows = _publish(counts, m, cdf, logq, want_rows, tables, current, n_rows)
    return n_rows


@kernel
def _publish(
    counts: np.ndarray,
    m: int,
    cdf: np.ndarray,
    logq: np.ndarray,
    want_rows: bool,
    tables: np.ndarray,
    current: np.ndarray,
    n_rows: int,
) -> int:
    """Model m's cdf and code lengths from its counts; with want_rows also a new table row
    (q - 1) that its next symbols use. Returns the table rows written so far."""
    _fill_cdf(counts, m, cdf)
    for j in range(counts.shape[1]):
        q = cdf[m, j + 1] - cdf[m, j]
        logq[m, j] = PRECISION - np.log2(q)
        if want_rows:
            tables[n_rows, j] = q - 1
    if want_rows:
        current[m] = n_rows
        return n_rows + 1
    return n_rows


ENCODE_BATCH = 1 << 16
"""Symbols handed to the range coder per call (bounds the per-symbol probability rows)."""


def _symbols(residuals: list[np.ndarray], st: Stencils) -> tuple[np.ndarray, np.ndarray, list[int]]:
    n_rows = st.vertices
    for r in residuals:
        if r.shape[0] != n_rows:
            raise ValueError("residual rows do not match the stencils")
    n_cols = [r.shape[1] for r in residuals]
    r_all = np.ascontiguousarray(np.concatenate(residuals, axis=1), dtype=np.int64)
    a_all = np.abs(r_all)
    if a_all.size and int(a_all.max()) > MAX_ESCAPE:
        raise ValueError(f"residual magnitude above {MAX_ESCAPE} cannot be coded")
    sym_all = np.where(a_all <= MAX_SYMBOL, r_all + MAX_SYMBOL, ESCAPE)
    return r_all, sym_all, n_cols


def _run_models(
    r_all: np.ndarray,
    sym_all: np.ndarray,
    st: Stencils,
    n_cols: list[int],
    activity: np.ndarray | None,
    want_rows: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n_chunks = len(n_cols)
    offs = np.array(_offsets(n_cols), dtype=np.int64)
    n_models = n_chunks * MODELS
    act0 = parent_activity(None, st.vertices) if activity is None else activity
    if want_rows:
        per_layer = np.diff(st.layer_start) * int(offs[-1])
        n_tables = n_models + int(np.minimum(per_layer, n_models).sum())
        row_ids = np.empty(r_all.shape, dtype=np.int64)
    else:
        n_tables = 0
        row_ids = np.empty((0, 0), dtype=np.int64)
    tables = np.empty((n_tables, ALPHABET), dtype=np.float32)
    bits = np.zeros(n_chunks)
    used = _model_kernel(
        r_all,
        sym_all,
        st.layer_start,
        st.term_ptr,
        st.term_row,
        offs,
        np.ascontiguousarray(act0, dtype=np.int64),
        initial_counts(n_chunks).copy(),
        _CONTEXT_OF_LEVEL,
        ACTIVITY_THRESHOLDS,
        want_rows,
        row_ids,
        tables,
        bits,
    )
    return bits, row_ids, tables[:used]


def coded_bits(
    residuals: list[np.ndarray], st: Stencils, activity: np.ndarray | None = None
) -> np.ndarray:
    """`(chunks,)` ideal code lengths (bits, escapes included) of what `encode_chunks` would
    write: the range coder's output is within a few words of this (for rate searches)."""
    if not residuals:
        return np.zeros(0)
    r_all, sym_all, n_cols = _symbols(residuals, st)
    bits, _, _ = _run_models(r_all, sym_all, st, n_cols, activity, False)
    offs = _offsets(n_cols)
    for b in range(len(n_cols)):
        vals = r_all[:, offs[b] : offs[b + 1]]
        esc = np.abs(vals[np.abs(vals) > MAX_SYMBOL])
        if esc.size:  # zig-zag LEB128 bytes
            zz = 2 * esc.astype(np.float64)
            bits[b] += 8.0 * np.maximum(1, np.ceil((np.floor(np.log2(zz)) + 1) / 7)).sum()
        bits[b] += 64 + 32  # framing and the coder's final words
    return bits


def encode_chunks(
    residuals: list[np.ndarray], st: Stencils, activity: np.ndarray | None = None
) -> list[bytes]:
    """Entropy-code consecutive chunks' `(V, C_b)` int64 residuals (rows in processing order).

    Chunk b's parent activity comes from chunk b-1 (`activity` for chunk 0, default 0). The
    chunks are coded in one pass over the layers; each gets its own range coder and models.
    Symbols are coded in row-major order of each chunk (layers are runs of rows).
    """
    if not residuals:
        return []
    r_all, sym_all, n_cols = _symbols(residuals, st)
    _, row_ids, tables = _run_models(r_all, sym_all, st, n_cols, activity, True)
    offs = _offsets(n_cols)
    out = []
    for b in range(len(n_cols)):
        c0, c1 = offs[b], offs[b + 1]
        enc = constriction.stream.queue.RangeEncoder()
        syms = sym_all[:, c0:c1].ravel().astype(np.int32)
        rows = row_ids[:, c0:c1].ravel()
        for s0 in range(0, len(syms), ENCODE_BATCH):
            s1 = s0 + ENCODE_BATCH
            enc.encode(syms[s0:s1], _FAMILY, tables[rows[s0:s1]])
        vals = r_all[:, c0:c1].ravel()
        out.append(_pack(enc.get_compressed(), [vals[syms == ESCAPE]]))
    return out


_ERR_RANGE = 1
_ERR_ESC_TRUNCATED = 2
_ERR_ESC_LONG = 3
_ERR_ESC_LIMIT = 4


@kernel
def _fill_cdf(counts: np.ndarray, m: int, cdf: np.ndarray) -> None:
    """cdf[m] (ALPHABET + 1 entries) from counts[m] (docs/format.md 6.5, integers only)."""
    width = counts.shape[1]
    free = (1 << PRECISION) - width
    total = 0
    top = 0
    for j in range(width):
        total += counts[m, j]
        if counts[m, j] > counts[m, top]:
            top = j
    acc = 0
    cdf[m, 0] = 0
    for j in range(width):
        acc += 1 + (counts[m, j] * free) // total
        cdf[m, j + 1] = acc
    extra = (1 << PRECISION) - acc
    for j in range(top + 1, width + 1):
        cdf[m, j] += extra


@kernel
def _row_models(
    vals: np.ndarray,
    i: int,
    b: int,
    offs: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    act0: np.ndarray,
    ctx_lut: np.ndarray,
    act_thresholds: np.ndarray,
    acc: np.ndarray,
    act: np.ndarray,
    models: np.ndarray,
) -> None:
    """Model ids of row i's symbols in chunk b into models[c0:c1] (docs/format.md 6.5): the
    neighbour context from |vals| of the row's term rows, the parent activity from the
    previous chunk's columns of the same row (both already coded)."""
    c0, c1 = offs[b], offs[b + 1]
    p0 = offs[b - 1] if b > 0 else c0
    kf = (c0 - p0) // 3
    for c in range(3):
        if b == 0:
            act[c] = act0[i, c]
        elif kf == 0:
            act[c] = 0
        else:
            tot = 0
            for f in range(kf):
                tot += abs(vals[i, p0 + 3 * f + c])
            level = (16 * tot) // kf
            a = 0
            while a < len(act_thresholds) and act_thresholds[a] <= level:
                a += 1
            act[c] = a
    t0, t1 = term_ptr[i], term_ptr[i + 1]
    cnt = t1 - t0
    if cnt > 0:
        for j in range(c0, c1):
            acc[j] = 0
        for t in range(t0, t1):
            r = term_row[t]
            for j in range(c0, c1):
                acc[j] += abs(vals[r, j])
    n_lut = len(ctx_lut)
    for j in range(c0, c1):
        ctx = 0
        if cnt > 0:
            ctx = ctx_lut[min((16 * acc[j]) // cnt, n_lut - 1)]
        models[j] = b * MODELS + act[(j - c0) % 3] * CONTEXTS + ctx


@kernel
def _decode_kernel(
    words: np.ndarray,
    word_ptr: np.ndarray,
    esc: np.ndarray,
    esc_ptr: np.ndarray,
    layer_start: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    offs: np.ndarray,
    act0: np.ndarray,
    counts: np.ndarray,
    ctx_lut: np.ndarray,
    act_thresholds: np.ndarray,
    out: np.ndarray,
    err: np.ndarray,
) -> None:
    """Range-decode every chunk layer by layer into `out` `(V, offs[-1])` (docs/format.md
    6.5, 7.2.3). On failure sets err = (code, chunk, byte position) and returns."""
    n_chunks = len(offs) - 1
    n_models = counts.shape[0]
    width = counts.shape[1]
    cdf = np.empty((n_models, width + 1), dtype=np.int64)
    for m in range(n_models):
        _fill_cdf(counts, m, cdf)
    mask32 = np.uint64(0xFFFFFFFF)
    sh32 = np.uint64(32)
    sh24 = np.uint64(PRECISION)
    lower = np.zeros(n_chunks, dtype=np.uint64)
    rng = np.zeros(n_chunks, dtype=np.uint64)
    point = np.zeros(n_chunks, dtype=np.uint64)
    wpos = np.zeros(n_chunks, dtype=np.int64)
    epos = np.zeros(n_chunks, dtype=np.int64)
    for b in range(n_chunks):
        w0, w1 = word_ptr[b], word_ptr[b + 1]
        hi = np.uint64(words[w0]) if w0 < w1 else np.uint64(0)
        lo = np.uint64(words[w0 + 1]) if w0 + 1 < w1 else np.uint64(0)
        point[b] = (hi << sh32) | lo
        wpos[b] = w0 + 2
        rng[b] = np.uint64(0xFFFFFFFFFFFFFFFF)
        epos[b] = esc_ptr[b]
    n_cols = offs[n_chunks]
    changed = np.zeros(n_models, dtype=np.bool_)
    act = np.zeros(3, dtype=np.int64)
    acc = np.zeros(n_cols, dtype=np.int64)
    mrow = np.zeros(n_cols, dtype=np.int64)
    for k in range(len(layer_start) - 1):
        i0, i1 = layer_start[k], layer_start[k + 1]
        for b in range(n_chunks):
            c0, c1 = offs[b], offs[b + 1]
            if c0 == c1:
                continue
            w1 = word_ptr[b + 1]
            e1 = esc_ptr[b + 1]
            # this chunk's coder state in locals (kept in registers)
            lo_b, rng_b, pt_b, wp_b, ep_b = lower[b], rng[b], point[b], wpos[b], epos[b]
            for i in range(i0, i1):
                _row_models(
                    out,
                    i,
                    b,
                    offs,
                    term_ptr,
                    term_row,
                    act0,
                    ctx_lut,
                    act_thresholds,
                    acc,
                    act,
                    mrow,
                )
                for j in range(c0, c1):
                    m = mrow[j]
                    # one symbol of the range decoder (docs/format.md 7.2.3)
                    scale = rng_b >> sh24
                    quantile = (pt_b - lo_b) // scale
                    if quantile >= np.uint64(1 << PRECISION):
                        err[0] = _ERR_RANGE
                        err[1] = b
                        err[2] = 4 * (wp_b - word_ptr[b])
                        return
                    qv = np.int64(quantile)
                    # the symbol with cdf[sym] <= qv < cdf[sym + 1]: residuals are mostly
                    # small, so walk out from the zero residual's symbol
                    sym = MAX_SYMBOL
                    if qv < cdf[m, sym]:
                        sym -= 1
                        while qv < cdf[m, sym]:
                            sym -= 1
                    else:
                        while qv >= cdf[m, sym + 1]:
                            sym += 1
                    lo_b = lo_b + scale * np.uint64(cdf[m, sym])
                    rng_b = scale * np.uint64(cdf[m, sym + 1] - cdf[m, sym])
                    if rng_b < np.uint64(1 << 32):
                        lo_b = lo_b << sh32
                        rng_b = rng_b << sh32
                        nxt = np.uint64(words[wp_b]) if wp_b < w1 else np.uint64(0)
                        pt_b = (pt_b << sh32) | (nxt & mask32)
                        wp_b += 1
                    # adapt after the layer: cdf stays as it was until then
                    counts[m, sym] += COUNT_STEP
                    changed[m] = True
                    if sym != ESCAPE:
                        out[i, j] = sym - MAX_SYMBOL
                        continue
                    # escape value: zig-zag LEB128, at most 8 bytes, |r| <= MAX_ESCAPE
                    start = ep_b
                    z = np.int64(0)
                    shift = 0
                    while True:
                        if ep_b >= e1:
                            err[0] = _ERR_ESC_TRUNCATED
                            err[1] = b
                            err[2] = start - esc_ptr[b]
                            return
                        byte = np.int64(esc[ep_b])
                        ep_b += 1
                        z |= (byte & 0x7F) << shift
                        if byte & 0x80 == 0:
                            break
                        shift += 7
                        if shift >= 56:
                            err[0] = _ERR_ESC_LONG
                            err[1] = b
                            err[2] = start - esc_ptr[b]
                            return
                    if z > 2 * MAX_ESCAPE:
                        err[0] = _ERR_ESC_LIMIT
                        err[1] = b
                        err[2] = start - esc_ptr[b]
                        return
                    out[i, j] = (z >> 1) ^ -(z & 1)
            lower[b], rng[b], point[b], wpos[b], epos[b] = lo_b, rng_b, pt_b, wp_b, ep_b
        for m in range(n_models):
            if changed[m]:
                _fill_cdf(counts, m, cdf)
                changed[m] = False
    for b in range(n_chunks):
        if epos[b] != esc_ptr[b + 1]:
            err[0] = -1  # unused escape bytes
            err[1] = b
            err[2] = esc_ptr[b + 1] - epos[b]
            return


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
    offs = np.array(_offsets(n_cols), dtype=np.int64)
    out = np.zeros((n_rows, int(offs[-1])), dtype=np.int64)
    if n_chunks == 0:
        return []
    act0 = parent_activity(None, n_rows) if activity is None else activity
    words = np.concatenate([w for w, _ in unpacked])
    word_ptr = np.cumsum([0] + [len(w) for w, _ in unpacked]).astype(np.int64)
    esc = np.frombuffer(b"".join(e for _, e in unpacked), dtype=np.uint8)
    esc_ptr = np.cumsum([0] + [len(e) for _, e in unpacked]).astype(np.int64)
    err = np.zeros(3, dtype=np.int64)
    _decode_kernel(
        words,
        word_ptr,
        esc,
        esc_ptr,
        st.layer_start,
        st.term_ptr,
        st.term_row,
        offs,
        np.ascontiguousarray(act0, dtype=np.int64),
        initial_counts(n_chunks).copy(),
        _CONTEXT_OF_LEVEL,
        ACTIVITY_THRESHOLDS,
        out,
        err,
    )
    code, b, pos = (int(x) for x in err)
    if code == _ERR_RANGE:
        raise FormatError(f"invalid range-coded data in {names[b]} (word byte {pos})")
    if code == _ERR_ESC_TRUNCATED:
        raise FormatError(f"truncated escape varint in {names[b]} at escape byte {pos}")
    if code == _ERR_ESC_LONG:
        raise FormatError(f"escape varint longer than 8 bytes in {names[b]} at escape byte {pos}")
    if code == _ERR_ESC_LIMIT:
        raise FormatError(f"escape value above 2^47 in {names[b]} at escape byte {pos}")
    if code == -1:
        raise FormatError(f"{pos} unused escape bytes in {names[b]}")
    return [out[:, offs[b] : offs[b + 1]] for b in range(n_chunks)]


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
