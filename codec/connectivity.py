"""Lossless, order-preserving connectivity coding (payload spec: docs/format.md §7).

`encode_connectivity` writes a payload starting with a `ConnectivityMethod` byte and picks,
per mesh, the smaller of

* RAW: face sizes and indices as plain little-endian integers;
* ADJACENCY: every face, in input order and with its exact corners, is coded relative to
  the faces before it. A face may be rotated for coding (the rotation is sent); each corner
  is then NEW (first appearance; label = previous new label + 1 + delta), IN / OUT (the
  vertex closing an open boundary half-edge at the previous / first corner), NEAR (one of
  the last 16 corners) or FAR (label delta to the previous corner). Symbols go to
  per-context static-histogram streams range-coded with constriction; raw bits are packed.

Vertex labels and face order are the input's, so no permutation is needed: the cost of the
input order is part of the rate. `decode_connectivity` validates everything against the
counts of the container header and raises `FormatError` (with the byte offset in the
payload) on any inconsistency.

The per-corner walks of both sides are numba kernels over plain arrays (`_encode_walk`,
`_decode_walk`); the decoder's kernel checks every index it reads and reports errors as
codes, which `decode_adjacency` raises as `FormatError`.
"""

from __future__ import annotations

import numpy as np

from codec.animation import Faces
from codec.connectivity_halfedges import add_face as _add_face
from codec.connectivity_halfedges import open_set as _open_set
from codec.connectivity_labels import decode_labelled, encode_labelled
from codec.connectivity_streams import (
    CORNERS_PER_BYTE,
    EG_ALPHABET,
    BitReader,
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
    unzigzag,
    write_table,
    write_varint,
    zigzag,
)
from codec.connectivity_traversal import decode_traversal, encode_traversal
from codec.format import ConnectivityMethod
from codec.jit import kernel

MAX_VERTICES = 1 << 28
"""Largest vertex count either coder accepts (the decoder allocates O(V) state)."""

MAX_CORNERS = 1 << 30
"""Largest total corner count either coder accepts."""


NEAR = 16
"""NEAR symbols reach back this many corners."""

MAX_ROT = 8
"""Faces with more corners than this are never rotated (no rotation symbol)."""

# corner kinds
K_NEW, K_IN, K_OUT, K_FAR = 0, 1, 2, 3
KIND_ALPHABET = 4 + NEAR  # 4 + d - 1 = NEAR back d corners

# stream ids, in range-coder order
S_SIZE = 0
S_ROT = 1  # S_ROT + (k - 3) for k = 3..MAX_ROT
S_KIND = S_ROT + MAX_ROT - 2  # N_KIND_CTX contexts
N_KIND_CTX = 10  # 5 corner positions x (previous face's last corner NEW or not)
S_NEW = S_KIND + N_KIND_CTX
S_FAR0 = S_NEW + 1
S_FAR1 = S_NEW + 2
N_STREAMS = S_FAR1 + 1


def _alphabet(stream: int) -> int:
    if S_ROT <= stream < S_KIND:
        return stream - S_ROT + 3
    if S_KIND <= stream < S_NEW:
        return KIND_ALPHABET
    return EG_ALPHABET


# ------------------------------------------------------------------------------ public API


def encode_connectivity(
    faces: Faces, n_vertices: int, *, keep_face_order: bool = True
) -> bytes:
    """Payload for `faces` over `n_vertices` vertices: the shortest of RAW, ADJACENCY,
    (for faces in its canonical form, e.g. after codec/reorder.py) TRAVERSAL and, when
    `keep_face_order` is False (format 1.3), LABELLED (docs §7.7: vertex labels kept, the
    faces decoded in another order; `decode_connectivity` of the payload gives that order)."""
    _check_faces(faces, n_vertices)
    raw = encode_raw(faces, n_vertices)
    if faces.count == 0:
        return raw
    best = raw
    adj = encode_adjacency(faces, n_vertices)
    if len(adj) < len(best) and len(faces.indices) <= CORNERS_PER_BYTE * len(adj):
        best = adj
    trav = encode_traversal(faces, n_vertices)  # None unless the faces are in canonical form
    if trav is not None and len(trav) < len(best):
        best = trav
    if not keep_face_order and trav is None:
        lab = encode_labelled(faces, n_vertices)
        if lab is not None and len(lab) < len(best):
            best = lab
    return best


def decode_connectivity(payload: bytes, n_vertices: int, n_faces: int, n_corners: int) -> Faces:
    """Faces from a payload, validated against the header's V, F and total corner count."""
    payload = bytes(payload)
    _check_counts(n_vertices, n_faces, n_corners)
    if not payload:
        raise fail("empty connectivity payload", 0)
    method = payload[0]
    if method == ConnectivityMethod.RAW:
        faces = decode_raw(payload, n_vertices, n_faces, n_corners)
    elif method == ConnectivityMethod.ADJACENCY:
        faces = decode_adjacency(payload, n_vertices, n_faces, n_corners)
    elif method == ConnectivityMethod.TRAVERSAL:
        faces = decode_traversal(payload, n_vertices, n_faces, n_corners)
    elif method == ConnectivityMethod.LABELLED:
        faces = decode_labelled(payload, n_vertices, n_faces, n_corners)
    else:
        raise fail(f"unknown connectivity method {method}", 0)
    return faces


def connectivity_bits_per_vertex(payload: bytes, n_vertices: int) -> float:
    """Rate of a payload in bits per vertex."""
    return 8.0 * len(payload) / max(n_vertices, 1)


# ------------------------------------------------------------------------------ validation


def _check_faces(faces: Faces, n_vertices: int) -> None:
    if not 0 <= n_vertices <= MAX_VERTICES:
        raise ValueError(f"n_vertices {n_vertices} outside [0, {MAX_VERTICES}]")
    sizes = np.asarray(faces.sizes)
    idx = np.asarray(faces.indices)
    if sizes.ndim != 1 or idx.ndim != 1:
        raise ValueError("faces.sizes and faces.indices must be 1-D")
    if not (np.issubdtype(sizes.dtype, np.integer) and np.issubdtype(idx.dtype, np.integer)):
        raise ValueError("faces.sizes and faces.indices must be integer arrays")
    if len(idx) > MAX_CORNERS:
        raise ValueError(f"more than {MAX_CORNERS} corners")
    if len(sizes) and (int(sizes.min()) < 3 or int(sizes.max()) > len(idx)):
        raise ValueError("every face needs at least 3 corners, and at most all of them")
    if int(sizes.sum()) != len(idx):  # cannot overflow now: every size is <= len(idx)
        raise ValueError("face sizes do not add up to the index count")
    if len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= n_vertices):
        raise ValueError(f"a face index lies outside [0, {n_vertices})")


def _check_counts(n_vertices: int, n_faces: int, n_corners: int) -> None:
    if not 0 <= n_vertices <= MAX_VERTICES:
        raise fail(f"vertex count {n_vertices} outside [0, {MAX_VERTICES}]", 0)
    if not 0 <= n_corners <= MAX_CORNERS:
        raise fail(f"corner count {n_corners} outside [0, {MAX_CORNERS}]", 0)
    if n_faces < 0 or 3 * n_faces > n_corners or (n_faces == 0 and n_corners):
        raise fail(f"{n_faces} faces cannot have {n_corners} corners in total", 0)
    if n_corners and n_vertices == 0:
        raise fail("faces over an empty vertex set", 0)


def _width(max_value: int) -> int:
    return 1 if max_value < 1 << 8 else 2 if max_value < 1 << 16 else 4


# ------------------------------------------------------------------------------ RAW


def encode_raw(faces: Faces, n_vertices: int) -> bytes:
    """RAW payload: method, size width (0 = all triangles), index width, sizes, indices."""
    sizes = np.asarray(faces.sizes, dtype=np.int64)
    tri = bool(np.all(sizes == 3))
    sw = 0 if tri else _width(int(sizes.max()))
    iw = _width(max(n_vertices - 1, 0))
    out = bytearray([ConnectivityMethod.RAW, sw, iw])
    if sw:
        out += sizes.astype(f"<u{sw}").tobytes()
    out += np.asarray(faces.indices, dtype=np.int64).astype(f"<u{iw}").tobytes()
    return bytes(out)


def decode_raw(payload: bytes, n_vertices: int, n_faces: int, n_corners: int) -> Faces:
    """Inverse of encode_raw, validated against the counts."""
    if len(payload) < 3:
        raise fail("truncated RAW header", len(payload))
    sw, iw = payload[1], payload[2]
    if sw not in (0, 1, 2, 4):
        raise fail(f"bad RAW size width {sw}", 1)
    if iw not in (1, 2, 4):
        raise fail(f"bad RAW index width {iw}", 2)
    need = 3 + sw * n_faces + iw * n_corners
    if len(payload) != need:
        raise fail(
            f"RAW payload has {len(payload)} bytes, expected {need}", min(len(payload), need)
        )
    pos = 3
    if sw:
        sizes = np.frombuffer(payload, dtype=f"<u{sw}", count=n_faces, offset=pos).astype(np.int64)
        bad = np.flatnonzero(sizes < 3)
        if len(bad):
            raise fail(f"face {int(bad[0])} has {int(sizes[bad[0]])} corners", pos + sw * bad[0])
        if int(sizes.sum()) != n_corners:
            raise fail(f"face sizes add up to {int(sizes.sum())}, not {n_corners}", pos)
        pos += sw * n_faces
    else:
        if 3 * n_faces != n_corners:
            raise fail("RAW says all triangles but the corner count disagrees", 1)
        sizes = np.full(n_faces, 3, dtype=np.int64)
    idx = np.frombuffer(payload, dtype=f"<u{iw}", count=n_corners, offset=pos).astype(np.int64)
    bad = np.flatnonzero(idx >= n_vertices)
    if len(bad):
        raise fail(f"index {int(idx[bad[0]])} >= vertex count {n_vertices}", pos + iw * bad[0])
    return Faces(idx, sizes)


# ------------------------------------------------------------------------------ ADJACENCY


def _eg_stream(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return eg_split(np.asarray(values, dtype=np.int64))


def _rot_counts(sizes: np.ndarray) -> np.ndarray:
    """`(MAX_ROT + 1,)`: entry k (3..MAX_ROT) = number of faces with exactly k corners."""
    return np.bincount(np.minimum(sizes, MAX_ROT + 1), minlength=MAX_ROT + 2)[: MAX_ROT + 1]


def encode_adjacency(faces: Faces, n_vertices: int) -> bytes:
    """ADJACENCY payload (docs/format.md §7.3); the encoder's choices are heuristic."""
    _check_faces(faces, n_vertices)  # the walk kernel indexes without bounds checks
    sizes = np.ascontiguousarray(faces.sizes, dtype=np.int64)
    indices = np.ascontiguousarray(faces.indices, dtype=np.int64)
    streams = _encode_walk(n_vertices, sizes, indices, _open_set(len(indices)))
    return _adjacency_payload(sizes, *streams)


def _adjacency_payload(
    sizes: np.ndarray,
    rot: np.ndarray,
    kind: np.ndarray,
    kind_counts: np.ndarray,
    new_deltas: np.ndarray,
    far0: np.ndarray,
    far1: np.ndarray,
) -> bytes:
    """The ADJACENCY bytes of given walk streams (layout of `_encode_walk`'s outputs).

    sizes `(F,)`; rot: ROT_3..ROT_8 back to back; kind `(C,)`: KIND_0..KIND_9 back to back,
    `kind_counts` `(10,)` symbols each; new_deltas: NEW label deltas (label - previous - 1);
    far0, far1: FAR label deltas.
    """
    rots = np.split(rot, np.cumsum(_rot_counts(sizes)[3:MAX_ROT]))
    kinds = np.split(kind, np.cumsum(kind_counts[:-1]))
    size_b, size_r, size_w = _eg_stream(sizes - 3)
    new_b, new_r, new_w = _eg_stream(zigzag(new_deltas))
    f0_b, f0_r, f0_w = _eg_stream(zigzag(far0))
    f1_b, f1_r, f1_w = _eg_stream(zigzag(far1))
    symbols: list[np.ndarray] = [size_b, *rots, *kinds, new_b, f0_b, f1_b]

    out = bytearray([ConnectivityMethod.ADJACENCY, 0])
    for n in kind_counts.tolist():
        write_varint(out, n)
    streams: list[tuple[np.ndarray, np.ndarray | None]] = []
    for s, sym in enumerate(symbols):
        counts = np.bincount(sym, minlength=_alphabet(s))
        freqs = scale_counts(counts)
        write_table(out, freqs)
        streams.append((sym, quantize(freqs) if len(sym) else None))
    ranged = range_encode(streams)
    write_varint(out, len(ranged))
    out += ranged
    out += pack_bits(
        np.concatenate([size_r, new_r, f0_r, f1_r]), np.concatenate([size_w, new_w, f0_w, f1_w])
    )
    return bytes(out)


def decode_adjacency(payload: bytes, n_vertices: int, n_faces: int, n_corners: int) -> Faces:
    """Inverse of encode_adjacency; every inconsistency raises FormatError."""
    kind_counts, pos = read_envelope(payload, n_corners, "ADJACENCY", N_KIND_CTX)
    if sum(kind_counts) != n_corners:
        raise fail(f"kind counts add up to {sum(kind_counts)}, not {n_corners}", 2)
    tables: list[np.ndarray | None] = []
    table_pos: list[int] = []
    for s in range(N_STREAMS):
        table_pos.append(pos)
        t, pos = read_table(payload, pos, _alphabet(s))
        tables.append(None if t is None else quantize(t))
    nbytes, pos = read_varint(payload, pos, len(payload))
    dec = range_decoder(payload, pos, nbytes)
    range_pos = pos
    bits = BitReader(payload, pos + nbytes)

    def get(s: int, count: int) -> np.ndarray:
        sym = range_decode(dec, tables[s], count, table_pos[s])
        if count and int(sym.max()) >= _alphabet(s):  # cannot happen with a valid table
            raise fail("decoded symbol outside its alphabet", range_pos)
        return sym

    size_b = get(S_SIZE, n_faces)
    sizes = 3 + eg_merge(size_b, bits.read(size_b))
    if n_faces and int(sizes.max()) > n_corners:  # also keeps the sum below from overflowing
        raise fail(f"decoded face size {int(sizes.max())} exceeds {n_corners} corners", range_pos)
    if n_faces and int(sizes.sum()) != n_corners:
        raise fail(f"decoded face sizes add up to {int(sizes.sum())}, not {n_corners}", range_pos)
    rot_counts = _rot_counts(sizes)
    rot = np.concatenate([get(S_ROT + k - 3, int(rot_counts[k])) for k in range(3, MAX_ROT + 1)])
    kinds = [get(S_KIND + c, kind_counts[c]) for c in range(N_KIND_CTX)]
    n_new = sum(int(np.count_nonzero(kd == K_NEW)) for kd in kinds)
    n_far = [int(np.count_nonzero(kd == K_FAR)) for kd in kinds]
    n_far0 = n_far[0] + n_far[5]
    n_far1 = sum(n_far) - n_far0
    new_b = get(S_NEW, n_new)
    f0_b = get(S_FAR0, n_far0)
    f1_b = get(S_FAR1, n_far1)
    new_d = unzigzag(eg_merge(new_b, bits.read(new_b)))
    far0 = unzigzag(eg_merge(f0_b, bits.read(f0_b)))
    far1 = unzigzag(eg_merge(f1_b, bits.read(f1_b)))
    bits.finish()
    new_labels = np.cumsum(new_d + 1) - 1
    if len(new_labels) and (int(new_labels.min()) < 0 or int(new_labels.max()) >= n_vertices):
        raise fail("a new-vertex label lies outside the vertex range", range_pos)

    out = np.empty(n_corners, dtype=np.int64)
    err, face = _decode_walk(
        n_vertices,
        sizes,
        rot,
        np.concatenate(kinds),
        np.asarray(kind_counts, dtype=np.int64),
        new_labels,
        far0,
        far1,
        _open_set(n_corners),
        out,
    )
    if err:
        raise fail(f"{_WALK_ERRORS[err]} (face {face})", range_pos)
    return Faces(out, sizes)


# ------------------------------------------------------------------------------ corner walk
#
# numba kernels over plain arrays; the open half-edges live in codec/connectivity_halfedges.py.

_WALK_ERRORS = {
    1: "corrupt corner stream: a symbol stream ends early",
    2: "corrupt corner stream: IN before any corner",
    3: "corrupt corner stream: OUT at the first corner of a face",
    4: "corrupt corner stream: NEAR reaches before the first corner",
    5: "a decoded index lies outside the vertex range",
    6: "corrupt corner stream: symbols left over after the last face",
    7: "corrupt corner stream: faces overrun the corner count",
    8: "corrupt corner stream: rotation outside the face",
}


@kernel
def _decode_walk(
    nv: int,
    sizes: np.ndarray,
    rot: np.ndarray,
    kind: np.ndarray,
    kind_counts: np.ndarray,
    new_labels: np.ndarray,
    far0: np.ndarray,
    far1: np.ndarray,
    table: np.ndarray,
    out: np.ndarray,
) -> tuple[int, int]:
    """The corner walk of docs §7.3.3: the faces' corners, in input order, into `out` `(C,)`.

    sizes `(F,)`; rot: ROT_3..ROT_8 back to back (one per face with k <= MAX_ROT); kind
    `(C,)`: KIND_0..KIND_9 back to back, `kind_counts` `(10,)` symbols each; new_labels,
    far0, far1: NEW labels, FAR0 and FAR1 deltas; table: empty `_open_set(C)`. Returns
    (0, 0), or (error code, face index) with the code a key of `_WALK_ERRORS`. Every index
    read from an input is checked first, so corrupt streams never index out of bounds.
    """
    oin = np.full(nv, -1, dtype=np.int64)
    oout = np.full(nv, -1, dtype=np.int64)
    rot_pos = np.zeros(MAX_ROT + 1, dtype=np.int64)  # ROT_k starts after ROT_3..ROT_(k-1)
    for f in range(len(sizes)):
        if sizes[f] < MAX_ROT:
            rot_pos[sizes[f] + 1] += 1
    for k in range(4, MAX_ROT + 1):
        rot_pos[k] += rot_pos[k - 1]
    kind_pos = np.zeros(N_KIND_CTX, dtype=np.int64)
    kind_end = np.cumsum(kind_counts)
    kind_pos[1:] = kind_end[:-1]
    g = np.empty(MAX_ROT, dtype=np.int64)
    i_new = 0
    i_far0 = 0
    i_far1 = 0
    base = 0
    lnew = False
    for f in range(len(sizes)):
        k = sizes[f]
        if base + k > len(out):
            return 7, f
        r = 0
        if k <= MAX_ROT:
            if rot_pos[k] >= len(rot):
                return 1, f
            r = rot[rot_pos[k]]
            rot_pos[k] += 1
            if r < 0 or r >= k:
                return 8, f
        pnew = True
        off = 5 if lnew else 0
        for j in range(k):
            c = base + j
            ctx = off if j == 0 else off + (1 if j < k - 1 else 3) + (0 if pnew else 1)
            if kind_pos[ctx] >= kind_end[ctx]:
                return 1, f
            s = kind[kind_pos[ctx]]
            kind_pos[ctx] += 1
            pnew = s == K_NEW
            if s == K_NEW:
                if i_new >= len(new_labels):
                    return 1, f
                x = new_labels[i_new]
                i_new += 1
            elif s == K_IN:
                if c == 0:
                    return 2, f
                x = oin[out[c - 1]]
            elif s == K_OUT:
                if j == 0:
                    return 3, f
                x = oout[out[base]]
            elif s == K_FAR:
                if j == 0:
                    if i_far0 >= len(far0):
                        return 1, f
                    d = far0[i_far0]
                    i_far0 += 1
                else:
                    if i_far1 >= len(far1):
                        return 1, f
                    d = far1[i_far1]
                    i_far1 += 1
                x = (out[c - 1] if c else 0) + d
            else:
                if s - K_FAR > c:
                    return 4, f
                x = out[c - (s - K_FAR)]
            if x < 0 or x >= nv:
                return 5, f
            out[c] = x
        lnew = pnew
        if r:  # the coded corners g are the face rotated left by r: f[i] = g[(i - r) mod k]
            g[:k] = out[base : base + k]
            for i in range(k):
                out[base + i] = g[i - r + (k if i < r else 0)]
        _add_face(table, oin, oout, nv, out[base : base + k])
        base += k
    if base != len(out) or i_new != len(new_labels):
        return 6, len(sizes)
    if i_far0 != len(far0) or i_far1 != len(far1):
        return 6, len(sizes)
    for c in range(N_KIND_CTX):
        if kind_pos[c] != kind_end[c]:
            return 6, len(sizes)
    return 0, 0


@kernel
def _encode_walk(
    nv: int, sizes: np.ndarray, indices: np.ndarray, table: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The encoder's side of the corner walk (docs §7.3.3, choices of §7.3.4).

    sizes `(F,)`, indices `(C,)`: valid faces; table: empty `_open_set(C)`. Returns the
    streams in the layout `_adjacency_payload` takes: rot (ROT_3..ROT_8 back to back), kind
    `(C,)` (KIND_0..KIND_9 back to back), kind_counts `(10,)`, NEW label deltas, FAR0 and
    FAR1 deltas.
    """
    n = len(indices)
    oin = np.full(nv, -1, dtype=np.int64)
    oout = np.full(nv, -1, dtype=np.int64)
    last = np.full(nv, -(1 << 40), dtype=np.int64)  # position of each vertex's latest corner
    seen = np.zeros(nv, dtype=np.bool_)
    rot_face = np.zeros(len(sizes), dtype=np.int64)
    kind_corner = np.empty(n, dtype=np.int64)
    ctx_corner = np.empty(n, dtype=np.int64)
    news = np.empty(n, dtype=np.int64)
    far0 = np.empty(n, dtype=np.int64)
    far1 = np.empty(n, dtype=np.int64)
    n_new = 0
    n_far0 = 0
    n_far1 = 0
    prevnew = -1
    prev = -1  # the last corner in coding order, -1 before the first
    base = 0
    lnew = False  # was the previous face's last coded corner NEW?
    for fi in range(len(sizes)):
        k = sizes[fi]
        r = 0
        if k <= MAX_ROT:  # prefer an IN hit at corner 1, then a first corner among the NEAR
            best = -1
            for rr in range(k):
                a = indices[base + rr]
                if not seen[a]:
                    continue
                b = indices[base + rr + 1] if rr + 1 < k else indices[base]
                score = (2 if oin[a] == b else 0) + (1 if base - last[a] <= NEAR else 0)
                if score > best:
                    best = score
                    r = rr
            rot_face[fi] = r
        first = -1
        pnew = True
        off = 5 if lnew else 0
        for j in range(k):
            x = indices[base + j + r] if j + r < k else indices[base + j + r - k]
            c = base + j
            ctx = off if j == 0 else off + (1 if j < k - 1 else 3) + (0 if pnew else 1)
            ctx_corner[c] = ctx
            if not seen[x]:
                kind_corner[c] = K_NEW
                news[n_new] = x - prevnew - 1
                n_new += 1
                prevnew = x
                seen[x] = True
                pnew = True
            else:
                pnew = False
                if prev >= 0 and oin[prev] == x:
                    kind_corner[c] = K_IN
                elif j and oout[first] == x:
                    kind_corner[c] = K_OUT
                elif c - last[x] <= NEAR:
                    kind_corner[c] = K_FAR + c - last[x]
                elif j:
                    kind_corner[c] = K_FAR
                    far1[n_far1] = x - prev
                    n_far1 += 1
                else:
                    kind_corner[c] = K_FAR
                    far0[n_far0] = x - (prev if prev >= 0 else 0)
                    n_far0 += 1
            if j == 0:
                first = x
            last[x] = c
            prev = x
        for j in range(k):
            last[indices[base + j]] = base + j
        _add_face(table, oin, oout, nv, indices[base : base + k])
        prev = indices[base + k - 1]
        lnew = pnew
        base += k
    # group by stream, keeping the coding order inside each (stable counting sort)
    rot_at = np.zeros(MAX_ROT + 2, dtype=np.int64)
    for fi in range(len(sizes)):
        if sizes[fi] <= MAX_ROT:
            rot_at[sizes[fi] + 1] += 1
    for k in range(4, MAX_ROT + 2):
        rot_at[k] += rot_at[k - 1]
    rot = np.empty(rot_at[MAX_ROT + 1], dtype=np.int64)
    for fi in range(len(sizes)):
        k = sizes[fi]
        if k <= MAX_ROT:
            rot[rot_at[k]] = rot_face[fi]
            rot_at[k] += 1
    kind_counts = np.zeros(N_KIND_CTX, dtype=np.int64)
    for c in range(n):
        kind_counts[ctx_corner[c]] += 1
    kind_at = np.zeros(N_KIND_CTX, dtype=np.int64)
    kind_at[1:] = np.cumsum(kind_counts)[:-1]
    kind = np.empty(n, dtype=np.int64)
    for c in range(n):
        kind[kind_at[ctx_corner[c]]] = kind_corner[c]
        kind_at[ctx_corner[c]] += 1
    return rot, kind, kind_counts, news[:n_new], far0[:n_far0], far1[:n_far1]
