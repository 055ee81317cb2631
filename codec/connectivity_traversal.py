"""TRAVERSAL connectivity (docs/format.md §7.6): faces coded in the order of their own
gate traversal, vertices numbered by first appearance (an Edgebreaker-class canonical coder).

The traversal keeps a stack of *gates* (open half-edges of decoded faces). Popping a gate
that is still open, the coder says whether a face lies across it (and its size); that face's
corners after the gate's two are NEW (the next label), IN (closes the open half-edge arriving
at the previous corner), OUT (closes the one leaving the gate's far vertex), WALK (m steps
back along open half-edges) or ABS (a label delta to the previous corner). When the stack is
empty and faces remain, a face starts a new component. Gate and kind symbols are range-coded
(§7.2.3) with adaptive per-context models; face sizes above 8, walk lengths and ABS deltas are
exp-Golomb values with static tables, ahead of them in the same section.

Decoding gives the faces in traversal order, each starting at its gate's far vertex, and the
vertex labels in order of first appearance: the *canonical* form of the mesh. The encoder
uses this method only for a mesh already in canonical form (`canonical_order` gives the
renumbering that makes one; codec/reorder.py applies it), so decoding stays lossless:
the same indices, face order and first corners as the encoder's input.
"""

from __future__ import annotations

import numpy as np

from codec.animation import Faces
from codec.connectivity_halfedges import close_or_open, is_open, map_get, map_insert, open_set
from codec.connectivity_streams import (
    CORNERS_PER_BYTE,
    EG_ALPHABET,
    PRECISION,
    BitReader,
    decode_symbols,
    eg_merge,
    eg_split,
    fail,
    pack_bits,
    quantize,
    range_decode,
    range_decoder,
    range_encode,
    read_envelope,
    read_table,
    read_varint,
    scale_counts,
    write_table,
    write_varint,
)
from codec.format import ConnectivityMethod
from codec.jit import kernel

MAX_WALK = 64
"""Largest WALK step count m (decoder work per corner is at most this)."""

# gate symbols: 0 = no face across the gate, 1..6 = a face of 3..8 corners, 7 = 9 + SIZE
GATE_ALPHABET = 8
GATE_ESC = 7
N_GATE_CTX = 7  # 0: component start; 1 + t, t = state after the previous gate (§7.6.3)

# corner kinds
K_NEW, K_IN, K_OUT, K_WALK, K_ABS = 0, 1, 2, 3, 4
KIND_ALPHABET = 5
N_KIND_CTX = 2 + 3 * 6 * 3  # start face: 0 (first corner), 1; gate faces: 2 + (p*6 + lk)*3 + w

# adaptive models (§7.6.2): counts over 8 symbols, +ADAPT_STEP per symbol, halved above
# ADAPT_LIMIT; a gate model starts with all 8 counts 1, a kind model with 5 (3 stay 0)
N_MODELS = N_GATE_CTX + N_KIND_CTX
MODEL_SYMBOLS = 8
ADAPT_STEP = 32
ADAPT_LIMIT = 1 << 13

# static exp-Golomb streams, in range-coder order before the adaptive symbols
S_SIZE, S_WALK, S_ABS = 0, 1, 2
N_STATIC = 3


@kernel
def _open_face(
    table: np.ndarray,
    nv: int,
    oin: np.ndarray,
    oout: np.ndarray,
    face: np.ndarray,
    k: int,
    st_u: np.ndarray,
    st_v: np.ndarray,
    sp: int,
) -> int:
    """Step 4 of §7.6.3 for the corners face[0:k] (encoder and decoder): each half-edge closes
    its open twin or opens (boundary maps oin, oout `(nv,)` updated); the opened ones are pushed
    on the gate stack st_u, st_v from `sp` so that the first opened is popped first. Returns
    the new stack top."""
    top = sp
    for i in range(k):
        a = face[i]
        b = face[i + 1 if i + 1 < k else 0]
        if close_or_open(table, nv, a, b):
            if oout[b] == a:
                oout[b] = -1
            if oin[a] == b:
                oin[a] = -1
        else:
            oout[a] = b
            oin[b] = a
            st_u[top] = a
            st_v[top] = b
            top += 1
    st_u[sp:top] = st_u[sp:top][::-1].copy()
    st_v[sp:top] = st_v[sp:top][::-1].copy()
    return top


@kernel
def _initial_counts() -> np.ndarray:
    """`(N_MODELS, 8)` int64: every model's counts before its first symbol."""
    c = np.ones((N_MODELS, MODEL_SYMBOLS), dtype=np.int64)
    for m in range(N_GATE_CTX, N_MODELS):
        for s in range(KIND_ALPHABET, MODEL_SYMBOLS):
            c[m, s] = 0
    return c


@kernel
def _model_cdf(c: np.ndarray, cdf: np.ndarray) -> None:
    """cdf `(9,)` uint64 of the integer probabilities of counts c `(8,)` (§7.2.2 formula)."""
    n = len(c)
    total = 0
    top = 0
    for i in range(n):
        total += c[i]
        if c[i] > c[top]:
            top = i
    free = (1 << PRECISION) - n
    acc = 0
    cdf[0] = 0
    for i in range(n):
        acc += 1 + (c[i] * free) // total
        cdf[i + 1] = acc
    extra = (1 << PRECISION) - acc
    for i in range(top + 1, n + 1):
        cdf[i] += extra


@kernel
def _model_update(c: np.ndarray, s: int) -> None:
    """Count symbol s in model counts c `(8,)`; halve all when the total exceeds the limit."""
    c[s] += ADAPT_STEP
    total = 0
    for i in range(len(c)):
        total += c[i]
    if total > ADAPT_LIMIT:
        for i in range(len(c)):
            c[i] = (c[i] + 1) >> 1


@kernel
def _adaptive_probabilities(
    symbols: np.ndarray, models: np.ndarray, counts: np.ndarray
) -> np.ndarray:
    """`(n, 8)` float64: q - 1 of each symbol's adaptive model just before it (for
    constriction's model family; see connectivity_streams.model_of)."""
    out = np.empty((len(symbols), MODEL_SYMBOLS), dtype=np.float64)
    cdf = np.empty(MODEL_SYMBOLS + 1, dtype=np.uint64)
    for i in range(len(symbols)):
        c = counts[models[i]]
        _model_cdf(c, cdf)
        for j in range(MODEL_SYMBOLS):
            out[i, j] = np.float64(cdf[j + 1] - cdf[j] - np.uint64(1))
        _model_update(c, symbols[i])
    return out


# ------------------------------------------------------------------------------ encoder


@kernel
def _traverse(
    nv: int, sizes: np.ndarray, indices: np.ndarray, table: np.ndarray, he_keys: np.ndarray
) -> tuple[
    int,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
]:
    """The encoder's traversal (docs §7.6.3 with the choices of §7.6.4).

    sizes `(F,)`, indices `(C,)`: valid faces; table, he_keys: empty `open_set(C)`s (the
    open half-edges; the keys of the half-edge -> face map). Returns
    (status, symbols, their models (in coding order: gate model c = GATE_c, kind model
    N_GATE_CTX + c = KIND_c), SIZE values, WALK values, ABS values, order `(F,)`, rot `(F,)`,
    label `(V,)`): face `order[i]` is the i-th
    coded face, rotated left by `rot[i]`; `label[v]` is vertex v's canonical label (-1 when no
    face uses it). status 1: the mesh has a face repeating a vertex or a directed half-edge
    in two faces (this method does not apply); the arrays are then empty.
    """
    nf = len(sizes)
    nc = len(indices)
    empty = np.zeros(0, dtype=np.int64)
    offs = np.zeros(nf + 1, dtype=np.int64)
    for f in range(nf):
        offs[f + 1] = offs[f] + sizes[f]
    # the face of every directed half-edge (each in at most one face, no face repeating a
    # vertex: O(C) checks, whatever the vertex degrees and face sizes)
    he_face = np.empty(len(he_keys), dtype=np.int64)
    mark = np.full(nv, -1, dtype=np.int64)
    for f in range(nf):
        k = sizes[f]
        for i in range(k):
            a = indices[offs[f] + i]
            b = indices[offs[f] + (i + 1 if i + 1 < k else 0)]
            if mark[a] == f or not map_insert(he_keys, he_face, nv, a, b, f):
                return 1, empty, empty, empty, empty, empty, empty, empty, empty
            mark[a] = f

    oin = np.full(nv, -1, dtype=np.int64)
    oout = np.full(nv, -1, dtype=np.int64)
    label = np.full(nv, -1, dtype=np.int64)
    done = np.zeros(nf, dtype=np.bool_)
    order = np.empty(nf, dtype=np.int64)
    rot = np.empty(nf, dtype=np.int64)
    seq_sym = np.empty(2 * nc + nf, dtype=np.int64)
    seq_model = np.empty(2 * nc + nf, dtype=np.int64)
    size_v = np.empty(nf, dtype=np.int64)
    walk_v = np.empty(nc, dtype=np.int64)
    abs_v = np.empty(nc, dtype=np.int64)
    st_u = np.empty(nc, dtype=np.int64)
    st_v = np.empty(nc, dtype=np.int64)
    face = np.empty(max(1, int(sizes.max()) if nf else 1), dtype=np.int64)
    n_seq = 0
    n_size = 0
    n_walk = 0
    n_abs = 0
    n_new = 0
    sp = 0
    nd = 0
    start = 0
    t = 0
    while nd < nf:
        if sp == 0:
            while done[start]:
                start += 1
            f = start
            r = 0
            gctx = 0
        else:
            sp -= 1
            u = st_u[sp]
            v = st_v[sp]
            if not is_open(table, nv, u, v):
                continue
            f = map_get(he_keys, he_face, nv, v, u)
            gctx = 1 + t
            if f < 0:
                seq_sym[n_seq] = 0
                seq_model[n_seq] = gctx
                n_seq += 1
                t = 0
                continue
            r = 0
            while indices[offs[f] + r] != v:
                r += 1
        k = sizes[f]
        seq_sym[n_seq] = k - 2 if k < 9 else GATE_ESC
        seq_model[n_seq] = gctx
        n_seq += 1
        if k >= 9:
            size_v[n_size] = k - 9
            n_size += 1
        for j in range(k):
            face[j] = indices[offs[f] + (j + r if j + r < k else j + r - k)]
        first = 0 if gctx == 0 else 2
        gv = -1 if gctx == 0 else face[0]
        lk = t
        for j in range(first, k):
            x = face[j]
            prev = face[j - 1] if j else -1
            if gctx == 0:
                ctx = 0 if j == 0 else 1
            else:
                p = 0 if k == 3 else (1 if j < k - 1 else 2)
                w = 0 if oin[prev] < 0 else (2 if oin[prev] == oout[gv] else 1)
                ctx = 2 + (p * 6 + lk) * 3 + w
            if label[x] < 0:
                s = K_NEW
                label[x] = n_new
                n_new += 1
            elif prev >= 0 and oin[prev] == x:
                s = K_IN
            elif gv >= 0 and oout[gv] == x:
                s = K_OUT
            else:
                s = K_ABS
                if prev >= 0:
                    y = oin[prev]
                    m = 1
                    while y >= 0 and m < MAX_WALK:
                        y = oin[y]
                        m += 1
                        if y == x:
                            s = K_WALK
                            walk_v[n_walk] = m - 2
                            n_walk += 1
                            break
                if s == K_ABS:
                    d = label[x] - (label[prev] if prev >= 0 else n_new - 1)
                    abs_v[n_abs] = 2 * d if d >= 0 else -2 * d - 1  # zigzag
                    n_abs += 1
            seq_sym[n_seq] = s
            seq_model[n_seq] = N_GATE_CTX + ctx
            n_seq += 1
            lk = 1 + s
        t = 0 if gctx == 0 else lk
        done[f] = True
        order[nd] = f
        rot[nd] = r
        nd += 1
        sp = _open_face(table, nv, oin, oout, face, k, st_u, st_v, sp)  # step 4
    return (
        0,
        seq_sym[:n_seq],
        seq_model[:n_seq],
        size_v[:n_size],
        walk_v[:n_walk],
        abs_v[:n_abs],
        order,
        rot,
        label,
    )


def _run(faces: Faces, n_vertices: int) -> tuple | None:  # type: ignore[type-arg]
    sizes = np.ascontiguousarray(faces.sizes, dtype=np.int64)
    indices = np.ascontiguousarray(faces.indices, dtype=np.int64)
    n = len(indices)
    out = _traverse(n_vertices, sizes, indices, open_set(n), open_set(n))
    return None if out[0] else out[1:]


def canonical_order(
    faces: Faces, n_vertices: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The renumbering that puts `faces` in TRAVERSAL's canonical form, or None when the
    method does not apply (a face repeats a vertex, or a directed half-edge is in two faces).

    Returns (order `(F,)`, rot `(F,)`, label `(V,)`): canonical face i is input face
    `order[i]` rotated left by `rot[i]`, with vertex v renamed `label[v]` (-1: unused).
    """
    if faces.count == 0:
        return None
    out = _run(faces, n_vertices)
    if out is None:
        return None
    return out[5], out[6], out[7]


def encode_traversal(faces: Faces, n_vertices: int) -> bytes | None:
    """TRAVERSAL payload (docs §7.6) of `faces`, or None unless they are in canonical form
    (decoding would not give them back) or the method does not apply."""
    if faces.count == 0:
        return None
    out = _run(faces, n_vertices)
    if out is None:
        return None
    seq_sym, seq_model, size_v, walk_v, abs_v, order, rot, label = out
    used = label >= 0
    if (
        np.any(order != np.arange(len(order)))
        or np.any(rot != 0)
        or np.any(label[used] != np.flatnonzero(used))
    ):
        return None
    split = [eg_split(size_v), eg_split(walk_v), eg_split(abs_v)]
    payload = bytearray([ConnectivityMethod.TRAVERSAL, 0])
    for b, _, _ in split:
        write_varint(payload, len(b))
    streams: list[tuple[np.ndarray, np.ndarray | None]] = []
    for b, _, _ in split:
        freqs = scale_counts(np.bincount(b, minlength=EG_ALPHABET))
        write_table(payload, freqs)
        streams.append((b, quantize(freqs) if len(b) else None))
    probs = _adaptive_probabilities(seq_sym, seq_model, _initial_counts())
    ranged = range_encode(streams, (seq_sym, probs))
    write_varint(payload, len(ranged))
    payload += ranged
    payload += pack_bits(
        np.concatenate([r for _, r, _ in split]), np.concatenate([w for _, _, w in split])
    )
    if len(faces.indices) > CORNERS_PER_BYTE * len(payload):
        return None
    return bytes(payload)


# ------------------------------------------------------------------------------ decoder

_ERRORS = {
    1: "a symbol stream ends early",
    2: "a component starts with 'no face'",
    3: "more NEW vertices than the vertex count",
    4: "IN or WALK without a previous corner, or along a missing open half-edge",
    5: "OUT at a component's first face or without an open half-edge",
    6: "WALK longer than 64 steps",
    7: "ABS label outside the vertices decoded so far",
    8: "faces overrun the corner count",
    9: "symbols left over after the last face",
    10: "invalid range-coded data (quantile outside the model)",
    11: "kind symbol outside its alphabet",
}


@kernel
def _decode_walk(
    nv: int,
    words: np.ndarray,
    state: np.ndarray,
    size_v: np.ndarray,
    walk_v: np.ndarray,
    abs_v: np.ndarray,
    table: np.ndarray,
    sizes: np.ndarray,
    out: np.ndarray,
) -> tuple[int, int]:
    """The traversal of docs §7.6.3: faces into sizes `(F,)` and out `(C,)`.

    words, state: the range decoder (connectivity_streams.RangeDecoder) after the static
    streams; size_v, walk_v, abs_v: SIZE, WALK and ABS values; table: empty `open_set(C)`.
    Returns (0, 0) or (error code of `_ERRORS`, face index). Every index read is checked.
    """
    nf = len(sizes)
    nc = len(out)
    oin = np.full(nv, -1, dtype=np.int64)
    oout = np.full(nv, -1, dtype=np.int64)
    counts = _initial_counts()
    cdf = np.empty(MODEL_SYMBOLS + 1, dtype=np.uint64)
    sym = np.empty(1, dtype=np.int64)
    st_u = np.empty(nc + 1, dtype=np.int64)
    st_v = np.empty(nc + 1, dtype=np.int64)
    i_size = 0
    i_walk = 0
    i_abs = 0
    n_new = 0
    sp = 0
    nd = 0
    base = 0
    t = 0
    while nd < nf:
        if sp == 0:
            gctx = 0
            gv = -1
        else:
            sp -= 1
            u = st_u[sp]
            v = st_v[sp]
            if not is_open(table, nv, u, v):
                continue
            gctx = 1 + t
            gv = v
        _model_cdf(counts[gctx], cdf)
        if decode_symbols(words, state, cdf, 1, sym) < 1:
            return 10, nd
        g = sym[0]
        _model_update(counts[gctx], g)
        if g == 0:
            if gctx == 0:
                return 2, nd
            t = 0
            continue
        if g == GATE_ESC:
            if i_size >= len(size_v):
                return 1, nd
            k = 9 + size_v[i_size]
            i_size += 1
        else:
            k = g + 2
        if k > nc - base:
            return 8, nd
        first = 0
        if gctx:
            out[base] = v
            out[base + 1] = u
            first = 2
        lk = t
        for j in range(first, k):
            prev = out[base + j - 1] if j else -1
            if gctx == 0:
                ctx = 0 if j == 0 else 1
            else:
                p = 0 if k == 3 else (1 if j < k - 1 else 2)
                w = 0 if oin[prev] < 0 else (2 if oin[prev] == oout[gv] else 1)
                ctx = 2 + (p * 6 + lk) * 3 + w
            _model_cdf(counts[N_GATE_CTX + ctx], cdf)
            if decode_symbols(words, state, cdf, 1, sym) < 1:
                return 10, nd
            s = sym[0]
            if s >= KIND_ALPHABET:
                return 11, nd
            _model_update(counts[N_GATE_CTX + ctx], s)
            if s == K_NEW:
                if n_new >= nv:
                    return 3, nd
                x = n_new
                n_new += 1
            elif s == K_IN:
                x = oin[prev] if prev >= 0 else -1
                if x < 0:
                    return 4, nd
            elif s == K_OUT:
                x = oout[gv] if gv >= 0 else -1
                if x < 0:
                    return 5, nd
            elif s == K_WALK:
                if i_walk >= len(walk_v):
                    return 1, nd
                m = 2 + walk_v[i_walk]
                i_walk += 1
                if m > MAX_WALK:
                    return 6, nd
                x = prev
                for _ in range(m):
                    if x < 0:
                        break
                    x = oin[x]
                if x < 0:
                    return 4, nd
            else:
                if i_abs >= len(abs_v):
                    return 1, nd
                z = abs_v[i_abs]
                i_abs += 1
                x = (prev if prev >= 0 else n_new - 1) + ((z >> 1) if z % 2 == 0 else -(z >> 1) - 1)
                if x < 0 or x >= n_new:
                    return 7, nd
            out[base + j] = x
            lk = 1 + s
        t = 0 if gctx == 0 else lk
        sizes[nd] = k
        nd += 1
        sp = _open_face(table, nv, oin, oout, out[base : base + k], k, st_u, st_v, sp)  # step 4
        base += k
    if base != nc or i_size != len(size_v) or i_walk != len(walk_v) or i_abs != len(abs_v):
        return 9, nf
    return 0, 0


def decode_traversal(payload: bytes, n_vertices: int, n_faces: int, n_corners: int) -> Faces:
    """Faces from a TRAVERSAL payload (docs §7.6); every inconsistency raises FormatError."""
    counts, pos = read_envelope(payload, n_corners, "TRAVERSAL", N_STATIC)
    tables: list[np.ndarray | None] = []
    table_pos: list[int] = []
    for _ in range(N_STATIC):
        table_pos.append(pos)
        t, pos = read_table(payload, pos, EG_ALPHABET)
        tables.append(None if t is None else quantize(t))
    nbytes, pos = read_varint(payload, pos, len(payload))
    dec = range_decoder(payload, pos, nbytes)
    range_pos = pos
    bits = BitReader(payload, pos + nbytes)
    buckets = [range_decode(dec, tables[s], counts[s], table_pos[s]) for s in range(N_STATIC)]
    size_v, walk_v, abs_v = (eg_merge(b, bits.read(b)) for b in buckets)
    bits.finish()
    sizes = np.zeros(n_faces, dtype=np.int64)
    out = np.zeros(n_corners, dtype=np.int64)
    err, face = _decode_walk(
        n_vertices, dec.words, dec.state, size_v, walk_v, abs_v, open_set(n_corners), sizes, out
    )
    if err:
        raise fail(f"corrupt TRAVERSAL stream: {_ERRORS[err]} (face {face})", range_pos)
    words_read = int(dec.state[3]) - max(nbytes // 4, 2)  # the section read to its end
    if not 0 <= words_read <= 1:
        raise fail(
            "corrupt TRAVERSAL stream: the range-coded section does not end with the last face",
            range_pos,
        )
    return Faces(out, sizes)


__all__ = ["canonical_order", "decode_traversal", "encode_traversal"]
