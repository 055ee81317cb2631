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
"""

from __future__ import annotations

import numpy as np

from codec.animation import Faces
from codec.connectivity_streams import (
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
    read_table,
    read_varint,
    scale_counts,
    unzigzag,
    write_table,
    write_varint,
    zigzag,
)
from codec.format import ConnectivityMethod

MAX_VERTICES = 1 << 28
"""Largest vertex count either coder accepts (the decoder allocates O(V) state)."""

MAX_CORNERS = 1 << 30
"""Largest total corner count either coder accepts."""

CORNERS_PER_BYTE = 1024
"""ADJACENCY decoder bound: n_corners <= CORNERS_PER_BYTE * len(payload) (work ~ input)."""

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


def encode_connectivity(faces: Faces, n_vertices: int) -> bytes:
    """Payload for `faces` over `n_vertices` vertices: the smaller of RAW and ADJACENCY."""
    _check_faces(faces, n_vertices)
    raw = encode_raw(faces, n_vertices)
    if faces.count == 0:
        return raw
    adj = encode_adjacency(faces, n_vertices)
    if len(adj) < len(raw) and len(faces.indices) <= CORNERS_PER_BYTE * len(adj):
        return adj
    return raw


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
    if len(sizes) and int(sizes.min()) < 3:
        raise ValueError("every face needs at least 3 corners")
    if int(sizes.sum()) != len(idx):
        raise ValueError("face sizes do not add up to the index count")
    if len(idx) > MAX_CORNERS:
        raise ValueError(f"more than {MAX_CORNERS} corners")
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


def encode_adjacency(faces: Faces, n_vertices: int) -> bytes:
    """ADJACENCY payload (docs/format.md §7.3); the encoder's choices are heuristic."""
    sizes_l = faces.sizes.tolist()
    idx_l = faces.indices.tolist()
    nv = n_vertices
    oin = [-1] * nv
    oout = [-1] * nv
    last = [-(1 << 40)] * nv  # flat position of each vertex's latest corner
    seen = [False] * nv
    opn: dict[int, int] = {}  # open half-edges a -> b, keyed a * nv + b
    rots: list[list[int]] = [[] for _ in range(MAX_ROT - 2)]
    kinds: list[list[int]] = [[] for _ in range(N_KIND_CTX)]
    news: list[int] = []
    far0: list[int] = []
    far1: list[int] = []
    prevnew = -1
    base = 0
    prev = -1  # H[-1]
    lnew = False  # was the previous face's last coded corner NEW?
    for k in sizes_l:
        f = idx_l[base : base + k]
        r = 0
        if k <= MAX_ROT:
            best = -1
            for rr in range(k):
                a = f[rr]
                if not seen[a]:
                    continue
                b = f[rr + 1] if rr + 1 < k else f[0]
                near = base - last[a] <= NEAR
                score = (2 if oin[a] == b else 0) + (1 if near else 0)
                if score > best:
                    best, r = score, rr
            rots[k - 3].append(r)
        g = f[r:] + f[:r] if r else f
        first = -1
        pnew = True
        off = 5 if lnew else 0
        for j in range(k):
            x = g[j]
            c = base + j
            ctx = off + (0 if j == 0 else (1 if j < k - 1 else 3) + (0 if pnew else 1))
            if not seen[x]:
                kinds[ctx].append(K_NEW)
                news.append(x - prevnew - 1)
                prevnew = x
                seen[x] = True
                pnew = True
            else:
                pnew = False
                if prev >= 0 and oin[prev] == x:
                    kinds[ctx].append(K_IN)
                elif j and oout[first] == x:
                    kinds[ctx].append(K_OUT)
                elif c - last[x] <= NEAR:
                    kinds[ctx].append(K_FAR + c - last[x])
                else:
                    kinds[ctx].append(K_FAR)
                    (far1 if j else far0).append(x - (prev if prev >= 0 else 0))
            if j == 0:
                first = x
            last[x] = c
            prev = x
        for j in range(k):
            a = f[j]
            last[a] = base + j
            b = f[j + 1] if j + 1 < k else f[0]
            if opn.pop(b * nv + a, 0):
                if oout[b] == a:
                    oout[b] = -1
                if oin[a] == b:
                    oin[a] = -1
            else:
                opn[a * nv + b] = 1
                oout[a] = b
                oin[b] = a
        prev = f[-1]
        lnew = pnew
        base += k

    size_b, size_r, size_w = _eg_stream(np.asarray(sizes_l, dtype=np.int64) - 3)
    new_b, new_r, new_w = _eg_stream(zigzag(np.asarray(news, dtype=np.int64)))
    f0_b, f0_r, f0_w = _eg_stream(zigzag(np.asarray(far0, dtype=np.int64)))
    f1_b, f1_r, f1_w = _eg_stream(zigzag(np.asarray(far1, dtype=np.int64)))
    symbols: list[np.ndarray] = [size_b]
    symbols += [np.asarray(x, dtype=np.int64) for x in rots]
    symbols += [np.asarray(x, dtype=np.int64) for x in kinds]
    symbols += [new_b, f0_b, f1_b]

    out = bytearray([ConnectivityMethod.ADJACENCY, 0])
    for ks in kinds:
        write_varint(out, len(ks))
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
    if n_corners > CORNERS_PER_BYTE * len(payload):
        raise fail(
            f"{n_corners} corners cannot come from a {len(payload)}-byte ADJACENCY payload", 0
        )
    if len(payload) < 2:
        raise fail("truncated ADJACENCY header", len(payload))
    if payload[1] != 0:
        raise fail(f"unknown ADJACENCY flags {payload[1]}", 1)
    pos = 2
    kind_counts = []
    for _ in range(N_KIND_CTX):
        n, pos = read_varint(payload, pos, n_corners)
        kind_counts.append(n)
    if sum(kind_counts) != n_corners:
        raise fail(f"kind counts add up to {sum(kind_counts)}, not {n_corners}", 2)
    tables: list[np.ndarray | None] = []
    table_pos: list[int] = []
    for s in range(N_STREAMS):
        table_pos.append(pos)
        t, pos = read_table(payload, pos, _alphabet(s))
        tables.append(None if t is None else quantize(t))
    at = pos
    nbytes, pos = read_varint(payload, pos, len(payload))
    dec = range_decoder(payload, pos, nbytes)
    range_pos = pos
    bits = BitReader(payload, pos + nbytes)

    def get(s: int, count: int) -> np.ndarray:
        sym = range_decode(dec, tables[s], count, table_pos[s])
        if count and int(sym.max()) >= _alphabet(s):  # cannot happen with a valid table
            raise fail("decoded symbol outside its alphabet", range_pos)
        return sym

    del at
    size_b = get(S_SIZE, n_faces)
    sizes = 3 + eg_merge(size_b, bits.read(size_b))
    if n_faces and int(sizes.sum()) != n_corners:
        raise fail(f"decoded face sizes add up to {int(sizes.sum())}, not {n_corners}", range_pos)
    rot_counts = np.bincount(np.minimum(sizes, MAX_ROT + 1), minlength=MAX_ROT + 2)
    rots = [get(S_ROT + k - 3, int(rot_counts[k])) for k in range(3, MAX_ROT + 1)]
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

    streams = (rots, kinds, new_labels.tolist(), far0.tolist(), far1.tolist())
    try:
        if bool(np.all(sizes == 3)):
            flat = _walk_triangles(n_vertices, *streams)
        else:
            flat = _walk_polygons(n_vertices, sizes.tolist(), *streams)
    except (IndexError, StopIteration, KeyError) as exc:
        raise fail(f"corrupt corner stream ({type(exc).__name__})", range_pos) from None
    indices = np.asarray(flat, dtype=np.int64)
    if len(indices) != n_corners:
        raise fail("corner streams do not cover every corner", range_pos)
    if n_corners and (int(indices.min()) < 0 or int(indices.max()) >= n_vertices):
        raise fail("a decoded index lies outside the vertex range", range_pos)
    return Faces(indices, sizes.astype(np.int64))


def _exhausted(*its: object) -> None:
    for it in its:
        if next(it, None) is not None:  # type: ignore[call-overload]
            raise StopIteration


def _walk_polygons(
    nv: int,
    sizes: list[int],
    rots: list[np.ndarray],
    kinds: list[np.ndarray],
    new_labels: list[int],
    far0: list[int],
    far1: list[int],
) -> list[int]:
    """Reference corner walk (docs §3.4) for any face sizes."""
    oin = [-1] * nv
    oout = [-1] * nv
    opn: dict[int, int] = {}  # open half-edges a -> b, keyed a * nv + b
    out: list[int] = []
    rot_it = [iter(r.tolist()) for r in rots]
    kind_it = [iter(kd.tolist()) for kd in kinds]
    new_it = iter(new_labels)
    f0_it = iter(far0)
    f1_it = iter(far1)
    lnew = False
    for k in sizes:
        r = next(rot_it[k - 3]) if k <= MAX_ROT else 0
        g: list[int] = []
        pnew = True
        off = 5 if lnew else 0
        for j in range(k):
            ctx = off + (0 if j == 0 else (1 if j < k - 1 else 3) + (0 if pnew else 1))
            s = next(kind_it[ctx])
            pnew = s == K_NEW
            if s == K_NEW:
                x = next(new_it)
            elif s == K_IN:
                x = oin[g[-1] if g else out[-1]]
            elif s == K_OUT:
                if not j:
                    raise IndexError
                x = oout[g[0]]
            elif s == K_FAR:
                p = g[-1] if g else (out[-1] if out else 0)
                x = p + next(f1_it if j else f0_it)
            else:
                d = s - K_FAR
                x = g[j - d] if d <= j else out[j - d]
            g.append(x)
        lnew = pnew
        if r:
            g = g[k - r :] + g[: k - r]
        out.extend(g)
        for j in range(k):
            a = g[j]
            b = g[j + 1] if j + 1 < k else g[0]
            if opn.pop(b * nv + a, 0):
                if oout[b] == a:
                    oout[b] = -1
                if oin[a] == b:
                    oin[a] = -1
            else:
                opn[a * nv + b] = 1
                oout[a] = b
                oin[b] = a
    _exhausted(*rot_it, *kind_it, new_it, f0_it, f1_it)
    return out


def _walk_triangles(
    nv: int,
    rots: list[np.ndarray],
    kinds: list[np.ndarray],
    new_labels: list[int],
    far0: list[int],
    far1: list[int],
) -> list[int]:
    """The same walk as _walk_polygons, unrolled for all-triangle meshes (speed)."""
    oin = [-1] * nv
    oout = [-1] * nv
    opn: dict[int, int] = {}
    pop = opn.pop
    out: list[int] = []
    ext = out.extend
    kit = [iter(kd.tolist()) for kd in kinds]
    ka = tuple(it.__next__ for it in kit[:5])
    kb = tuple(it.__next__ for it in kit[5:])
    lnew = False
    nit = iter(new_labels)
    nn = nit.__next__
    f0i = iter(far0)
    f1i = iter(far1)
    f0 = f0i.__next__
    f1 = f1i.__next__
    rot_list = rots[0].tolist()
    last = 0
    for r in rot_list:
        k0, k1, k2, k3, k4 = kb if lnew else ka
        s = k0()
        if s == 0:
            a = nn()
            s = k1()
        else:
            if s == 1:
                a = oin[out[-1]]
            elif s == 3:
                a = last + f0()
            elif s == 2:
                raise IndexError
            else:
                a = out[3 - s]
            s = k2()
        if s == 0:
            b = nn()
            s = k3()
        else:
            if s == 1:
                b = oin[a]
            elif s == 2:
                b = oout[a]
            elif s == 3:
                b = a + f1()
            elif s == 4:
                b = a
            else:
                b = out[4 - s]
            s = k4()
        if s == 0:
            c = nn()
        elif s == 1:
            c = oin[b]
        elif s == 2:
            c = oout[a]
        elif s == 3:
            c = b + f1()
        elif s == 4:
            c = b
        elif s == 5:
            c = a
        else:
            c = out[5 - s]
        lnew = s == 0
        if r == 1:
            a, b, c = c, a, b
        elif r == 2:
            a, b, c = b, c, a
        ext((a, b, c))
        last = c
        an = a * nv
        bn = b * nv
        cn = c * nv
        if pop(bn + a, 0):
            if oout[b] == a:
                oout[b] = -1
            if oin[a] == b:
                oin[a] = -1
        else:
            opn[an + b] = 1
            oout[a] = b
            oin[b] = a
        if pop(cn + b, 0):
            if oout[c] == b:
                oout[c] = -1
            if oin[b] == c:
                oin[b] = -1
        else:
            opn[bn + c] = 1
            oout[b] = c
            oin[c] = b
        if pop(an + c, 0):
            if oout[a] == c:
                oout[a] = -1
            if oin[c] == a:
                oin[c] = -1
        else:
            opn[cn + a] = 1
            oout[c] = a
            oin[a] = c
    _exhausted(*kit, nit, f0i, f1i)
    return out
