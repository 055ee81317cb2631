"""Connectivity coding benchmark: bits per vertex and encode/decode time on the real meshes.

Usage: python -m benchmarks.bench_connectivity [DATA_DIR] [--repeat N] [--streams]

For each sequence folder present it reads the first frame (`v` and `f` lines, `v/vt` faces
taken by their vertex index), and reports for the chosen payload (input order kept) and for
RAW: bytes, bits per vertex, encode and decode CPU time, the same with the face order free
(`keep_face_order=False`: LABELLED, docs/format.md 7.7, vertex order kept)
(time.process_time, best of N after one
untimed call, so the numba kernels' compilation or cache load is excluded); then the same after
`--reorder` (codec/reorder.py: canonical order, TRAVERSAL, docs/format.md 7.6; the encode time
includes the reordering). `--streams` also encodes every whole sequence at the default
settings (KG 0.1 %) with and without --reorder and prints the stream sizes. For comparison
(triangle meshes, DracoPy installed): Draco's edgebreaker at compression level 10 with 1-bit
positions (so the bytes are almost all connectivity; Draco reorders vertices and faces), Draco
with preserve_order=True, and log2(V!) + log2(F!) + F*log2(3): what restoring input order
after a canonical coder costs when the permutations and rotations are coded without any
locality.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.data import data_dir
from codec.animation import Faces
from codec.connectivity import decode_connectivity, encode_connectivity, encode_raw
from codec.format import ConnectivityMethod
from codec.reorder import reorder_faces

SEQUENCES = [
    "horse-gallop",
    "chicken-crossing",
    "samba",
    "horse-collapse",
    "elastic-cow",
    "walking-cat",
]


def first_frame(folder: Path) -> tuple[np.ndarray, Faces]:
    """Positions and faces of the naturally-first OBJ file in `folder`."""

    def key(s: str) -> list[object]:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]

    path = folder / sorted((p.name for p in folder.glob("*.obj")), key=key)[0]
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(t) for t in line.split()[1:4]])
            elif line.startswith("f "):
                faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    return np.array(verts), Faces.from_lists(faces)


def grid(n: int) -> tuple[np.ndarray, Faces]:
    """Row-major n x n quad grid split into triangles."""
    v = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = v[:-1, :-1].ravel(), v[:-1, 1:].ravel(), v[1:, 1:].ravel(), v[1:, :-1].ravel()
    tri = np.stack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)], 1).reshape(-1, 3)
    xy = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1)
    pts = np.concatenate([xy.reshape(-1, 2), np.zeros(((n + 1) ** 2, 1))], 1).astype(float)
    return pts, Faces.from_triangles(tri)


def timed(fn, repeat: int) -> tuple[object, float]:  # type: ignore[no-untyped-def]
    """fn()'s result and its best CPU milliseconds over `repeat` calls after a warm-up call."""
    out = fn()  # compiles the kernels or loads them from the cache
    times = []
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        times.append(time.process_time() - t)
    return out, 1e3 * min(times)  # best of N: least disturbed by other load on the machine


def draco_bytes(pts: np.ndarray, faces: Faces, preserve: bool) -> int | None:
    try:
        import DracoPy  # type: ignore[import-untyped]
    except ImportError:
        return None
    tri = faces.triangulate().astype(np.uint32)
    return len(
        DracoPy.encode(
            pts.astype(np.float32),
            tri,
            quantization_bits=1,
            compression_level=10,
            preserve_order=preserve,
        )
    )


def row(name: str, pts: np.ndarray, faces: Faces, repeat: int) -> str:
    nv = len(pts)
    payload, t_enc = timed(lambda: encode_connectivity(faces, nv), repeat)
    assert isinstance(payload, bytes)
    back, t_dec = timed(
        lambda: decode_connectivity(payload, nv, faces.count, len(faces.indices)), repeat
    )
    assert back == faces, name
    raw = encode_raw(faces, nv)
    perm = (math.lgamma(nv + 1) + math.lgamma(faces.count + 1)) / math.log(2)
    perm += faces.count * math.log2(3)
    cells = [
        name,
        str(nv),
        str(faces.count),
        ConnectivityMethod(payload[0]).name,
        str(len(payload)),
        f"{8 * len(payload) / nv:.2f}",
        f"{8 * len(raw) / nv:.1f}",
        f"{t_enc:.1f}",
        f"{t_dec:.1f}",
    ]

    lab, t_lenc = timed(lambda: encode_connectivity(faces, nv, keep_face_order=False), repeat)
    assert isinstance(lab, bytes)
    back3, t_ldec = timed(
        lambda: decode_connectivity(lab, nv, faces.count, len(faces.indices)), repeat
    )
    assert isinstance(back3, Faces) and back3.count == faces.count
    cells += [
        ConnectivityMethod(lab[0]).name,
        f"{8 * len(lab) / nv:.2f}",
        f"{t_lenc:.1f}",
        f"{t_ldec:.1f}",
    ]

    def reordered() -> bytes:
        got = reorder_faces(faces, nv)
        return encode_connectivity(faces if got is None else got.faces, nv)

    canon, t_renc = timed(reordered, repeat)
    assert isinstance(canon, bytes)
    got = reorder_faces(faces, nv)
    back2, t_rdec = timed(
        lambda: decode_connectivity(canon, nv, faces.count, len(faces.indices)), repeat
    )
    assert got is None or back2 == got.faces, name
    cells += [
        ConnectivityMethod(canon[0]).name,
        f"{8 * len(canon) / nv:.2f}",
        f"{t_renc:.1f}",
        f"{t_rdec:.1f}",
    ]
    if faces.is_triangles:
        d_canon = draco_bytes(pts, faces, False)
        d_keep = draco_bytes(pts, faces, True)
        cells += [
            "-" if d_canon is None else f"{8 * d_canon / nv:.2f}",
            "-" if d_keep is None else f"{8 * d_keep / nv:.2f}",
        ]
    else:
        cells += ["(polygons)", "(polygons)"]
    cells.append(f"{perm / nv:.1f}")
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(data_dir()))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--streams", action="store_true", help="whole streams at KG 0.1 %% too")
    args = ap.parse_args(argv)
    print(
        "| mesh | V | F | method | bytes | bits/vertex | RAW bits/vertex | encode CPU ms "
        "| decode CPU ms | face order free: method | bits/vertex | encode CPU ms "
        "| decode CPU ms | --reorder method | --reorder bits/vertex | --reorder encode CPU ms "
        "| --reorder decode CPU ms "
        "| Draco canonical bpv | Draco preserve_order bpv | uncoded-permutation bpv |"
    )
    print("|" + "---|" * 20)
    pts, faces = grid(100)
    print(row("grid 100x100 (generated)", pts, faces, args.repeat))
    data = Path(args.data)
    for seq in SEQUENCES:
        if not (data / seq).is_dir():
            print(f"| {seq} | (absent: {data / seq}) |", file=sys.stderr)
            continue
        pts, faces = first_frame(data / seq)
        print(row(seq, pts, faces, args.repeat), flush=True)
    if args.streams:
        print()
        print(
            "| sequence | frames x V | stream bytes | face order free (LABELLED) | saved "
            "| --reorder stream bytes | saved | bpvf | free bpvf | --reorder bpvf |"
        )
        print("|" + "---|" * 10)
        for seq in SEQUENCES:
            if (data / seq).is_dir():
                print(stream_row(data / seq), flush=True)
    return 0


def stream_row(folder: Path) -> str:
    """Whole-stream sizes at the default settings (KG 0.1 %): face order kept, face order
    free (LABELLED, docs/format.md 7.7) and --reorder."""
    from codec.io import read_animation
    from codec.segments import encode

    anim = read_animation(folder)
    sizes = [
        len(encode(anim, kg=0.1, jobs=1, keep_face_order=True)),
        len(encode(anim, kg=0.1, jobs=1, keep_face_order=False)),
        len(encode(anim, kg=0.1, jobs=1, reorder=True)),
    ]
    tv = anim.frames * anim.vertices
    return (
        f"| {folder.name} | {anim.frames} x {anim.vertices} | {sizes[0]} | {sizes[1]} "
        f"| {100 * (1 - sizes[1] / sizes[0]):.1f} % | {sizes[2]} "
        f"| {100 * (1 - sizes[2] / sizes[0]):.1f} % | {8 * sizes[0] / tv:.3f} "
        f"| {8 * sizes[1] / tv:.3f} | {8 * sizes[2] / tv:.3f} |"
    )


if __name__ == "__main__":
    raise SystemExit(main())
