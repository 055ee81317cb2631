"""Mutated files (truncated, bit-flipped, overwritten, spliced) give an InputError or a valid
animation: never another exception, a warning, a hang or a huge allocation."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from codec.errors import InputError
from codec.io import Limits, read_animation, write_animation
from tests.fixtures_io import morph_gltf, polygon_animation, skinned_gltf

CASES_PER_FORMAT = 60
LIMITS = Limits(max_file_bytes=1 << 24, max_position_bytes=1 << 26, max_frames=10_000,
                max_uncompressed_bytes=1 << 24, max_json_bytes=1 << 20)
SPLICES = [b"0", b"9", b"-", b"e", b'"', b"{", b"nan", b"9999999999", b"\xff\xff\xff\x7f", b"/"]


def _sources(d: Path) -> dict[str, tuple[str, bytes]]:
    anim = polygon_animation(frames=4)
    out = {}
    for ext in ("glb", "gltf", "zip", "npz", "pc2", "mdd"):
        write_animation(anim, d / f"src.{ext}")
        out[ext] = (ext, (d / f"src.{ext}").read_bytes())
    out["morph"] = ("glb", morph_gltf(d, "CUBICSPLINE").read_bytes())
    out["skin"] = ("glb", skinned_gltf(d)[0].read_bytes())
    write_animation(anim, d / "frames")
    out["obj"] = ("obj", sorted((d / "frames").iterdir())[0].read_bytes())
    return out


def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    kind = int(rng.integers(4))
    if kind == 0:
        return bytes(b[: int(rng.integers(len(b)))])
    if kind == 1:
        for _ in range(int(rng.integers(1, 8))):
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
    elif kind == 2:
        at, n = int(rng.integers(len(b))), int(rng.integers(1, 16))
        b[at : at + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    else:
        at = int(rng.integers(len(b)))
        b[at:at] = SPLICES[int(rng.integers(len(SPLICES)))]
    return bytes(b)


@pytest.mark.parametrize("fmt", ["glb", "gltf", "zip", "npz", "pc2", "mdd", "morph", "skin",
                                 "obj"])
def test_mutated_files_fail_cleanly(tmp_path: Path, fmt: str) -> None:
    ext, data = _sources(tmp_path)[fmt]
    mesh = tmp_path / "mesh.npz"
    write_animation(polygon_animation(frames=1), mesh)
    rng = np.random.default_rng(sum(map(ord, fmt)))
    outcomes = {"ok": 0, "error": 0}
    for _ in range(CASES_PER_FORMAT):
        p = tmp_path / f"case.{ext}"
        p.write_bytes(_mutate(data, rng))
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                anim = read_animation(p, mesh=mesh if ext in ("pc2", "mdd") else None,
                                      limits=LIMITS)
            except InputError as e:
                assert str(e)  # a message naming the problem
                outcomes["error"] += 1
                continue
        anim.validate()
        outcomes["ok"] += 1
    assert outcomes["error"] > 0  # the mutations do reach the checks


VALUES = [0, 1, -1, 3, 2**31, 2**40, 10**30, -2**63, 0.5, float("nan"), None, True, "x",
          "SCALAR", "VEC4", "MAT4", [], {}, [0], {"a": 1}, 5126, 5121, "CUBICSPLINE", "STEP",
          "weights", "rotation", [1, 2, 3], [0, 0, 0, 0]]


def _json_paths(o, prefix=()):
    yield prefix
    if isinstance(o, dict):
        for k, v in o.items():
            yield from _json_paths(v, (*prefix, k))
    elif isinstance(o, list):
        for i, v in enumerate(o):
            yield from _json_paths(v, (*prefix, i))


@pytest.mark.parametrize("kind", ["written", "morph", "skin"])
def test_gltf_json_with_wrong_values_fails_cleanly(tmp_path: Path, kind: str) -> None:
    import copy
    import json
    import random

    from codec.io.gltf_container import load_gltf
    from tests.fixtures_io import GltfFixture

    if kind == "written":
        write_animation(polygon_animation(frames=4), tmp_path / "src.glb")
        src = tmp_path / "src.glb"
    else:
        src = morph_gltf(tmp_path, "LINEAR") if kind == "morph" else skinned_gltf(tmp_path)[0]
    base = load_gltf(src)
    paths = [p for p in _json_paths(base.gltf) if p and p[0] != "buffers"]
    rnd = random.Random(kind)
    for _ in range(CASES_PER_FORMAT):
        doc = copy.deepcopy(base.gltf)
        for _ in range(rnd.randint(1, 3)):
            path = rnd.choice(paths)
            node = doc
            try:
                for k in path[:-1]:
                    node = node[k]
                node[path[-1]] = rnd.choice(VALUES)
            except (KeyError, IndexError, TypeError):
                pass
        g = GltfFixture()
        g.bin = bytearray(base.glb_bin or b"")
        g.doc = {k: v for k, v in json.loads(json.dumps(doc)).items() if k != "buffers"}
        (tmp_path / "case.glb").write_bytes(g.glb())
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                read_animation(tmp_path / "case.glb", limits=LIMITS).validate()
            except InputError as e:
                assert "case.glb" in str(e)
