"""Small generated animations and file builders shared by the codec.io tests."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from codec.animation import Animation, Faces
from tests.conftest import DATA_DIR
from tests.conftest import need_data as need_data  # re-exported for the codec.io tests

DATA = DATA_DIR  # the real sequences (tests.conftest.real_data_dir)

SEQUENCES = [
    "horse-gallop", "chicken-crossing", "samba", "horse-collapse", "elastic-cow", "walking-cat"
]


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


QUAD = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
D0 = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 0], [0, 0, 0]], dtype=np.float32)
D1 = np.array([[0, 0, 0], [0, 2, 0], [0, 0, 0], [-1, 0, 0]], dtype=np.float32)


def morph_gltf(tmp_path: Path, interpolation: str, node_extra: dict | None = None,
                key_values=None) -> Path:
    """A quad with two morph targets and a `weights` animation (keys at t = 0, 1, 2)."""
    g = GltfFixture()
    pos = g.add(QUAD, "VEC3", min=QUAD.min(0).tolist(), max=QUAD.max(0).tolist())
    idx = g.add(np.array([0, 1, 2, 0, 2, 3]), "SCALAR", 5123)
    t0, t1 = g.add(D0, "VEC3"), g.add(D1, "VEC3")
    times = g.add(np.array([0.0, 1.0, 2.0]), "SCALAR", min=[0.0], max=[2.0])
    keys = key_values if key_values is not None else np.array([[0, 0], [1, 0], [0, 1]], float)
    out = g.add(np.asarray(keys).reshape(-1), "SCALAR")
    g.doc.update({
        "scenes": [{"nodes": [0]}], "scene": 0,
        "nodes": [{"mesh": 0, **(node_extra or {})}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "indices": idx,
                                    "targets": [{"POSITION": t0}, {"POSITION": t1}]}],
                    "weights": [0.0, 0.0]}],
        "animations": [{"samplers": [{"input": times, "output": out,
                                      "interpolation": interpolation}],
                        "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}],
    })
    p = tmp_path / f"morph_{interpolation}.glb"
    p.write_bytes(g.glb())
    return p


def skinned_gltf(tmp_path: Path, rot_interp: str = "LINEAR", root_interp: str = "LINEAR",
                 mesh_translation: float = 100.0) -> tuple[Path, np.ndarray, np.ndarray]:
    """A 10-vertex strip skinned to a root joint (translating) and a child joint at x = 2
    (rotating about z); returns (path, rest positions, child-joint weight per vertex). The
    skinned mesh node's own translation must be ignored (glTF spec)."""
    xs = np.arange(5, dtype=np.float32)
    rest = np.concatenate([np.stack([xs, -0.5 + 0 * xs, 0 * xs], 1),
                           np.stack([xs, 0.5 + 0 * xs, 0 * xs], 1)]).astype(np.float32)
    tris = []
    for i in range(4):
        tris += [[i, i + 1, i + 6], [i, i + 6, i + 5]]
    w1 = np.clip((rest[:, 0] - 1) / 2, 0, 1)  # 0 for x<=1, 0.5 at x=2, 1 for x>=3
    joints = np.tile([0, 1, 0, 0], (10, 1))
    weights = np.stack([1 - w1, w1, 0 * w1, 0 * w1], 1)
    g = GltfFixture()
    attrs = {
        "POSITION": g.add(rest, "VEC3", min=rest.min(0).tolist(), max=rest.max(0).tolist()),
        "JOINTS_0": g.add(joints, "VEC4", 5121),
        "WEIGHTS_0": g.add(weights, "VEC4"),
    }
    idx = g.add(np.array(tris).reshape(-1), "SCALAR", 5123)
    ibm = np.stack([np.eye(4), np.eye(4)])
    ibm[1, 0, 3] = -2.0  # child bind pose is at x = 2
    ibm_acc = g.add(ibm.transpose(0, 2, 1).reshape(2, 16), "MAT4")
    times = g.add(np.array([0.0, 1.0]), "SCALAR", min=[0.0], max=[1.0])
    q = Rotation.from_euler("z", [[0], [90]], degrees=True).as_quat()  # x, y, z, w
    if rot_interp == "CUBICSPLINE":
        rot_vals = np.stack([np.zeros((2, 4)), q, np.zeros((2, 4))], 1).reshape(-1, 4)
    else:
        rot_vals = q
    rot = g.add(rot_vals, "VEC4")
    tr_vals = np.array([[0, 0, 0], [0, 1, 0]], float)
    if root_interp == "CUBICSPLINE":
        tr_vals = np.stack([np.zeros((2, 3)), tr_vals, np.zeros((2, 3))], 1).reshape(-1, 3)
    tr = g.add(tr_vals, "VEC3")
    g.doc.update({
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [{"mesh": 0, "skin": 0, "translation": [mesh_translation, 0, 0]},
                  {"children": [2]}, {"translation": [2, 0, 0]}],
        "skins": [{"joints": [1, 2], "inverseBindMatrices": ibm_acc}],
        "meshes": [{"primitives": [{"attributes": attrs, "indices": idx}]}],
        "animations": [{
            "samplers": [{"input": times, "output": rot, "interpolation": rot_interp},
                         {"input": times, "output": tr, "interpolation": root_interp}],
            "channels": [{"sampler": 0, "target": {"node": 2, "path": "rotation"}},
                         {"sampler": 1, "target": {"node": 1, "path": "translation"}}],
        }],
    })
    p = tmp_path / "skin.glb"
    p.write_bytes(g.glb())
    return p, rest, w1


def node_module(spec: str, name: str) -> Path:
    """Folder of npm package `name` (installing `spec` once into a cache outside the repo:
    `$MESHWAVE_NODE_CACHE`, default `~/.cache/meshwave-node`), or skip saying why."""
    import shutil
    import subprocess

    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip(f"node/npm are not installed: cannot run {name}")
    cache = Path(os.environ.get("MESHWAVE_NODE_CACHE", Path.home() / ".cache" / "meshwave-node"))
    module = cache / "node_modules" / name
    if not (module / "package.json").exists():
        cache.mkdir(parents=True, exist_ok=True)
        try:
            r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--prefix",
                                str(cache), spec], capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            pytest.skip(f"npm install {spec} timed out (no registry access?)")
        if r.returncode != 0 or not (module / "package.json").exists():
            pytest.skip(f"npm install {spec} failed: {r.stderr.strip()[-300:]}")
    return module
