"""Lossless connectivity coding: round trips, rate bounds, hostile payloads, spec checks."""

from __future__ import annotations

import os
import re
from pathlib import Path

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

if "MESHWAVE_DATA" in os.environ:
    DATA = Path(os.environ["MESHWAVE_DATA"])
else:
    DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
    if not DATA.is_dir():
        DATA = Path("/work/shared/data")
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


def test_triangle_fast_path_matches_polygon_walk(monkeypatch: pytest.MonkeyPatch) -> None:
    """The unrolled triangle walk and the reference walk implement the same spec."""
    faces, nv = grid(12, 9)
    rng = np.random.default_rng(3)
    shuffled = Faces.from_triangles(rng.permutation(faces.indices.reshape(-1, 3)))
    for f in (faces, shuffled):
        payload = conn.encode_adjacency(f, nv)
        fast = decode_connectivity(payload, nv, f.count, len(f.indices))

        def slow(nv_: int, *streams: object, nf: int = f.count) -> list[int]:
            return conn._walk_polygons(nv_, [3] * nf, *streams)  # type: ignore[arg-type]

        monkeypatch.setattr(conn, "_walk_triangles", slow)
        assert decode_connectivity(payload, nv, f.count, len(f.indices)) == fast == f
        monkeypatch.undo()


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
