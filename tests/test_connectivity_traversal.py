"""TRAVERSAL connectivity (docs/format.md §7.6) and `--reorder` (codec/reorder.py): round
trips, canonical form, rates on the real meshes, hostile payloads."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codec import connectivity_traversal as ct
from codec.animation import Animation, Faces
from codec.connectivity import decode_connectivity, encode_adjacency, encode_connectivity
from codec.errors import FormatError
from codec.format import ConnectivityMethod
from codec.reorder import reorder_animation, reorder_faces
from codec.sample import sample_animation
from tests.conftest import DATA_DIR as DATA
from tests.test_connectivity import SEQUENCES, grid, load_obj_faces, quad_grid


def mixed_polygons() -> tuple[Faces, int]:
    """Quads, triangles, a pentagon, a 10-gon (SIZE escape), two components sharing no
    vertex, a boundary, and an unused vertex (label 30)."""
    faces = [
        [0, 1, 4, 3],
        [1, 2, 5, 4],
        [3, 4, 7, 6],
        [4, 5, 8],
        [4, 8, 7],
        [2, 9, 10, 11, 5],
        [5, 11, 12, 13, 14, 15, 16, 17, 18, 8],
        [20, 21, 22],
        [22, 21, 23],
        [23, 21, 24, 25],
    ]
    return Faces.from_lists(faces), 31


def meshes() -> list[tuple[str, Faces, int]]:
    tube = sample_animation(frames=2, rings=7, segments=9)
    return [
        ("tube", tube.faces, tube.vertices),
        ("grid", *grid(6, 5)),
        ("quads", *quad_grid(4, 7)),
        ("mixed", *mixed_polygons()),
    ]


def same_mesh(a: Faces, a_nv: int, b: Faces, order: np.ndarray) -> bool:
    """Whether b (vertices renumbered: new i = old order[i]) has a's faces, as sets of
    cyclic corner sequences (winding kept, any first corner)."""

    def canon(f: Faces, rename: np.ndarray | None) -> set[tuple[int, ...]]:
        idx = f.indices if rename is None else rename[f.indices]
        out = set()
        for i in range(f.count):
            c = idx[f.offsets[i] : f.offsets[i + 1]].tolist()
            r = c.index(min(c))
            out.add(tuple(c[r:] + c[:r]))
        return out

    return canon(a, None) == canon(b, order) and len(order) == a_nv


@pytest.mark.parametrize("case", range(4))
def test_reordered_meshes_roundtrip_with_traversal(case: int) -> None:
    name, faces, nv = meshes()[case]
    got = reorder_faces(faces, nv)
    assert got is not None
    assert same_mesh(faces, nv, got.faces, got.vertex_order), name
    assert np.array_equal(np.sort(got.vertex_order), np.arange(nv))
    assert np.array_equal(got.vertex_order[got.faces.indices], faces.indices[got.corner_source])
    payload = ct.encode_traversal(got.faces, nv)
    assert payload is not None and payload[0] == ConnectivityMethod.TRAVERSAL
    back = decode_connectivity(payload, nv, faces.count, len(faces.indices))
    assert back == got.faces
    # the canonical form is a fixed point: reordering it again changes nothing
    again = reorder_faces(got.faces, nv)
    assert again is not None and again.faces == got.faces
    assert np.array_equal(again.vertex_order, np.arange(nv))
    # and the encoder picks the shortest method, which must decode back
    best = encode_connectivity(got.faces, nv)
    assert len(best) <= len(payload)
    assert decode_connectivity(best, nv, faces.count, len(faces.indices)) == got.faces


def test_input_order_never_coded_with_traversal() -> None:
    faces, nv = mixed_polygons()
    perm = np.random.default_rng(3).permutation(nv)
    shuffled = Faces(perm[faces.indices], faces.sizes.copy())
    assert ct.encode_traversal(shuffled, nv) is None  # not canonical: decoding would differ
    assert encode_connectivity(shuffled, nv)[0] != ConnectivityMethod.TRAVERSAL


def test_traversal_does_not_apply_to_duplicate_half_edges() -> None:
    twice = Faces.from_lists([[0, 1, 2], [0, 1, 3]])  # (0, 1) in two faces
    repeat = Faces.from_lists([[0, 1, 2], [2, 1, 3, 1]])  # a face repeating vertex 1
    for faces in (twice, repeat):
        assert reorder_faces(faces, 4) is None
        assert ct.encode_traversal(faces, 4) is None
        back = decode_connectivity(
            encode_connectivity(faces, 4), 4, faces.count, len(faces.indices)
        )
        assert back == faces


def test_reorder_animation_permutes_positions_and_uvs() -> None:
    anim = sample_animation(frames=3, rings=5, segments=6)
    uv_idx = np.arange(len(anim.faces.indices)) % 7
    anim = Animation(anim.positions, anim.faces, anim.fps, np.zeros((7, 2)), uv_idx)
    out = reorder_animation(anim)
    got = reorder_faces(anim.faces, anim.vertices)
    assert got is not None
    assert np.array_equal(out.positions, anim.positions[:, got.vertex_order])
    assert out.uv_indices is not None
    assert np.array_equal(out.uv_indices, uv_idx[got.corner_source])
    assert out.faces == got.faces


def test_encode_with_reorder_decodes_to_the_reordered_animation() -> None:
    from codec.decoder import decode
    from codec.segments import encode

    anim = sample_animation(frames=12, rings=8, segments=10)
    plain = encode(anim, kg=1.0)
    data = encode(anim, kg=1.0, reorder=True)
    ref = reorder_animation(anim)
    dec = decode(data)
    assert dec.faces == ref.faces
    err = np.abs(dec.positions - ref.positions).max()
    assert err < 0.05 * np.abs(ref.positions).max()
    assert len(data) < len(plain)  # connectivity is cheaper in canonical order


@pytest.mark.parametrize("seq", SEQUENCES)
def test_real_meshes_reordered(seq: str) -> None:
    if not (DATA / seq).is_dir():
        pytest.skip(f"real data folder {DATA / seq} is absent")
    faces, nv = load_obj_faces(seq)
    got = reorder_faces(faces, nv)
    assert got is not None
    payload = encode_connectivity(got.faces, nv)
    assert payload[0] == ConnectivityMethod.TRAVERSAL
    assert decode_connectivity(payload, nv, faces.count, len(faces.indices)) == got.faces
    # measured 2.38-3.68 bits/vertex; ADJACENCY in input order 21.6-32.6
    assert 8 * len(payload) / nv < 5
    assert len(payload) < len(encode_adjacency(got.faces, nv))
    assert len(payload) < len(encode_adjacency(faces, nv)) / 4  # ADJACENCY, input order


# ------------------------------------------------------------------------ hostile payloads


def check(payload: bytes, nv: int, nf: int, nc: int) -> str:
    """'ok' (valid faces of the declared shape) or 'error' (a FormatError naming the offset)."""
    try:
        out = decode_connectivity(payload, nv, nf, nc)
    except FormatError as exc:
        assert "byte offset" in str(exc)
        return "error"
    assert out.count == nf and len(out.indices) == nc and int(out.sizes.sum()) == nc
    assert out.indices.min() >= 0 and out.indices.max() < nv and out.sizes.min() >= 3
    return "ok"


def traversal_payloads() -> list[tuple[bytes, Faces, int]]:
    out = []
    for _, faces, nv in meshes()[:2] + meshes()[3:]:
        got = reorder_faces(faces, nv)
        assert got is not None
        payload = ct.encode_traversal(got.faces, nv)
        assert payload is not None
        out.append((payload, got.faces, nv))
    return out


def test_truncated_traversal_payloads() -> None:
    for payload, faces, nv in traversal_payloads():
        for n in range(len(payload)):
            assert check(payload[:n], nv, faces.count, len(faces.indices)) == "error", n


def test_every_bit_flip_of_a_traversal_payload() -> None:
    for payload, faces, nv in traversal_payloads():
        bad = bytearray(payload)
        for i in range(len(bad)):
            for bit in range(8):
                bad[i] ^= 1 << bit
                check(bytes(bad), nv, faces.count, len(faces.indices))
                bad[i] ^= 1 << bit


def test_garbage_and_absurd_counts() -> None:
    rng = np.random.default_rng(17)
    for _ in range(300):
        n = int(rng.integers(1, 120))
        blob = bytes([2]) + rng.integers(0, 256, n).astype(np.uint8).tobytes()
        check(blob, 20, 6, 18)
    payload, faces, nv = traversal_payloads()[0]
    # corner counts beyond the density bound are refused before any allocation
    with pytest.raises(FormatError, match="cannot come from"):
        decode_connectivity(payload, nv, 1 << 28, 1 << 30)
    # a SIZE count far beyond C is refused at its varint
    bad = bytes([2, 0]) + bytes([0xFF, 0xFF, 0xFF, 0x7F]) + payload[3:]
    with pytest.raises(FormatError, match="byte offset 2"):
        decode_connectivity(bad, nv, faces.count, len(faces.indices))
    # wrong face count: the traversal ends early or leaves symbols
    assert check(payload, nv, faces.count + 1, len(faces.indices) + 3) == "error"
    half = faces.count // 2  # a prefix of the faces: its symbols leave range-coded words
    assert check(payload, nv, half, int(faces.sizes[:half].sum())) == "error"
    with pytest.raises(FormatError, match="flags"):
        decode_connectivity(
            payload[:1] + b"\x01" + payload[2:], nv, faces.count, len(faces.indices)
        )


# ------------------------------------------------------------------------ JS decoder


def connectivity_vectors(extra: bool = False) -> dict[str, tuple[bytes, dict[str, object]]]:
    """TRAVERSAL payloads of the generated meshes (and, with `extra`, the real ones present)
    with the Python decoder's faces: tests/golden/make_vectors.py writes them for the JS
    decoder's tests (web/test/connectivity-traversal.test.js)."""
    cases = [(name, faces, nv) for name, faces, nv in meshes()]
    cases.append(("grid-40x30", *grid(40, 30)))
    if extra:
        for seq in SEQUENCES:
            if (DATA / seq).is_dir():
                cases.append((seq, *load_obj_faces(seq)))
    out: dict[str, tuple[bytes, dict[str, object]]] = {}
    for name, faces, nv in cases:
        got = reorder_faces(faces, nv)
        assert got is not None
        payload = ct.encode_traversal(got.faces, nv)
        assert payload is not None
        back = decode_connectivity(payload, nv, faces.count, len(faces.indices))
        record = {
            "vertices": nv,
            "faces": faces.count,
            "corners": len(faces.indices),
            "sizes": back.sizes.tolist(),
            "indices": back.indices.tolist(),
        }
        out[f"traversal-{name}"] = (payload, record)
    return out


def test_committed_connectivity_vectors_match_the_encoder() -> None:
    """tests/golden/vectors/connectivity holds exactly what the encoder writes today."""
    folder = Path(__file__).parent / "golden" / "vectors" / "connectivity"
    for name, (payload, record) in connectivity_vectors().items():
        assert (folder / f"{name}.bin").read_bytes() == payload, name
        assert json.loads((folder / f"{name}.json").read_text()) == record, name


@pytest.mark.skipif(shutil.which("node") is None, reason="node (>= 20) is not installed")
def test_js_decoder_gives_the_same_faces(tmp_path: Path) -> None:
    """The JS decoder on the committed vectors, the real meshes present and random mutations
    of the committed payloads (same faces or both an error; the node test also flips every
    bit and truncates every payload of the committed ones)."""
    for name, (payload, record) in connectivity_vectors(extra=True).items():
        (tmp_path / f"{name}.bin").write_bytes(payload)
        (tmp_path / f"{name}.json").write_text(json.dumps(record))
    # mutated payloads with the Python decoder's outcome: the JS decoder must agree on each
    # (the same faces, or an error)
    rng = np.random.default_rng(23)
    for name, (payload, record) in connectivity_vectors().items():
        for i in range(150):
            bad = bytearray(payload)
            for j in rng.integers(2, len(bad), int(rng.integers(1, 4))):
                bad[j] ^= 1 << int(rng.integers(0, 8))
            try:
                counts = [int(str(record[k])) for k in ("vertices", "faces", "corners")]
                got = decode_connectivity(bytes(bad), *counts)
                rec = {**record, "sizes": got.sizes.tolist(), "indices": got.indices.tolist()}
            except FormatError:
                rec = {**record, "sizes": None, "indices": None}
            (tmp_path / f"{name}-mut{i}.bin").write_bytes(bytes(bad))
            (tmp_path / f"{name}-mut{i}.json").write_text(json.dumps(rec))
    res = subprocess.run(
        ["node", "--test", "test/connectivity-traversal.test.js"],
        cwd=Path(__file__).parents[1] / "web",
        env={**os.environ, "MESHWAVE_CONN_VECTORS": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]


def test_cli_encode_reorder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`meshwave encode --reorder`: the stream decodes to the reordered mesh, smaller than
    without the flag; the KG it reports is against the reordered input."""
    from codec.cli import main
    from codec.decoder import decode
    from codec.io import read_animation, write_animation

    anim = sample_animation(frames=10, rings=9, segments=12)
    write_animation(anim, str(tmp_path / "in"))
    src = read_animation(tmp_path / "in")
    assert main(["encode", str(tmp_path / "in"), str(tmp_path / "a.mwv"), "-q"]) == 0
    assert main(["encode", str(tmp_path / "in"), str(tmp_path / "b.mwv"), "--reorder", "-q"]) == 0
    out = capsys.readouterr().out
    kg = float(out.strip().splitlines()[-1].split("KG ")[1].split(" %")[0])
    assert 0 < kg <= 0.1
    plain = (tmp_path / "a.mwv").read_bytes()
    data = (tmp_path / "b.mwv").read_bytes()
    assert len(data) < len(plain)
    assert decode(data).faces == reorder_animation(src).faces
    # (format 1.3's default, LABELLED: the input's oriented faces, in another order)
    assert same_mesh(src.faces, src.vertices, decode(plain).faces, np.arange(src.vertices))


def test_random_submeshes_shuffled_roundtrip() -> None:
    """Random parts of generated meshes (holes, islands, bow-tie vertices), vertices and faces
    shuffled and faces rotated: --reorder then TRAVERSAL gives the same mesh back."""
    rng = np.random.default_rng(29)
    bases = [(faces, nv) for _, faces, nv in meshes()]
    bowtie = Faces.from_lists([[0, 1, 2], [0, 3, 4], [0, 2, 5], [0, 4, 6], [7, 8, 9, 10]])
    bases.append((bowtie, 12))
    for trial in range(40):
        faces, nv = bases[trial % len(bases)]
        keep = np.flatnonzero(rng.random(faces.count) < 0.8)
        if len(keep) == 0:
            continue
        lists = [faces.indices[faces.offsets[f] : faces.offsets[f + 1]].tolist() for f in keep]
        rng.shuffle(lists)
        lists = [c[r:] + c[:r] for c in lists for r in [int(rng.integers(0, len(c)))]]
        perm = rng.permutation(nv)
        sub = Faces.from_lists([[int(perm[x]) for x in c] for c in lists])
        got = reorder_faces(sub, nv)
        assert got is not None
        assert same_mesh(sub, nv, got.faces, got.vertex_order)
        payload = encode_connectivity(got.faces, nv)
        assert decode_connectivity(payload, nv, sub.count, len(sub.indices)) == got.faces
        trav = ct.encode_traversal(got.faces, nv)
        assert trav is not None
        assert decode_connectivity(trav, nv, sub.count, len(sub.indices)) == got.faces


def test_high_degree_vertex_and_huge_face_stay_linear() -> None:
    """A fan of 100 000 triangles around one vertex, closed by one 100 000-gon: the encoder's
    checks and lookups are O(C) (quadratic ones would take hours here)."""
    n = 100_000
    ring = np.arange(1, n + 1)
    fan = np.stack([np.zeros(n, dtype=np.int64), ring, np.roll(ring, -1)], 1).reshape(-1)
    cap = ring[::-1]  # the other side of the ring, opposite winding
    faces = Faces(np.concatenate([fan, cap]), np.concatenate([np.full(n, 3), [n]]))
    got = reorder_faces(faces, n + 1)
    assert got is not None
    assert got.faces.sizes[0] == n or got.faces.count == n + 1
    # so regular that TRAVERSAL's payload breaks the density bound (C <= 1024 bytes): RAW
    assert ct.encode_traversal(got.faces, n + 1) is None
    payload = encode_connectivity(got.faces, n + 1)
    assert decode_connectivity(payload, n + 1, faces.count, len(faces.indices)) == got.faces


def test_cli_reorder_on_a_mesh_it_does_not_apply_to(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from codec.cli import main
    from codec.decoder import decode
    from codec.io import write_animation

    faces = Faces.from_lists([[0, 1, 2], [0, 1, 3], [2, 1, 4]])  # (0, 1) twice
    t = np.arange(6, dtype=np.float32)[:, None, None]
    pos = np.random.default_rng(2).random((1, 5, 3)).astype(np.float32) + 0.01 * t
    write_animation(Animation(pos, faces, 30.0), str(tmp_path / "in"))
    assert main(["encode", str(tmp_path / "in"), str(tmp_path / "o.mwv"), "--reorder", "-q"]) == 0
    assert "does not apply" in capsys.readouterr().err
    assert decode((tmp_path / "o.mwv").read_bytes()).faces == faces
