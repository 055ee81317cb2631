"""LABELLED connectivity (docs/format.md §7.7, format 1.3): the TRAVERSAL walk plus the input
vertex labels. Round trips (the input's labels and oriented faces, polygons with their first
corner, faces in the walk's order), rates on the real meshes, hostile payloads, and the JS
decoder on the same vectors."""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from codec.animation import Faces
from codec.connectivity import decode_connectivity, encode_adjacency, encode_connectivity
from codec.connectivity_labels import encode_labelled
from codec.errors import FormatError
from codec.format import ConnectivityMethod
from tests.conftest import DATA_DIR as DATA
from tests.test_connectivity import SEQUENCES, load_obj_faces
from tests.test_connectivity_traversal import meshes

VECTOR_DIR = Path(__file__).parent / "golden" / "vectors" / "connectivity-labelled"


def oriented(f: Faces, polygons_exact: bool = True) -> Counter[tuple[int, ...]]:
    """The faces as a multiset of corner cycles: triangles from their smallest corner (any
    first corner), polygons as they are (their fan triangulation depends on it)."""
    out: Counter[tuple[int, ...]] = Counter()
    idx = np.asarray(f.indices)
    for i in range(f.count):
        c = idx[f.offsets[i] : f.offsets[i + 1]].tolist()
        if len(c) == 3 or not polygons_exact:
            r = c.index(min(c))
            c = c[r:] + c[:r]
        out[tuple(c)] += 1
    return out


def shuffled(faces: Faces, nv: int, seed: int) -> Faces:
    """`faces` with vertices renamed at random and faces shuffled and rotated."""
    rng = np.random.default_rng(seed)
    offs = faces.offsets
    lists = [faces.indices[offs[f] : offs[f + 1]].tolist() for f in range(faces.count)]
    rng.shuffle(lists)
    lists = [c[r:] + c[:r] for c in lists for r in [int(rng.integers(0, len(c)))]]
    perm = rng.permutation(nv)
    return Faces.from_lists([[int(perm[x]) for x in c] for c in lists])


def roundtrip(faces: Faces, nv: int) -> tuple[bytes, Faces]:
    payload = encode_labelled(faces, nv)
    assert payload is not None and payload[0] == ConnectivityMethod.LABELLED
    back = decode_connectivity(payload, nv, faces.count, len(faces.indices))
    return payload, back


@pytest.mark.parametrize("case", range(4))
def test_labels_and_oriented_faces_come_back(case: int) -> None:
    name, faces, nv = meshes()[case]
    for seed in range(3):
        src = faces if seed == 0 else shuffled(faces, nv, seed)
        _, back = roundtrip(src, nv)
        assert oriented(back) == oriented(src), (name, seed)
        assert back.sizes.tolist() != [] and int(back.indices.max()) < nv


def test_face_list_order_is_the_walks_not_the_inputs() -> None:
    _, faces, nv = meshes()[0]
    src = shuffled(faces, nv, 5)
    _, back = roundtrip(src, nv)
    assert back != src and oriented(back) == oriented(src)
    # the decoded faces are a fixed point: coding them again gives the same payload
    assert encode_labelled(back, nv) == encode_labelled(src, nv)


def test_encode_connectivity_picks_it_only_without_face_order() -> None:
    _, faces, nv = meshes()[0]
    src = shuffled(faces, nv, 7)
    kept = encode_connectivity(src, nv)
    assert kept[0] in (ConnectivityMethod.RAW, ConnectivityMethod.ADJACENCY)  # small: RAW
    assert decode_connectivity(kept, nv, src.count, len(src.indices)) == src
    free = encode_connectivity(src, nv, keep_face_order=False)
    assert free[0] == ConnectivityMethod.LABELLED and len(free) < len(kept)


def test_not_applicable_falls_back() -> None:
    faces = Faces.from_lists([[0, 1, 2], [0, 1, 3], [2, 1, 4]])  # (0, 1) in two faces
    assert encode_labelled(faces, 5) is None
    payload = encode_connectivity(faces, 5, keep_face_order=False)
    assert payload[0] != ConnectivityMethod.LABELLED
    assert decode_connectivity(payload, 5, 3, 9) == faces


def test_unused_vertices_and_big_faces() -> None:
    """The mixed mesh (a pentagon, a 10-gon: raw-bit rotation, two components) moved up by 5
    labels over 45 vertices: unused vertices below, between and above the used ones."""
    _, faces, nv = meshes()[3]
    moved = Faces(np.asarray(faces.indices) + 5, faces.sizes)
    for seed in range(4):
        src = moved if seed == 0 else shuffled(moved, nv + 14, seed)
        _, back = roundtrip(src, nv + 14)
        assert oriented(back) == oriented(src), seed


@functools.cache
def real() -> dict[str, tuple[Faces, int, bytes, Faces]]:
    """The real meshes present: faces, V, LABELLED payload, decoded faces."""
    out = {}
    for seq in SEQUENCES:
        if (DATA / seq).is_dir():
            faces, nv = load_obj_faces(seq)
            out[seq] = (faces, nv, *roundtrip(faces, nv))
    return out


def rates() -> dict[str, tuple[float, float]]:
    out = {}
    for seq, (faces, nv, payload, back) in real().items():
        assert oriented(back) == oriented(faces), seq
        out[seq] = (8 * len(payload) / nv, 8 * len(encode_adjacency(faces, nv)) / nv)
    return out


def test_real_meshes_cost_at_most_12_bits_per_vertex() -> None:
    got = rates()
    if not got:
        pytest.skip(f"no real sequences in {DATA}")
    for seq, (lab, adj) in got.items():
        assert lab <= 12.0, (seq, lab)
        assert lab < 0.6 * adj, (seq, lab, adj)


def payloads() -> dict[str, tuple[bytes, dict[str, object]]]:
    """LABELLED payloads of the generated meshes (shuffled) with the Python decoder's faces:
    tests/golden/make_vectors.py writes them for web/test/connectivity-labelled.test.js."""
    out: dict[str, tuple[bytes, dict[str, object]]] = {}
    for name, faces, nv in meshes():
        src = shuffled(faces, nv, 11)
        payload, back = roundtrip(src, nv)
        out[f"labelled-{name}"] = (
            payload,
            {
                "vertices": nv,
                "faces": src.count,
                "corners": len(src.indices),
                "sizes": back.sizes.tolist(),
                "indices": back.indices.tolist(),
            },
        )
    return out


def test_committed_vectors_match_the_encoder() -> None:
    for name, (payload, record) in payloads().items():
        assert (VECTOR_DIR / f"{name}.bin").read_bytes() == payload, name
        assert json.loads((VECTOR_DIR / f"{name}.json").read_text()) == record, name


def test_every_truncation_is_a_format_error() -> None:
    for name, (payload, rec) in payloads().items():
        counts = [int(str(rec[k])) for k in ("vertices", "faces", "corners")]
        for n in range(len(payload)):
            with pytest.raises(FormatError, match=r"byte offset \d+"):
                decode_connectivity(payload[:n], *counts)
        del name


def test_bit_flips_give_format_errors_or_valid_faces() -> None:
    for _, (payload, rec) in payloads().items():
        counts = [int(str(rec[k])) for k in ("vertices", "faces", "corners")]
        bad = bytearray(payload)
        for i in range(len(bad)):
            for b in (0, 3, 7):
                bad[i] ^= 1 << b
                try:
                    f = decode_connectivity(bytes(bad), *counts)
                    assert f.count == counts[1] and len(f.indices) == counts[2]
                    assert int(f.indices.max()) < counts[0]
                except FormatError as e:
                    assert "byte offset" in str(e)
                bad[i] ^= 1 << b


def test_wrong_counts_fail_before_allocating() -> None:
    payload, rec = payloads()["labelled-tube"]
    nv, nf, nc = (int(str(rec[k])) for k in ("vertices", "faces", "corners"))
    with pytest.raises(FormatError, match="cannot come from"):
        decode_connectivity(payload, nv, 1 << 28, 1 << 30)
    with pytest.raises(FormatError):
        decode_connectivity(payload, nv, nf + 1, nc + 3)
    with pytest.raises(FormatError, match="flags"):
        decode_connectivity(payload[:1] + b"\x01" + payload[2:], nv, nf, nc)
    # the embedded payload must be TRAVERSAL's
    n = payload[2]
    with pytest.raises(FormatError, match="not a TRAVERSAL payload"):
        decode_connectivity(payload[:3] + b"\x01" + payload[4:], nv, nf, nc)
    del n


@pytest.mark.skipif(shutil.which("node") is None, reason="node (>= 20) is not installed")
def test_js_decoder_gives_the_same_faces(tmp_path: Path) -> None:
    """web/test/connectivity-labelled.test.js on the committed vectors, the real meshes
    present and random mutations (the same faces as the Python decoder, or both an error)."""
    rng = np.random.default_rng(31)
    cases = payloads()
    for seq, (faces, nv, payload, back) in real().items():
        if True:
            cases[seq] = (payload, {"vertices": nv, "faces": faces.count,
                                    "corners": len(faces.indices), "sizes": back.sizes.tolist(),
                                    "indices": back.indices.tolist()})
    for name, (payload, rec) in list(payloads().items()):
        for i in range(100):
            bad = bytearray(payload)
            for j in rng.integers(2, len(bad), int(rng.integers(1, 4))):
                bad[j] ^= 1 << int(rng.integers(0, 8))
            counts = [int(str(rec[k])) for k in ("vertices", "faces", "corners")]
            try:
                got = decode_connectivity(bytes(bad), *counts)
                r = {**rec, "sizes": got.sizes.tolist(), "indices": got.indices.tolist()}
            except FormatError:
                r = {**rec, "sizes": None, "indices": None}
            cases[f"{name}-mut{i}"] = (bytes(bad), r)
    for name, (payload, rec) in cases.items():
        (tmp_path / f"{name}.bin").write_bytes(payload)
        (tmp_path / f"{name}.json").write_text(json.dumps(rec))
    res = subprocess.run(
        ["node", "--test", "test/connectivity-labelled.test.js"],
        cwd=Path(__file__).parents[1] / "web",
        env={**os.environ, "MESHWAVE_LABELLED_VECTORS": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]


def test_cli_encode_default_and_keep_face_order(tmp_path: Path) -> None:
    """`meshwave encode`: LABELLED in the stream by default, smaller than with
    `--keep-face-order`; the decoded animation has the input's vertex order (positions within
    the KG asked) and the input's oriented faces in another order; --keep-face-order gives the
    input's exact face list."""
    from codec.cli import main
    from codec.container import read_stream_info
    from codec.io import read_animation, write_animation
    from codec.metrics import kg_error
    from codec.sample import sample_animation
    from codec.segments import decode

    anim = sample_animation(frames=10, rings=9, segments=12)
    offs = anim.faces.offsets
    lists = [anim.faces.indices[a:b].tolist() for a, b in zip(offs[:-1], offs[1:], strict=True)]
    anim = type(anim)(anim.positions, Faces.from_lists(lists[::-1]), anim.fps)  # reversed list
    write_animation(anim, str(tmp_path / "in"))
    src = read_animation(tmp_path / "in")
    inp = str(tmp_path / "in")
    assert main(["encode", inp, str(tmp_path / "a.mwv"), "--keep-face-order", "-q"]) == 0
    assert main(["encode", inp, str(tmp_path / "b.mwv"), "-q"]) == 0
    plain, data = (tmp_path / "a.mwv").read_bytes(), (tmp_path / "b.mwv").read_bytes()
    assert read_stream_info(data).chunks[1].payload[0] == ConnectivityMethod.LABELLED
    assert len(data) < len(plain)
    out = decode(data)
    assert out.faces != src.faces and oriented(out.faces) == oriented(src.faces)
    assert kg_error(src.positions, out.positions) <= 0.1
    assert decode(plain).faces == src.faces
