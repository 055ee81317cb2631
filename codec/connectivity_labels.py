"""LABELLED connectivity (docs/format.md §7.7, format 1.3): the TRAVERSAL walk of §7.6 plus the
input vertex labels, coded relative to the traversal.

The mesh is put in TRAVERSAL's canonical form (codec/reorder.py's renumbering) and coded with
TRAVERSAL; then, for every canonical vertex c = 0, 1, ... (order of first appearance in the
walk), its input index x_c is coded as a signed *rank among the still unlabelled input
indices* relative to x_{c-1} + 1: r_c = R(x_c) - R(x_{c-1} + 1), R(p) = how many input indices
below p have no label yet (a Fenwick tree). Real meshes' vertex orders follow their surfaces,
so |r| is small (measured: 4.6-7.5 bits per vertex on the six real sequences against 5.6-8.6
for the plain label delta). Each r is zigzagged and exp-Golomb split; the bucket is
range-coded with an adaptive model chosen by the previous bucket (16 contexts), the rest goes
to the raw-bit section. Faces of 4 to 8 corners also carry their input first corner (a
rotation symbol, one adaptive model per size; larger faces: raw bits), so polygons keep their
fan triangulation; triangles start where the walk puts them.

Decoding gives the input vertex labels (positions stay in input order, no permutation is
applied to them) and every input face with its winding, in the walk's canonical face order:
only the face list order (and a triangle's first corner) is not the input's.
"""

from __future__ import annotations

import numpy as np

from codec.animation import Faces
from codec.connectivity_streams import (
    BitReader,
    decode_symbols,
    fail,
    pack_bits,
    range_decoder,
    range_encode,
    read_envelope,
    read_varint,
    write_varint,
)
from codec.connectivity_traversal import (
    _model_cdf,
    _model_update,
    canonical_order,
    decode_traversal,
    encode_traversal,
)
from codec.errors import FormatError
from codec.format import ConnectivityMethod
from codec.jit import kernel

MODEL_WIDTH = 32
"""Symbols of every adaptive model of this method (label buckets 0..31; rotations 0..k-1)."""

MAX_ROT_SIZE = 8
"""Faces of 4..MAX_ROT_SIZE corners code their rotation with an adaptive model (k - 4)."""

N_ROT_MODELS = MAX_ROT_SIZE - 3
LABEL_CONTEXTS = 16
"""Label bucket model = N_ROT_MODELS + min(previous bucket, 15)."""

N_MODELS = N_ROT_MODELS + LABEL_CONTEXTS


@kernel
def _initial_counts() -> np.ndarray:
    """`(N_MODELS, 32)` int64: rotation model k - 4 counts 1 for symbols < k, 0 above; label
    models 1 for every symbol."""
    c = np.ones((N_MODELS, MODEL_WIDTH), dtype=np.int64)
    for m in range(N_ROT_MODELS):
        for s in range(m + 4, MODEL_WIDTH):
            c[m, s] = 0
    return c


@kernel
def _bitlen(x: int) -> int:
    n = 0
    while x:
        x >>= 1
        n += 1
    return n


@kernel
def _fen_add(tree: np.ndarray, i: int) -> None:
    """Mark input index i labelled (tree `(V + 1,)`, 1-based Fenwick of labelled flags)."""
    n = len(tree) - 1
    i += 1
    while i <= n:
        tree[i] += 1
        i += i & -i


@kernel
def _fen_below(tree: np.ndarray, p: int) -> int:
    """How many input indices below p are labelled."""
    s = 0
    while p > 0:
        s += tree[p]
        p -= p & -p
    return s


@kernel
def _fen_select(tree: np.ndarray, q: int) -> int:
    """The input index that is the q-th (0-based) unlabelled one (caller checks q < count)."""
    n = len(tree) - 1
    pos = 0
    step = 1
    while step * 2 <= n:
        step *= 2
    rem = q + 1
    while step:
        nxt = pos + step
        if nxt <= n and step - tree[nxt] < rem:  # indices pos+1..nxt: step - labelled free
            pos = nxt
            rem -= step - tree[nxt]
        step >>= 1
    return pos


@kernel
def _label_ranks(nv: int, x: np.ndarray) -> np.ndarray:
    """Signed ranks r_c `(n,)` of labels x `(n,)` (distinct input indices in [0, nv))."""
    tree = np.zeros(nv + 1, dtype=np.int64)
    r = np.empty(len(x), dtype=np.int64)
    p = 0
    for c in range(len(x)):
        xc = x[c]
        r[c] = (xc - _fen_below(tree, xc)) - (p - _fen_below(tree, p))
        _fen_add(tree, xc)
        p = xc + 1
    return r


@kernel
def _probabilities(symbols: np.ndarray, models: np.ndarray) -> np.ndarray:
    """`(n, 32)` float64: q - 1 of each symbol's adaptive model just before it."""
    counts = _initial_counts()
    out = np.empty((len(symbols), MODEL_WIDTH), dtype=np.float64)
    cdf = np.empty(MODEL_WIDTH + 1, dtype=np.uint64)
    for i in range(len(symbols)):
        c = counts[models[i]]
        _model_cdf(c, cdf)
        for j in range(MODEL_WIDTH):
            out[i, j] = np.float64(cdf[j + 1] - cdf[j] - np.uint64(1))
        _model_update(c, symbols[i])
    return out


@kernel
def _decode_symbols(
    words: np.ndarray, state: np.ndarray, sizes: np.ndarray, n_labels: int,
    rot: np.ndarray, buckets: np.ndarray
) -> int:
    """Rotation symbols of the faces of 4..8 corners (rot `(F,)`, others left 0) then the
    n_labels label buckets, with the adaptive models of §7.7.2. Returns 0, or 1 when the data
    is invalid (quantile outside a model), 2 when a rotation is not below its face size, 3
    when a bucket is 30 or 31."""
    counts = _initial_counts()
    cdf = np.empty(MODEL_WIDTH + 1, dtype=np.uint64)
    sym = np.empty(1, dtype=np.int64)
    for f in range(len(sizes)):
        k = sizes[f]
        if 4 <= k <= MAX_ROT_SIZE:
            m = k - 4
            _model_cdf(counts[m], cdf)
            if decode_symbols(words, state, cdf, 1, sym) < 1:
                return 1
            if sym[0] >= k:
                return 2
            _model_update(counts[m], sym[0])
            rot[f] = sym[0]
    prev = 0
    for c in range(n_labels):
        m = N_ROT_MODELS + min(prev, LABEL_CONTEXTS - 1)
        _model_cdf(counts[m], cdf)
        if decode_symbols(words, state, cdf, 1, sym) < 1:
            return 1
        if sym[0] >= 30:
            return 3
        _model_update(counts[m], sym[0])
        buckets[c] = sym[0]
        prev = sym[0]
    return 0


@kernel
def _labels(nv: int, z: np.ndarray, x: np.ndarray) -> int:
    """Input labels x `(n,)` from the zigzagged ranks z `(n,)`; returns -1, or the first c
    whose rank points outside the unlabelled indices."""
    tree = np.zeros(nv + 1, dtype=np.int64)
    p = 0
    for c in range(len(z)):
        zc = z[c]
        r = (zc >> 1) if zc % 2 == 0 else -(zc >> 1) - 1
        q = (p - _fen_below(tree, p)) + r
        if q < 0 or q >= nv - c:
            return c
        xc = _fen_select(tree, q)
        x[c] = xc
        _fen_add(tree, xc)
        p = xc + 1
    return -1


# ------------------------------------------------------------------------------ encoder


def encode_labelled(faces: Faces, n_vertices: int) -> bytes | None:
    """LABELLED payload (docs §7.7) of `faces` over `n_vertices`, or None when the TRAVERSAL
    walk does not apply (a face repeats a vertex, a directed half-edge in two faces, no
    faces)."""
    if faces.count == 0:
        return None
    got = canonical_order(faces, n_vertices)
    if got is None:
        return None
    order, rot, label = got
    sizes = np.asarray(faces.sizes, dtype=np.int64)
    idx = np.asarray(faces.indices, dtype=np.int64)
    offs = faces.offsets
    c_sizes = sizes[order]
    n_labels = int(label.max()) + 1
    # canonical corners: corner j of canonical face i is input corner offs[o] + (j + r) mod k
    face_of = np.repeat(np.arange(len(c_sizes)), c_sizes)
    starts = np.zeros(len(c_sizes) + 1, dtype=np.int64)
    np.cumsum(c_sizes, out=starts[1:])
    j = np.arange(int(starts[-1])) - starts[face_of]
    src = offs[order][face_of] + (j + rot[face_of]) % c_sizes[face_of]
    inner = encode_traversal(Faces(label[idx[src]], c_sizes), n_vertices)
    if inner is None:  # cannot happen: the relabelled faces are canonical by construction
        return None
    x = np.empty(n_labels, dtype=np.int64)
    used = label >= 0
    x[label[used]] = np.flatnonzero(used)
    # the input's first corner: the canonical face rotated left by (k - rot) mod k
    back = (c_sizes - rot) % c_sizes
    small = (c_sizes >= 4) & (c_sizes <= MAX_ROT_SIZE)
    big = c_sizes > MAX_ROT_SIZE
    z = _zigzag(_label_ranks(n_vertices, x))
    b = _buckets(z + 1)
    symbols = np.concatenate([back[small], b])
    models = np.concatenate(
        [c_sizes[small] - 4, N_ROT_MODELS + np.minimum(np.concatenate([[0], b[:-1]]), 15)]
    ).astype(np.int64)
    probs = _probabilities(symbols, models)
    ranged = range_encode([], (symbols, probs))
    payload = bytearray([ConnectivityMethod.LABELLED, 0])
    write_varint(payload, len(inner))
    payload += inner
    write_varint(payload, len(ranged))
    payload += ranged
    widths = np.concatenate([_bitlen_v(c_sizes[big] - 1), b])
    values = np.concatenate([back[big], z + 1 - np.left_shift(1, b)])
    payload += pack_bits(values, widths)
    return bytes(payload)


def _zigzag(d: np.ndarray) -> np.ndarray:
    return np.where(d >= 0, 2 * d, -2 * d - 1).astype(np.int64)


def _buckets(x: np.ndarray) -> np.ndarray:
    """floor(log2(x)) of ints >= 1."""
    return np.array([int(v).bit_length() - 1 for v in x.tolist()], dtype=np.int64)


def _bitlen_v(x: np.ndarray) -> np.ndarray:
    return np.array([int(v).bit_length() for v in x.tolist()], dtype=np.int64)


# ------------------------------------------------------------------------------ decoder


def decode_labelled(payload: bytes, n_vertices: int, n_faces: int, n_corners: int) -> Faces:
    """Faces from a LABELLED payload (docs §7.7); every inconsistency raises FormatError
    with the byte offset in the payload."""
    _, pos = read_envelope(payload, n_corners, "LABELLED", 0)
    at = pos
    n_inner, pos = read_varint(payload, pos, len(payload) - pos)
    if pos + n_inner > len(payload):
        raise fail("LABELLED: the TRAVERSAL part runs past the end of the payload", at)
    inner = payload[pos : pos + n_inner]
    if not inner or inner[0] != ConnectivityMethod.TRAVERSAL:
        raise fail("LABELLED: the embedded payload is not a TRAVERSAL payload", pos)
    try:
        canon = decode_traversal(inner, n_vertices, n_faces, n_corners)
    except FormatError as e:
        msg = str(e).rsplit(" (chunk", 1)[0]
        raise fail(f"LABELLED: {msg}", pos + (e.offset or 0)) from None
    pos += n_inner
    sizes = np.asarray(canon.sizes, dtype=np.int64)
    cidx = np.asarray(canon.indices, dtype=np.int64)
    n_labels = int(cidx.max()) + 1 if len(cidx) else 0
    at = pos
    nbytes, pos = read_varint(payload, pos, len(payload))
    dec = range_decoder(payload, pos, nbytes)
    rot = np.zeros(len(sizes), dtype=np.int64)
    buckets = np.zeros(n_labels, dtype=np.int64)
    err = _decode_symbols(dec.words, dec.state, sizes, n_labels, rot, buckets)
    if err:
        why = {
            1: "invalid range-coded data (quantile outside the model)",
            2: "a rotation not below its face's size",
            3: "a label bucket above 29",
        }[err]
        raise fail(f"corrupt LABELLED stream: {why}", pos)
    words_read = int(dec.state[3]) - max(nbytes // 4, 2)
    if not 0 <= words_read <= 1:
        raise fail(
            "corrupt LABELLED stream: the range-coded section does not end with the last label",
            at,
        )
    bits = BitReader(payload, pos + nbytes)
    big = sizes > MAX_ROT_SIZE
    if big.any():
        rot[big] = bits.read(_bitlen_v(sizes[big] - 1))
        if np.any(rot[big] >= sizes[big]):
            raise fail("corrupt LABELLED stream: a rotation not below its face's size", bits.pos)
    z = np.left_shift(1, buckets) - 1 + bits.read(buckets)
    bits.finish()
    x = np.empty(n_labels, dtype=np.int64)
    bad = _labels(n_vertices, z, x)
    if bad >= 0:
        raise fail(
            f"corrupt LABELLED stream: label {bad}'s rank lies outside the unlabelled vertices",
            bits.pos,
        )
    # decoded face f: the canonical face with input labels, rotated left by rot[f]
    starts = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=starts[1:])
    face_of = np.repeat(np.arange(len(sizes)), sizes)
    j = np.arange(len(cidx)) - starts[face_of]
    src = starts[face_of] + (j + rot[face_of]) % sizes[face_of]
    return Faces(x[cidx[src]], sizes)


__all__ = ["decode_labelled", "encode_labelled"]
