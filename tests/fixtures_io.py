"""Small generated animations and file builders shared by the codec.io tests."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from codec.animation import Animation, Faces

_DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
DATA = Path(os.environ.get("MESHWAVE_DATA", _DEFAULT_DATA))
"""The real public sequences (`../shared/data` beside the repo), when present."""

SEQUENCES = [
    "horse-gallop", "chicken-crossing", "samba", "horse-collapse", "elastic-cow", "walking-cat"
]


def need_data(seq: str) -> Path:
    """The folder of a real sequence, or skip the test saying why."""
    d = DATA / seq
    if not d.is_dir():
        pytest.skip(f"real data folder {d} is absent (see shared/data/SOURCES.md)")
    return d


def polygon_animation(frames: int = 5, seed: int = 0, uvs: bool = True) -> Animation:
    """A mixed polygon mesh (quads, a triangle, a pentagon) plus one unreferenced vertex,
    with per-corner UVs, moving smoothly over `frames` frames (float32 positions)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(9, 3))
    faces = Faces.from_lists([[0, 1, 2, 3], [3, 2, 4], [4, 5, 6, 7, 3], [1, 0, 7, 6]])
    t = np.arange(frames)[:, None, None]
    pos = (base[None] + 0.1 * np.sin(t * 0.7 + base[None])).astype(np.float32)
    anim = Animation(pos, faces, fps=24.0, name="poly")
    if uvs:
        anim.uvs = rng.random((len(faces.indices) + 2, 2)).astype(np.float32)
        anim.uv_indices = np.arange(len(faces.indices), dtype=np.int64)[::-1].copy()
    return anim


def triangle_animation(frames: int = 4, vertices: int = 30, seed: int = 1) -> Animation:
    """A random triangle fan-strip mesh with float32 positions."""
    rng = np.random.default_rng(seed)
    tri = np.array([[i, i + 1, i + 2] for i in range(vertices - 2)], dtype=np.int64)
    pos = rng.normal(size=(frames, vertices, 3)).astype(np.float32)
    return Animation(pos, Faces.from_triangles(tri), fps=30.0, name="tri")


def obj_text(positions: np.ndarray, faces: list[list[str]], extra: str = "", *,
             vts: np.ndarray | None = None, newline: str = "\n") -> bytes:
    """OBJ text from positions, face corner tokens (e.g. `'3/1/2'`) and extra lines."""
    lines = [extra] if extra else []
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(positions, dtype=float).tolist()]
    if vts is not None:
        lines += [f"vt {u!r} {v!r}" for u, v in np.asarray(vts, dtype=float).tolist()]
    lines += ["f " + " ".join(c) for c in faces]
    return (newline.join(lines) + newline).encode()


class GltfFixture:
    """Builds small glTF/GLB files by hand for the reader tests (independent of the writer)."""

    def __init__(self) -> None:
        self.bin = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": []}

    def view(self, data: bytes) -> int:
        self.bin += b"\0" * ((-len(self.bin)) % 4)
        self.doc["bufferViews"].append(
            {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)})
        self.bin += data
        return len(self.doc["bufferViews"]) - 1

    def add(self, arr, atype: str, ctype: int = 5126, **extra) -> int:
        dtype = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1", 5122: "<i2", 5120: "i1"}
        a = np.asarray(arr).astype(dtype[ctype])
        acc = {"bufferView": self.view(a.tobytes()), "componentType": ctype,
               "count": len(a), "type": atype, **extra}
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def glb(self, extra_buffers: list[dict] | None = None) -> bytes:
        """The GLB bytes: buffer 0 is the binary chunk, then `extra_buffers` as given."""
        import json
        import struct

        doc = dict(self.doc)
        blob = bytes(self.bin) + b"\0" * ((-len(self.bin)) % 4)
        doc["buffers"] = [{"byteLength": len(blob)}, *(extra_buffers or [])]
        text = json.dumps(doc).encode()
        text += b" " * ((-len(text)) % 4)
        total = 28 + len(text) + len(blob)
        return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(text), 0x4E4F534A)
                + text + struct.pack("<II", len(blob), 0x004E4942) + blob)
