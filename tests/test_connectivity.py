"""Lossless connectivity coding: round trips, rate bounds, hostile payloads, spec checks."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codec import connectivity as conn
from codec import connectivity_streams as cs
from codec.animation import Faces
from codec.connectivity import decode_connectivity, encode_connectivity
from codec.errors import FormatError
from codec.format import ConnectivityMethod
from tests.conftest import DATA_DIR as DATA  # the real sequences (tests.conftest.real_data_dir)

SEQUENCES = [
    "horse-gallop",
    "chicken-crossing",
    "samba",
    "horse-collapse",
    "elastic-cow",
    "walking-cat",
]


def grid(n: int, m: int) -> tuple[Faces, int]:
    """Row-major (n x m)-quad grid split into triangle pairs."""
    v = np.arange((n + 1) * (m + 1)).reshape(n + 1, m + 1)
    a, b = v[:-1, :-1].ravel(), v[:-1, 1:].ravel()
    c, d = v[1:, 1:].ravel(), v[1:, :-1].ravel()
    tri = np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1).reshape(-1, 3)
    return Faces.from_triangles(tri), (n + 1) * (m + 1)


def quad_grid(n: int, m: int) -> tuple[Faces, int]:
    v = np.arange((n + 1) * (m + 1)).reshape(n + 1, m + 1)
    q = np.stack([v[:-1, :-1], v[:-1, 1:], v[1:, 1:], v[1:, :-1]], -1).reshape(-1, 4)
    return Faces(q.reshape(-1).astype(np.int64), np.full(len(q), 4, dtype=np.int64)), v.size


def roundtrip(faces: Faces, nv: int) -> bytes:
    payload = encode_connectivity(faces, nv)
    back = decode_connectivity(payload, nv, faces.count, len(faces.indices))
    assert back == faces
    return payload


def both_methods(faces: Faces, nv: int) -> None:
    """Each method on its own must round-trip, whichever the encoder would pick."""
    for payload in (conn.encode_raw(faces, nv), conn.encode_adjacency(faces, nv)):
        back = decode_connectivity(payload, nv, faces.count, len(faces.indices))
        assert back == faces


# ------------------------------------------------------------------------ generated meshes


def test_triangle_grid_roundtrip_and_rate() -> None:
    faces, nv = grid(100, 100)
    payload = roundtrip(faces, nv)
    assert payload[0] == ConnectivityMethod.ADJACENCY
    bpv = 8 * len(payload) / nv
    assert bpv < 1.3, bpv  # measured 1.13 bits/vertex


def test_quad_grid_and_mixed_polygons() -> None:
    faces, nv = quad_grid(20, 30)
    assert roundtrip(faces, nv)[0] == ConnectivityMethod.ADJACENCY
    both_methods(faces, nv)
    mixed = Faces.from_lists(
        [[0, 1, 2], [0, 2, 3, 4], [4, 3, 5, 6, 7], [7, 6, 8, 9, 10, 11], [11, 10, 12]]
        + [list(range(13, 13 + 12))]  # a 12-gon: larger than MAX_ROT, never rotated
    )
    both_methods(mixed, 25)


def test_large_polygon_uses_wide_raw_sizes() -> None:
    faces = Faces.from_lists([list(range(300)), [0, 1, 300]])
    both_methods(faces, 301)


def test_non_manifold_duplicates_flips_degenerates() -> None:
    fan = [[0, 1, k] for k in range(2, 8)]  # six faces on edge 0-1
    dup = [[0, 1, 2], [0, 1, 2], [1, 2, 0]]  # duplicate face and a rotated copy
    flipped = [[2, 1, 0], [0, 2, 3], [3, 2, 0]]  # inconsistent orientation
    degenerate = [[4, 4, 5], [5, 6, 5], [7, 7, 7]]  # repeated corners
    faces = Faces.from_lists(fan + dup + flipped + degenerate)
    both_methods(faces, 8)


def test_isolated_and_unreferenced_vertices() -> None:
    faces = Faces.from_lists([[10, 3, 7], [7, 3, 50]])
    both_methods(faces, 1000)  # vertices 0..999, almost all unreferenced


def test_empty_and_single_triangle() -> None:
    empty = Faces(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    assert decode_connectivity(encode_connectivity(empty, 5), 5, 0, 0) == empty
    assert decode_connectivity(encode_connectivity(empty, 0), 0, 0, 0) == empty
    one = Faces.from_triangles(np.array([[2, 0, 1]]))
    both_methods(one, 3)
    roundtrip(one, 3)


def test_random_soups() -> None:
    rng = np.random.default_rng(7)
    for nv, nf in [(5, 40), (300, 200), (5000, 3000)]:
        both_methods(Faces.from_triangles(rng.integers(0, nv, (nf, 3))), nv)
    sizes = rng.integers(3, 12, 500)
    soup = Faces(rng.integers(0, 800, int(sizes.sum())), sizes.astype(np.int64))
    both_methods(soup, 800)


# ------------------------------------------------------------------------ walk kernels


def reference_encode_walk(
    faces: Faces, nv: int
) -> tuple[list[list[int]], list[list[int]], list[int], list[int], list[int]]:
    """Pure-Python encoder walk (docs §7.3.3 with the choices of §7.3.4): the streams
    ROT_3..ROT_8, KIND_0..KIND_9, NEW deltas, FAR0, FAR1 (the pre-numba encoder's loop)."""
    sizes_l = faces.sizes.tolist()
    idx_l = faces.indices.tolist()
    oin, oout = [-1] * nv, [-1] * nv
    last = [-(1 << 40)] * nv
    seen = [False] * nv
    opn: dict[int, int] = {}
    rots: list[list[int]] = [[] for _ in range(conn.MAX_ROT - 2)]
    kinds: list[list[int]] = [[] for _ in range(conn.N_KIND_CTX)]
    news: list[int] = []
    far0: list[int] = []
    far1: list[int] = []
    prevnew, base, prev, lnew = -1, 0, -1, False
    for k in sizes_l:
        f = idx_l[base : base + k]
        r = 0
        if k <= conn.MAX_ROT:
            best = -1
            for rr in range(k):
                a = f[rr]
                if not seen[a]:
                    continue
                b = f[rr + 1] if rr + 1 < k else f[0]
                score = (2 if oin[a] == b else 0) + (1 if base - last[a] <= conn.NEAR else 0)
                if score > best:
                    best, r = score, rr
            rots[k - 3].append(r)
        g = f[r:] + f[:r]
        first, pnew, off = -1, True, 5 if lnew else 0
        for j in range(k):
            x, c = g[j], base + j
            ctx = off + (0 if j == 0 else (1 if j < k - 1 else 3) + (0 if pnew else 1))
            if not seen[x]:
                kinds[ctx].append(conn.K_NEW)
                news.append(x - prevnew - 1)
                prevnew, seen[x], pnew = x, True, True
            else:
                pnew = False
                if prev >= 0 and oin[prev] == x:
                    kinds[ctx].append(conn.K_IN)
                elif j and oout[first] == x:
                    kinds[ctx].append(conn.K_OUT)
                elif c - last[x] <= conn.NEAR:
                    kinds[ctx].append(conn.K_FAR + c - last[x])
                else:
                    kinds[ctx].append(conn.K_FAR)
                    (far1 if j else far0).append(x - (prev if prev >= 0 else 0))
            if j == 0:
                first = x
            last[x] = c
            prev = x
        for j in range(k):
            a, b = f[j], f[(j + 1) % k]
            last[a] = base + j
            if opn.pop(b * nv + a, 0):
                if oout[b] == a:
                    oout[b] = -1
                if oin[a] == b:
                    oin[a] = -1
            else:
                opn[a * nv + b] = 1
                oout[a] = b
                oin[b] = a
        prev, lnew, base = f[-1], pnew, base + k
    return rots, kinds, news, far0, far1


def reference_decode_walk(
    nv: int,
    sizes: list[int],
    rots: list[list[int]],
    kinds: list[list[int]],
    new_labels: list[int],
    far0: list[int],
    far1: list[int],
) -> list[int] | None:
    """Pure-Python corner walk exactly as docs §7.3.3 says; None when it must fail."""
    oin, oout = [-1] * nv, [-1] * nv
    opn: set[tuple[int, int]] = set()
    hist: list[int] = []
    rot_it = [iter(r) for r in rots]
    kind_it = [iter(kd) for kd in kinds]
    new_it, f0_it, f1_it = iter(new_labels), iter(far0), iter(far1)
    lnew = False
    try:
        for k in sizes:
            r = next(rot_it[k - 3]) if k <= conn.MAX_ROT else 0
            g: list[int] = []
            pnew, off = True, 5 if lnew else 0
            for j in range(k):
                ctx = off + (0 if j == 0 else (1 if j < k - 1 else 3) + (0 if pnew else 1))
                s = next(kind_it[ctx])
                pnew = s == conn.K_NEW
                seq = hist + g  # H ++ g[0..j-1]
                if s == conn.K_NEW:
                    x = next(new_it)
                elif s == conn.K_IN:
                    if not seq:
                        return None
                    x = oin[seq[-1]]
                elif s == conn.K_OUT:
                    if j == 0:
                        return None
                    x = oout[g[0]]
                elif s == conn.K_FAR:
                    x = (seq[-1] if seq else 0) + next(f1_it if j else f0_it)
                else:
                    d = s - conn.K_FAR
                    if d > len(seq):
                        return None
                    x = seq[-d]
                if not 0 <= x < nv:
                    return None
                g.append(x)
            lnew = pnew
            f = [g[(i - r) % k] for i in range(k)]
            hist += f
            for i in range(k):
                a, b = f[i], f[(i + 1) % k]
                if (b, a) in opn:
                    opn.remove((b, a))
                    if oout[b] == a:
                        oout[b] = -1
                    if oin[a] == b:
                        oin[a] = -1
                else:
                    opn.add((a, b))
                    oout[a] = b
                    oin[b] = a
    except StopIteration:
        return None
    if any(next(it, None) is not None for it in (*rot_it, *kind_it, new_it, f0_it, f1_it)):
        return None
    return hist


def kernel_streams(faces: Faces, nv: int) -> tuple[np.ndarray, ...]:
    sizes = faces.sizes.astype(np.int64)
    idx = faces.indices.astype(np.int64)
    return conn._encode_walk(nv, sizes, idx, conn._open_set(len(idx)))


def split_streams(
    sizes: np.ndarray, rot: np.ndarray, kind: np.ndarray, kind_counts: np.ndarray
) -> tuple[list[list[int]], list[list[int]]]:
    rots = np.split(rot, np.cumsum(conn._rot_counts(sizes)[3 : conn.MAX_ROT]))
    kinds = np.split(kind, np.cumsum(kind_counts[:-1]))
    return [r.tolist() for r in rots], [kd.tolist() for kd in kinds]


def kernel_decode_walk(
    nv: int, sizes: np.ndarray, rot: np.ndarray, kind: np.ndarray, kind_counts: np.ndarray,
    labels: np.ndarray, far0: np.ndarray, far1: np.ndarray,
) -> tuple[int, np.ndarray]:  # fmt: skip
    out = np.empty(int(kind_counts.sum()), dtype=np.int64)
    err, _ = conn._decode_walk(
        nv, sizes, rot, kind, kind_counts, labels, far0, far1, conn._open_set(len(out)), out
    )
    return err, out


def test_encode_walk_kernel_matches_reference() -> None:
    rng = np.random.default_rng(4)
    g, gnv = grid(9, 7)
    meshes = [(g, gnv), quad_grid(5, 6), *small_meshes()]
    meshes.append((Faces.from_triangles(rng.permutation(g.indices.reshape(-1, 3))), gnv))
    for nv in (3, 30, 400):
        sizes = rng.integers(3, 12, 150)
        meshes.append((Faces(rng.integers(0, nv, int(sizes.sum())), sizes), nv))
    for faces, nv in meshes:
        rot, kind, kind_counts, news, far0, far1 = kernel_streams(faces, nv)
        rots, kinds = split_streams(faces.sizes, rot, kind, kind_counts)
        assert (rots, kinds, news.tolist(), far0.tolist(), far1.tolist()) == reference_encode_walk(
            faces, nv
        )


def test_decode_walk_kernel_matches_reference_on_corrupt_streams() -> None:
    """The kernel and the spec-literal walk agree, symbol streams intact or corrupted."""
    rng = np.random.default_rng(8)
    g, gnv = grid(6, 5)
    base = [(g, gnv), quad_grid(4, 3), *small_meshes()]
    base.append((Faces.from_triangles(rng.permutation(g.indices.reshape(-1, 3))), gnv))
    n_ok = 0
    for trial in range(600):
        faces, nv = base[trial % len(base)]
        sizes = faces.sizes.astype(np.int64)
        rot, kind, kind_counts, news, far0, far1 = kernel_streams(faces, nv)
        rot, kind, far0, far1 = rot.copy(), kind.copy(), far0.copy(), far1.copy()
        labels = np.cumsum(news + 1) - 1
        for _ in range(int(rng.integers(0, 3))):
            what = int(rng.integers(0, 5))
            if what == 0 and len(rot):
                i = int(rng.integers(len(rot)))
                rot[i] = rng.integers(0, 3)  # a valid rotation for every face size
            elif what in (1, 2):
                kind[int(rng.integers(len(kind)))] = rng.integers(0, conn.KIND_ALPHABET)
            elif what == 3 and len(labels):
                labels[int(rng.integers(len(labels)))] = rng.integers(0, nv)
            elif len(far1):
                far1[int(rng.integers(len(far1)))] += rng.integers(-3, 4)
        rots, kinds = split_streams(sizes, rot, kind, kind_counts)
        ref = reference_decode_walk(
            nv, sizes.tolist(), rots, kinds, labels.tolist(), far0.tolist(), far1.tolist()
        )
        err, out = kernel_decode_walk(nv, sizes, rot, kind, kind_counts, labels, far0, far1)
        assert (err == 0) == (ref is not None), trial
        if ref is not None:
            n_ok += 1
            assert out.tolist() == ref
    assert 100 < n_ok < 550  # both outcomes are exercised


def craft(
    sizes: list[int], rot: list[int], kinds: dict[int, list[int]], labels: list[int],
    far0: list[int] = (), far1: list[int] = (),  # type: ignore[assignment]
) -> bytes:  # fmt: skip
    """An ADJACENCY payload with exactly these walk streams (kinds: context -> symbols)."""
    kc = np.array([len(kinds.get(c, [])) for c in range(conn.N_KIND_CTX)], dtype=np.int64)
    kind = np.array(sum((kinds.get(c, []) for c in range(conn.N_KIND_CTX)), []), dtype=np.int64)
    lab = np.asarray(labels, dtype=np.int64)
    deltas = lab - np.concatenate([[-1], lab[:-1]]) - 1
    return conn._adjacency_payload(
        np.asarray(sizes, dtype=np.int64), np.asarray(rot, dtype=np.int64), kind, kc, deltas,
        np.asarray(far0, dtype=np.int64), np.asarray(far1, dtype=np.int64),
    )  # fmt: skip


def test_crafted_corner_streams_raise_format_errors() -> None:
    ok = craft([3, 3], [0, 0], {0: [0], 1: [0], 3: [0], 5: [1], 7: [7], 9: [0]}, [0, 1, 2, 3])
    assert decode_connectivity(ok, 4, 2, 6).as_lists() == [[0, 1, 2], [1, 0, 3]]
    cases = [
        ({0: [1], 1: [0], 3: [0]}, [0, 1], [], "IN before any corner"),
        ({0: [2], 1: [0], 3: [0]}, [0, 1], [], "OUT at the first corner"),
        ({0: [5], 1: [0], 3: [0]}, [0, 1], [], "NEAR reaches before the first corner"),
        ({0: [3], 1: [0], 3: [0]}, [0, 1], [9], "outside the vertex range"),
        ({0: [0], 2: [0], 3: [0]}, [0, 1, 2], [], "ends early"),
        ({0: [0], 1: [0], 3: [0]}, [0, 1, 7], [], "new-vertex label"),
    ]
    for kinds, labels, far0, message in cases:
        payload = craft([3], [0], kinds, labels, far0)
        with pytest.raises(FormatError, match=message) as exc:
            decode_connectivity(payload, 4, 1, 3)
        assert exc.value.offset is not None and 0 < exc.value.offset < len(payload)
    # a face larger than the whole mesh is rejected before the sizes are summed (no overflow)
    huge = craft([3, 2**38, 2**38], [0], {0: [0], 1: [0], 3: [0]}, [0, 1, 2])
    pos, head = 2, bytearray()
    for _ in range(conn.N_KIND_CTX):
        pos = cs.read_varint(huge, pos)[1]
    cs.write_varint(head, 1000)
    huge = huge[:2] + bytes(head) + bytes(conn.N_KIND_CTX - 1) + huge[pos:]  # kinds claim 1000
    with pytest.raises(FormatError, match="face size 274877906944 exceeds 1000 corners"):
        decode_connectivity(huge, 4, 3, 1000)


def test_decode_walk_kernel_rejects_bad_rotation_and_overrun() -> None:
    one = np.array([3], dtype=np.int64)
    kc = np.array([1, 1, 0, 1, 0, 0, 0, 0, 0, 0], dtype=np.int64)
    zeros = np.zeros(3, dtype=np.int64)
    labels = np.arange(3, dtype=np.int64)
    empty = np.zeros(0, dtype=np.int64)
    args = (zeros, kc, labels, empty, empty)
    assert kernel_decode_walk(3, one, np.array([0]), *args)[0] == 0
    assert kernel_decode_walk(3, one, np.array([3]), *args)[0] == 8
    assert kernel_decode_walk(3, one, np.array([-1]), *args)[0] == 8
    out = np.empty(3, dtype=np.int64)
    err, face = conn._decode_walk(
        3, np.array([3, 3]), np.zeros(2, np.int64), *args, conn._open_set(3), out
    )
    assert (err, face) == (7, 1)


def test_encoder_picks_the_smaller_method() -> None:
    rng = np.random.default_rng(1)
    soup = Faces.from_triangles(rng.integers(0, 200, (3, 3)))
    payload = encode_connectivity(soup, 200)
    raw, adj = conn.encode_raw(soup, 200), conn.encode_adjacency(soup, 200)
    assert len(payload) == min(len(raw), len(adj))


def test_encoder_rejects_invalid_faces() -> None:
    with pytest.raises(ValueError):
        encode_connectivity(Faces.from_lists([[0, 1, 5]]), 5)
    with pytest.raises(ValueError):
        encode_connectivity(Faces(np.array([0, 1]), np.array([2])), 5)


@settings(max_examples=60, deadline=None)
@given(
    nv=st.integers(1, 30),
    faces=st.lists(st.lists(st.integers(0, 29), min_size=3, max_size=7), max_size=40),
)
def test_property_random_small_meshes(nv: int, faces: list[list[int]]) -> None:
    faces = [[i % nv for i in f] for f in faces]
    f = Faces.from_lists(faces) if faces else Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))
    if f.count:
        both_methods(f, nv)
    roundtrip(f, nv)


# ------------------------------------------------------------------------ real meshes


def load_obj_faces(seq: str) -> tuple[Faces, int]:
    def key(s: str) -> list[object]:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]

    first = sorted((p.name for p in (DATA / seq).glob("*.obj")), key=key)[0]
    nv = 0
    faces = []
    with open(DATA / seq / first) as fh:
        for line in fh:
            if line.startswith("v "):
                nv += 1
            elif line.startswith("f "):
                faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    return Faces.from_lists(faces), nv


@pytest.mark.parametrize("seq", SEQUENCES)
def test_real_mesh_roundtrip(seq: str) -> None:
    if not (DATA / seq).is_dir():
        pytest.skip(f"real data folder {DATA / seq} is absent")
    faces, nv = load_obj_faces(seq)
    payload = roundtrip(faces, nv)
    assert payload[0] == ConnectivityMethod.ADJACENCY
    # order-preserving rates measured 21-33 bits/vertex; RAW is 71-96
    assert 8 * len(payload) / nv < 36
    assert len(payload) < len(conn.encode_raw(faces, nv)) / 2.5


# ------------------------------------------------------------------------ hostile payloads


def decode_or_format_error(payload: bytes, nv: int, nf: int, nc: int) -> None:
    try:
        out = decode_connectivity(payload, nv, nf, nc)
    except FormatError as exc:
        assert "byte offset" in str(exc)
        return
    assert out.count == nf and len(out.indices) == nc
    assert out.indices.min() >= 0 and out.indices.max() < nv and out.sizes.min() >= 3


def small_meshes() -> list[tuple[Faces, int]]:
    g, nv = grid(4, 5)
    mixed = Faces.from_lists([[0, 1, 2, 3], [3, 2, 4], [4, 2, 5, 6, 7], [1, 0, 8]])
    return [(g, nv), (mixed, 9)]


def test_truncated_payloads() -> None:
    for faces, nv in small_meshes():
        for payload in (conn.encode_adjacency(faces, nv), conn.encode_raw(faces, nv)):
            for n in range(len(payload)):
                with pytest.raises(FormatError):
                    decode_connectivity(payload[:n], nv, faces.count, len(faces.indices))


def test_flipped_bytes_never_crash() -> None:
    rng = np.random.default_rng(5)
    for faces, nv in small_meshes():
        payload = conn.encode_adjacency(faces, nv)
        for i in range(len(payload)):
            for bit in (0, 3, 7):
                bad = bytearray(payload)
                bad[i] ^= 1 << bit
                decode_or_format_error(bytes(bad), nv, faces.count, len(faces.indices))
        for _ in range(200):
            bad = bytearray(payload)
            for j in rng.integers(0, len(bad), 3):
                bad[j] = int(rng.integers(0, 256))
            decode_or_format_error(bytes(bad), nv, faces.count, len(faces.indices))


def test_random_garbage_never_crashes() -> None:
    rng = np.random.default_rng(11)
    for _ in range(300):
        n = int(rng.integers(1, 80))
        blob = bytes([int(rng.integers(0, 2))]) + rng.integers(0, 256, n).astype(np.uint8).tobytes()
        decode_or_format_error(blob, 20, 6, 18)


def test_absurd_counts_rejected() -> None:
    faces, nv = grid(3, 3)
    payload = encode_connectivity(faces, nv)
    f, c = faces.count, len(faces.indices)
    for args in [
        (nv, f, c + 1),
        (nv, f + 1, c),
        (nv, -1, c),
        (nv, f, 2),
        (0, f, c),
        (-5, f, c),
        (nv, 10**9, 3 * 10**9),
        (10**12, f, c),
        (nv, 1, 10**8),
    ]:
        with pytest.raises(FormatError):
            decode_connectivity(payload, *args)
    with pytest.raises(FormatError, match="method"):
        decode_connectivity(bytes([99]) + payload[1:], nv, f, c)
    with pytest.raises(FormatError):
        decode_connectivity(b"", nv, f, c)
    # a tiny ADJACENCY payload may not claim millions of corners (allocation bound)
    adj = conn.encode_adjacency(faces, nv)
    with pytest.raises(FormatError, match="cannot come from"):
        decode_connectivity(adj, nv, 10**6, 3 * 10**6)


# ------------------------------------------------------------------------ spec checks


def reference_range_decode(words: np.ndarray, tables: list[tuple[np.ndarray, int]]) -> list[int]:
    """Pure-Python range decoder exactly as docs/format.md §7.2.3 describes it."""
    mask = (1 << 64) - 1
    w = [int(x) for x in words]
    pos = 0
    point = 0
    for _ in range(2):
        point = (point << 32) | (w[pos] if pos < len(w) else 0)
        pos += 1
    lower, rng = 0, mask
    out = []
    for q, count in tables:
        cdf = np.concatenate([[0], np.cumsum(q)]).tolist()
        for _ in range(count):
            scale = rng >> 24
            quantile = ((point - lower) & mask) // scale
            s = int(np.searchsorted(cdf, quantile, side="right")) - 1
            lower = (lower + scale * cdf[s]) & mask
            rng = scale * (cdf[s + 1] - cdf[s])
            if rng < 1 << 32:
                lower = (lower << 32) & mask
                rng <<= 32
                point = ((point << 32) & mask) | (w[pos] if pos < len(w) else 0)
                pos += 1
            out.append(s)
    return out


def test_spec_quantization_and_range_decoder_match_constriction() -> None:
    rng = np.random.default_rng(2)
    tables = []
    streams = []
    expected = []
    for n, count in [(2, 500), (20, 800), (40, 300), (3, 1)]:
        counts = rng.integers(0, 5000, n)
        counts[0] = 7000
        freqs = cs.scale_counts(counts)
        q = cs.quantize(freqs)
        assert int(q.sum()) == 1 << 24 and int(q.min()) >= 1
        sym = rng.choice(n, count, p=counts / counts.sum())
        streams.append((sym, q))
        tables.append((q, count))
        expected += sym.tolist()
    blob = cs.range_encode(streams)
    words = np.frombuffer(blob, dtype="<u4")
    assert reference_range_decode(words, tables) == expected
    dec = cs.range_decoder(blob, 0, len(blob))
    got = [cs.range_decode(dec, q, c, 0).tolist() for q, c in tables]
    assert sum(got, []) == expected


def test_range_decoder_kernel_matches_constriction_on_random_data() -> None:
    """The numba decoder of §7.2.3 against constriction's own RangeDecoder: random tables and
    symbols (streams split over several calls), bit-flipped sections and random words,
    including the point at which constriction reports invalid data."""
    import constriction  # type: ignore[import-untyped]

    rng = np.random.default_rng(6)
    n_invalid = 0
    for trial in range(400):
        tables = []
        for _ in range(int(rng.integers(1, 5))):
            n = int(rng.integers(2, 41))
            counts = rng.integers(0, 10 ** int(rng.integers(1, 6)), n)
            counts[int(rng.integers(n))] += 1
            tables.append((cs.quantize(cs.scale_counts(counts)), int(rng.integers(0, 200))))
        if trial % 3 == 2:
            words = rng.integers(0, 2**32, int(rng.integers(0, 6)), dtype=np.uint64)
        else:
            streams = [(rng.integers(0, len(q), c), q) for q, c in tables]
            words = np.frombuffer(cs.range_encode(streams), dtype="<u4").astype(np.uint64)
            if trial % 3 == 1 and len(words):
                words[int(rng.integers(len(words)))] ^= 1 << int(rng.integers(32))
            else:
                assert reference_range_decode(words, tables) == sum(
                    (s.tolist() for s, _ in streams), []
                )
        words = words.astype(np.uint32)
        ref: list[list[int] | None] = []
        dec = constriction.stream.queue.RangeDecoder(words)
        for q, c in tables:
            try:
                ref.append(np.asarray(dec.decode(cs.model_of(q), c)).tolist() if c else [])
            except Exception:
                ref.append(None)
                break
        got: list[list[int] | None] = []
        kdec = cs.range_decoder(words.tobytes(), 0, 4 * len(words))
        for q, c in tables:
            try:
                got.append(cs.range_decode(kdec, q, c, 0).tolist())
            except FormatError as exc:
                assert "invalid range-coded data" in str(exc)
                got.append(None)
                break
        assert got == ref, trial
        n_invalid += ref[-1] is None
    assert n_invalid >= 3  # (4 with this seed)


def test_spec_varint_eg_zigzag_bits() -> None:
    out = bytearray()
    for v in (0, 1, 127, 128, 300, 2**40):
        cs.write_varint(out, v)
    pos, vals = 0, []
    for _ in range(6):
        v, pos = cs.read_varint(bytes(out), pos)
        vals.append(v)
    assert vals == [0, 1, 127, 128, 300, 2**40]
    x = np.array([0, 1, 2, 3, 6, 7, 1000, 2**38])
    b, raw, w = cs.eg_split(x)
    assert b.tolist()[:6] == [0, 1, 1, 2, 2, 3]
    assert np.array_equal(cs.eg_merge(b, raw), x)
    d = np.array([0, -1, 1, -2, 2, -(2**30)])
    assert cs.zigzag(d).tolist()[:5] == [0, 1, 2, 3, 4]
    assert np.array_equal(cs.unzigzag(cs.zigzag(d)), d)
    packed = cs.pack_bits(np.array([1, 0b101, 0, 0b11]), np.array([1, 3, 0, 2]))
    assert packed == bytes([0b11011100])
    r = cs.BitReader(packed, 0)
    assert r.read(np.array([1, 3, 0, 2])).tolist() == [1, 5, 0, 3]
    r.finish()


def test_eg_split_pack_bits_and_reader_match_python_reference() -> None:
    rng = np.random.default_rng(12)
    x = np.concatenate([np.arange(70), rng.integers(0, 2 ** rng.integers(1, 39, 500))])
    x = np.concatenate([x, [2**39 - 2, 2**38 - 1, 2**38, 1]])  # 1: a partial last byte
    b, raw, w = cs.eg_split(x)
    assert b.tolist() == [(int(v) + 1).bit_length() - 1 for v in x]
    assert np.array_equal(cs.eg_merge(b, raw), x)
    with pytest.raises(ValueError):
        cs.eg_split(np.array([2**39 - 1]))
    bits = "".join(format(int(v), f"0{n}b") if n else "" for v, n in zip(raw, w, strict=True))
    bits += "0" * (-len(bits) % 8)
    packed = cs.pack_bits(raw, w)
    assert packed == bytes(int(bits[i : i + 8], 2) for i in range(0, len(bits), 8))
    reader = cs.BitReader(b"\x07" + packed, 1)
    assert np.array_equal(reader.read(w[:100]), raw[:100])
    assert np.array_equal(reader.read(w[100:]), raw[100:])
    reader.finish()
    with pytest.raises(FormatError, match="truncated"):
        cs.BitReader(packed[:-1], 0).read(w)
    assert int(w.sum()) % 8
    reader = cs.BitReader(packed[:-1] + bytes([packed[-1] | 1]), 0)
    reader.read(w)
    with pytest.raises(FormatError, match="padding"):
        reader.finish()
