"""glTF/GLB: morph and skinned animation baking, quantized and sparse data, the GLB writer."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from codec.animation import Faces
from codec.errors import InputError
from codec.io import read_animation, write_animation
from codec.io.gltf import read_gltf
from codec.io.gltf_container import load_gltf
from tests.fixtures_io import (
    D0,
    D1,
    QUAD,
    GltfFixture,
    morph_gltf,
    polygon_animation,
    skinned_gltf,
    triangle_animation,
)


def _expected_morph(w: np.ndarray) -> np.ndarray:
    return QUAD[None] + w[:, 0, None, None] * D0[None] + w[:, 1, None, None] * D1[None]


def test_morph_linear_at_keyframes_and_at_fps(tmp_path: Path) -> None:
    p = morph_gltf(tmp_path, "LINEAR")
    at_keys = read_animation(p)
    assert at_keys.frames == 3 and at_keys.fps == 1.0
    np.testing.assert_allclose(at_keys.positions, _expected_morph(np.array([[0, 0], [1, 0],
                                                                            [0, 1]])), atol=1e-6)
    sampled = read_animation(p, fps=4)
    t = np.arange(9) / 4
    w = np.stack([np.interp(t, [0, 1, 2], [0, 1, 0]), np.interp(t, [0, 1, 2], [0, 0, 1])], 1)
    assert sampled.frames == 9 and sampled.fps == 4
    np.testing.assert_allclose(sampled.positions, _expected_morph(w), atol=1e-6)
    assert sampled.faces.triangulate().tolist() == [[0, 1, 2], [0, 2, 3]]


def test_morph_step(tmp_path: Path) -> None:
    anim = read_animation(morph_gltf(tmp_path, "STEP"), fps=4)
    t = np.arange(9) / 4
    k = np.minimum(np.floor(t).astype(int), 2)
    w = np.array([[0, 0], [1, 0], [0, 1]], float)[k]
    np.testing.assert_allclose(anim.positions, _expected_morph(w), atol=1e-6)


def test_morph_cubicspline_hermite(tmp_path: Path) -> None:
    # per keyframe: in-tangent (2 weights), value (2), out-tangent (2)
    keys = np.array([
        [[0, 0], [0, 0], [2, 0]],
        [[0.5, 1], [1, 0], [-1, 1]],
        [[0, 0], [0, 1], [0, 0]],
    ], float)
    anim = read_animation(morph_gltf(tmp_path, "CUBICSPLINE", key_values=keys), fps=4)
    w = []
    for t in np.arange(9) / 4:
        k = min(int(t), 1)
        s = t - k
        v0, b0, a1, v1 = keys[k, 1], keys[k, 2], keys[k + 1, 0], keys[k + 1, 1]
        w.append((2 * s**3 - 3 * s**2 + 1) * v0 + (s**3 - 2 * s**2 + s) * b0
                 + (-2 * s**3 + 3 * s**2) * v1 + (s**3 - s**2) * a1)
    np.testing.assert_allclose(anim.positions, _expected_morph(np.array(w)), atol=1e-5)


def test_node_transform_is_applied(tmp_path: Path) -> None:
    p = morph_gltf(tmp_path, "LINEAR", {"translation": [10, 0, 0], "scale": [2, 2, 2]})
    anim = read_animation(p)
    expected = _expected_morph(np.array([[0, 0], [1, 0], [0, 1]], float)) * 2 + [10, 0, 0]
    np.testing.assert_allclose(anim.positions, expected, atol=1e-5)


def _expected_skin(rest: np.ndarray, w1: np.ndarray, t: np.ndarray, angle: np.ndarray,
                   lift: np.ndarray) -> np.ndarray:
    out = []
    for a, h in zip(angle, lift, strict=True):
        r = Rotation.from_euler("z", a, degrees=True).as_matrix()
        child = (rest - [2, 0, 0]) @ r.T + [2, 0, 0]
        blended = (1 - w1)[:, None] * rest + w1[:, None] * child
        out.append(blended + [0, h, 0])
    return np.array(out)


def test_skinned_linear_slerp_and_translation(tmp_path: Path) -> None:
    p, rest, w1 = skinned_gltf(tmp_path)
    anim = read_animation(p, fps=8)
    t = np.arange(9) / 8
    slerp = Slerp([0, 1], Rotation.from_euler("z", [[0], [90]], degrees=True))
    angle = slerp(t).as_euler("xyz", degrees=True)[:, 2]
    np.testing.assert_allclose(anim.positions, _expected_skin(rest, w1, t, angle, t), atol=1e-5)
    assert anim.frames == 9 and anim.faces.count == 8


def test_skinned_cubicspline_with_zero_tangents_is_smoothstep(tmp_path: Path) -> None:
    p, rest, w1 = skinned_gltf(tmp_path, "STEP", "CUBICSPLINE")
    anim = read_animation(p, fps=4)
    t = np.arange(5) / 4
    lift = 3 * t**2 - 2 * t**3
    angle = np.where(t >= 1, 90.0, 0.0)
    np.testing.assert_allclose(anim.positions, _expected_skin(rest, w1, t, angle, lift),
                               atol=1e-5)


def test_quantized_positions_and_sparse_target(tmp_path: Path) -> None:
    g = GltfFixture()
    q = np.array([[0, 0, 0], [32767, 0, 0], [0, 32767, 0], [-32767, -32767, 16384]])
    pos = g.add(q, "VEC3", 5122, normalized=True, min=q.min(0).tolist(), max=q.max(0).tolist())
    idx = g.add(np.array([0, 1, 2, 0, 2, 3]), "SCALAR", 5125)
    sp_idx = g.view(np.array([1, 3], "<u2").tobytes())
    sp_val = g.view(np.array([[0, 0, 1], [0, 0, -2]], "<f4").tobytes())
    g.doc["accessors"].append({"componentType": 5126, "count": 4, "type": "VEC3",
                               "sparse": {"count": 2,
                                          "indices": {"bufferView": sp_idx, "componentType": 5123},
                                          "values": {"bufferView": sp_val}}})
    g.doc.update({
        "extensionsUsed": ["KHR_mesh_quantization"],
        "extensionsRequired": ["KHR_mesh_quantization"],
        "nodes": [{"mesh": 0, "scale": [4, 4, 4]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "indices": idx,
                                    "targets": [{"POSITION": len(g.doc["accessors"]) - 1}]}],
                    "weights": [0.5]}],
    })
    (tmp_path / "q.glb").write_bytes(g.glb())
    anim = read_animation(tmp_path / "q.glb")
    base = np.maximum(q / 32767.0, -1.0)
    base[[1, 3]] += 0.5 * np.array([[0, 0, 1], [0, 0, -2]])
    np.testing.assert_allclose(anim.positions[0], 4 * base, atol=1e-5)
    assert anim.frames == 1


def test_writer_round_trip_keeps_polygons_uvs_and_fps(tmp_path: Path) -> None:
    anim = polygon_animation(frames=7)
    for name in ("a.glb", "a.gltf"):
        write_animation(anim, tmp_path / name)
        back = read_animation(tmp_path / name)
        assert back.faces == anim.faces and back.fps == anim.fps
        np.testing.assert_allclose(back.positions, anim.positions, atol=1e-6)
        np.testing.assert_array_equal(back.uv_indices, anim.uv_indices)
        used = np.unique(anim.uv_indices)
        np.testing.assert_allclose(back.uvs[used], anim.uvs[used], atol=1e-6)


def test_written_glb_base_mesh_matches_trimesh(tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    anim = triangle_animation(frames=3)
    write_animation(anim, tmp_path / "t.glb")
    scene = trimesh.load(tmp_path / "t.glb", process=False)
    mesh = next(iter(scene.geometry.values()))
    np.testing.assert_allclose(mesh.vertices, anim.positions[0], atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, anim.faces.triangulate())


def test_large_sequences_use_sparse_weights(tmp_path: Path, monkeypatch) -> None:
    import codec.io.gltf as g

    monkeypatch.setattr(g, "DENSE_WEIGHTS_MAX_BYTES", 0)
    anim = triangle_animation(frames=6)
    write_animation(anim, tmp_path / "s.glb")
    back = read_gltf(tmp_path / "s.glb")
    np.testing.assert_allclose(back.positions, anim.positions, atol=1e-6)
    doc = load_gltf(tmp_path / "s.glb").gltf
    out = doc["animations"][0]["samplers"][0]["output"]
    assert "sparse" in doc["accessors"][out]


def test_draco_primitive_with_targets_is_rejected(tmp_path: Path) -> None:
    g = GltfFixture()
    pos = g.add(QUAD, "VEC3", min=QUAD.min(0).tolist(), max=QUAD.max(0).tolist())
    view = g.view(b"\0" * 16)
    g.doc.update({
        "extensionsRequired": ["KHR_draco_mesh_compression"],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{
            "attributes": {"POSITION": pos}, "targets": [{"POSITION": pos}],
            "extensions": {"KHR_draco_mesh_compression": {"bufferView": view,
                                                          "attributes": {"POSITION": 0}}}}]}],
    })
    (tmp_path / "d.glb").write_bytes(g.glb())
    with pytest.raises(InputError, match="Draco-compressed primitive with morph targets"):
        read_animation(tmp_path / "d.glb")


def test_draco_primitive_without_targets_is_decoded(tmp_path: Path) -> None:
    dracopy = pytest.importorskip("DracoPy")
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    blob = dracopy.encode(pts, np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    decoded = dracopy.decode(blob)
    pid = next(a["unique_id"] for a in decoded.attributes if a["attribute_type"] == 0)
    g = GltfFixture()
    view = g.view(blob)
    g.doc["accessors"].append({"componentType": 5126, "count": 4, "type": "VEC3",
                               "min": [0, 0, 0], "max": [1, 1, 0]})
    g.doc.update({
        "extensionsRequired": ["KHR_draco_mesh_compression"],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{
            "attributes": {"POSITION": 0},
            "extensions": {"KHR_draco_mesh_compression": {"bufferView": view,
                                                          "attributes": {"POSITION": pid}}}}]}],
    })
    (tmp_path / "d.glb").write_bytes(g.glb())
    anim = read_animation(tmp_path / "d.glb")
    assert anim.faces.count == 2
    tri = anim.positions[0][anim.faces.triangulate()]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose(area.sum(), 1.0, atol=1e-3)


# ------------------------------------------------------------------------ hostile files


def _valid_glb(tmp_path: Path) -> bytes:
    write_animation(triangle_animation(frames=3), tmp_path / "ok.glb")
    return (tmp_path / "ok.glb").read_bytes()


@pytest.mark.parametrize("cut", [3, 11, 19, 40, 0.5, -5])
def test_truncated_glb(tmp_path: Path, cut) -> None:
    data = _valid_glb(tmp_path)
    n = int(len(data) * cut) if isinstance(cut, float) else cut % len(data)
    (tmp_path / "t.glb").write_bytes(data[:n])
    with pytest.raises(InputError, match="t.glb"):
        read_animation(tmp_path / "t.glb")


def _fixture_with(tmp_path: Path, mutate) -> Path:
    g = GltfFixture()
    pos = g.add(QUAD, "VEC3")
    idx = g.add(np.array([0, 1, 2, 0, 2, 3]), "SCALAR", 5123)
    g.doc.update({"nodes": [{"mesh": 0}],
                  "meshes": [{"primitives": [{"attributes": {"POSITION": pos},
                                              "indices": idx}]}]})
    mutate(g)
    p = tmp_path / "h.glb"
    p.write_bytes(g.glb())
    return p


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda g: g.doc["accessors"][0].update(count=10**6), "needs"),
        (lambda g: g.doc["accessors"][0].update(count=10**15), "over the limit"),
        (lambda g: g.doc["accessors"][0].update(byteOffset=40), "needs"),
        (lambda g: g.doc["bufferViews"][0].update(byteOffset=10**9), "past the end"),
        (lambda g: g.doc["bufferViews"][0].update(byteLength=-1), "byteLength"),
        (lambda g: g.doc["accessors"][1].update(count=5), "not a multiple of 3"),
        (lambda g: g.doc["meshes"][0]["primitives"][0].update(indices=9), "accessors index 9"),
        (lambda g: g.doc["nodes"].append({"children": [1]}), "more than one parent"),
        (lambda g: g.doc["accessors"][0].update(type="VEC7"), "unknown type"),
        (lambda g: g.doc.update(extensionsRequired=["EXT_mesh_gpu_instancing"]), "unsupported"),
        (lambda g: g.doc["meshes"][0]["primitives"][0]["attributes"].pop("POSITION"),
         "no POSITION"),
    ],
)
def test_bad_gltf_structure(tmp_path: Path, mutate, needle: str) -> None:
    with pytest.raises(InputError, match="h.glb") as e:
        read_animation(_fixture_with(tmp_path, mutate))
    assert needle in str(e.value)


def test_index_out_of_range_and_nan_positions(tmp_path: Path) -> None:
    g = GltfFixture()
    pos = g.add(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), "VEC3")
    idx = g.add(np.array([0, 1, 2]), "SCALAR", 5123)
    g.doc.update({"nodes": [{"mesh": 0}],
                  "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "indices": idx}]}]})
    (tmp_path / "n.glb").write_bytes(g.glb())
    with pytest.raises(InputError, match="non-finite values \\(vertex 2\\)"):
        read_animation(tmp_path / "n.glb")


def test_glb_claiming_a_1gb_json_chunk_is_rejected_without_reading_it(tmp_path: Path) -> None:
    huge = 1 << 30
    p = tmp_path / "huge.glb"
    with open(p, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, 20 + huge))
        f.write(struct.pack("<II", huge, 0x4E4F534A))
        f.truncate(20 + huge)  # sparse file: nothing is written to disk
    with pytest.raises(InputError, match="exceeds the limit"):
        read_animation(p)
    q = tmp_path / "short.glb"
    q.write_bytes(p.open("rb").read(64))  # header claims 1 GB, file is 64 bytes
    with pytest.raises(InputError, match="truncated"):
        read_animation(q)


def test_gltf_json_of_1gb_whitespace_is_rejected_by_size(tmp_path: Path) -> None:
    import tracemalloc

    p = tmp_path / "ws.gltf"
    with open(p, "wb") as f:
        f.write(b" " * 4096)
        f.truncate(1 << 30)  # a 1 GB JSON file (sparse; the reader must not load it)
    tracemalloc.start()
    with pytest.raises(InputError, match="exceeds the limit"):
        read_animation(p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 16 * 1024**2
    small = tmp_path / "ws2.gltf"
    small.write_bytes(b" " * 200_000 + b'{"asset": {"version": "2.0"}}')
    from codec.io import Limits
    with pytest.raises(InputError, match="exceeds the limit"):
        read_animation(small, limits=Limits(max_json_bytes=100_000))
    with pytest.raises(InputError, match="no triangle mesh"):
        read_animation(small)


def test_deeply_nested_json_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "deep.gltf"
    p.write_bytes(b"[" * 200_000 + b"]" * 200_000)
    with pytest.raises(InputError, match="does not parse"):
        read_animation(p)


def test_node_cycles_long_chains_and_item_limits(tmp_path: Path) -> None:
    from codec.io import Limits

    def chain(g: GltfFixture, n: int, cycle: bool) -> None:
        nodes = [{"children": [i + 1]} for i in range(n - 1)]
        nodes.append({"mesh": 0, "translation": [1, 0, 0], **({"children": [0]} if cycle else {})})
        g.doc["nodes"] = nodes
        g.doc["scenes"] = [{"nodes": [0]}]

    with pytest.raises(InputError, match="cycle"):
        read_animation(_fixture_with(tmp_path, lambda g: chain(g, 50, True)))
    anim = read_animation(_fixture_with(tmp_path, lambda g: chain(g, 3000, False)))
    np.testing.assert_allclose(anim.positions[0], QUAD + [1, 0, 0])
    with pytest.raises(InputError, match="3000 nodes, more than the limit of 1000"):
        read_animation(_fixture_with(tmp_path, lambda g: chain(g, 3000, False)),
                       limits=Limits(max_gltf_items=1000))


def _meshopt_file(tmp_path: Path, meshopt) -> Path:
    g = GltfFixture()
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    idx = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    enc_pos = meshopt.encode_gltf_buffer(pos, "ATTRIBUTES")
    enc_idx = meshopt.encode_gltf_buffer(idx.astype(np.uint32), "TRIANGLES")
    g.view(enc_pos)
    g.view(enc_idx)
    p_at, i_at = (g.doc["bufferViews"][k]["byteOffset"] for k in (0, 1))
    g.doc["bufferViews"] = [
        {"buffer": 1, "byteLength": 48, "byteStride": 12, "extensions": {
            "EXT_meshopt_compression": {"buffer": 0, "byteOffset": p_at,
                                        "byteLength": len(enc_pos), "byteStride": 12,
                                        "count": 4, "mode": "ATTRIBUTES"}}},
        {"buffer": 1, "byteLength": 12, "extensions": {
            "EXT_meshopt_compression": {"buffer": 0, "byteOffset": i_at,
                                        "byteLength": len(enc_idx), "byteStride": 2,
                                        "count": 6, "mode": "TRIANGLES"}}},
    ]
    g.doc["accessors"] = [
        {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
         "min": [0, 0, 0], "max": [1, 1, 0]},
        {"bufferView": 1, "componentType": 5123, "count": 6, "type": "SCALAR"},
    ]
    g.doc.update({
        "extensionsUsed": ["EXT_meshopt_compression"],
        "extensionsRequired": ["EXT_meshopt_compression"],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
    })
    fallback = {"byteLength": 60, "extensions": {"EXT_meshopt_compression": {"fallback": True}}}
    data = g.glb(extra_buffers=[fallback])  # buffer 1: the uncompressed views, not stored
    p = tmp_path / "mo.glb"
    p.write_bytes(data)
    return p


def test_meshopt_compressed_buffer_views(tmp_path: Path) -> None:
    meshopt = pytest.importorskip("meshopt", reason="optional 'meshopt' decoder not installed")
    anim = read_animation(_meshopt_file(tmp_path, meshopt))
    np.testing.assert_array_equal(anim.positions[0], QUAD)
    assert anim.faces.triangulate().tolist() == [[0, 1, 2], [0, 2, 3]]


def test_meshopt_without_decoder_is_a_clear_error(tmp_path: Path, monkeypatch) -> None:
    meshopt = pytest.importorskip("meshopt", reason="needs 'meshopt' to build the fixture")
    p = _meshopt_file(tmp_path, meshopt)
    monkeypatch.setitem(__import__("sys").modules, "meshopt", None)
    with pytest.raises(InputError, match="install the 'meshopt' package"):
        read_animation(p)


def test_vertex_normals_point_outward_and_chunking_is_exact(monkeypatch) -> None:
    trimesh = pytest.importorskip("trimesh")
    import codec.io.gltf as g

    sphere = trimesh.creation.icosphere(subdivisions=2)
    pos = np.stack([sphere.vertices * (1 + 0.1 * k) + [k, 0, 0] for k in range(5)])
    tris = np.asarray(sphere.faces, dtype=np.int64)
    n = g.vertex_normals(pos.astype(np.float32), tris)
    np.testing.assert_allclose(np.linalg.norm(n, axis=2), 1.0, atol=1e-6)
    outward = np.sum(n * (pos - pos.mean(axis=1, keepdims=True)), axis=2)
    assert outward.min() > 0.9
    monkeypatch.setattr(g, "NORMALS_CHUNK_BYTES", 1)
    np.testing.assert_array_equal(g.vertex_normals(pos.astype(np.float32), tris), n)
    flat = g.vertex_normals(np.zeros((1, 3, 3), np.float32), np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(flat[0], [[0, 0, 1]] * 3)  # degenerate: the fallback


def test_two_mesh_nodes_rigid_animation_uvs_and_node_weights(tmp_path: Path) -> None:
    g = GltfFixture()
    pos = g.add(QUAD, "VEC3", min=QUAD.min(0).tolist(), max=QUAD.max(0).tolist())
    uv = g.add(np.array([[0, 0], [1, 0], [1, 0.25], [0, 1]]), "VEC2")
    idx = g.add(np.array([0, 1, 2, 0, 2, 3]), "SCALAR", 5123)
    tgt = g.add(D0, "VEC3")
    times = g.add(np.array([0.0, 0.5, 1.0]), "SCALAR", min=[0.0], max=[1.0])
    moves = g.add(np.array([[0, 0, 0], [0, 0, 3], [0, 0, 6]]), "VEC3")
    prim = {"attributes": {"POSITION": pos, "TEXCOORD_0": uv}, "indices": idx,
            "targets": [{"POSITION": tgt}]}
    g.doc.update({
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [{"mesh": 0}, {"mesh": 0, "weights": [1.0]}],
        "meshes": [{"primitives": [prim], "weights": [0.0]}],
        "animations": [{"samplers": [{"input": times, "output": moves}],
                        "channels": [{"sampler": 0, "target": {"node": 1,
                                                               "path": "translation"}}]}],
    })
    (tmp_path / "two.glb").write_bytes(g.glb())
    anim = read_animation(tmp_path / "two.glb")
    assert anim.frames == 3 and anim.fps == 2.0 and anim.vertices == 8
    np.testing.assert_allclose(anim.positions[:, :4], np.broadcast_to(QUAD, (3, 4, 3)))
    for k, z in enumerate([0, 3, 6]):
        np.testing.assert_allclose(anim.positions[k, 4:], QUAD + D0 + [0, 0, z], atol=1e-6)
    assert anim.faces.triangulate().tolist()[2:] == [[4, 5, 6], [4, 6, 7]]
    np.testing.assert_allclose(anim.uvs[:4], [[0, 1], [1, 1], [1, 0.75], [0, 0]])


def test_gltf_with_external_buffer_and_unsafe_uri(tmp_path: Path) -> None:
    import json

    p = morph_gltf(tmp_path, "LINEAR")
    doc = load_gltf(p).gltf
    blob = load_gltf(p).glb_bin
    assert blob is not None
    (tmp_path / "data.bin").write_bytes(blob)
    doc["buffers"][0]["uri"] = "data.bin"
    (tmp_path / "ext.gltf").write_text(json.dumps(doc))
    np.testing.assert_allclose(read_animation(tmp_path / "ext.gltf").positions,
                               read_animation(p).positions)
    for uri in ("../data.bin", "/etc/passwd", "C:/x.bin"):
        doc["buffers"][0]["uri"] = uri
        (tmp_path / "bad.gltf").write_text(json.dumps(doc))
        with pytest.raises(InputError, match="not a plain relative file"):
            read_animation(tmp_path / "bad.gltf")
    doc["buffers"][0]["uri"] = "missing.bin"
    (tmp_path / "bad.gltf").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="cannot be read"):
        read_animation(tmp_path / "bad.gltf")


def test_aliasing_and_zero_accessors_are_bounded(tmp_path: Path) -> None:
    from codec.io import Limits

    many_targets = _fixture_with(tmp_path, lambda g: g.doc["meshes"][0]["primitives"][0].update(
        targets=[{"POSITION": 0}] * 5000))
    with pytest.raises(InputError, match="morph targets exceeds the limit"):
        read_animation(many_targets, limits=Limits(max_decoded_bytes=100_000))

    def instances(g: GltfFixture) -> None:
        g.doc["nodes"] = [{"mesh": 0} for _ in range(5000)]
    with pytest.raises(InputError, match="positions exceeds the limit"):
        read_animation(_fixture_with(tmp_path, instances), limits=Limits(max_decoded_bytes=100_000))

    def zeros(g: GltfFixture) -> None:
        g.doc["accessors"].append({"componentType": 5126, "count": 10**8, "type": "VEC3"})
        g.doc["meshes"][0]["primitives"][0]["targets"] = [{"POSITION": 2}]
    with pytest.raises(InputError, match="without a buffer view claims"):
        read_animation(_fixture_with(tmp_path, zeros))


@pytest.mark.parametrize("ext", ["glb", "gltf"])
def test_animation_without_faces_round_trips_as_points(tmp_path: Path, ext: str) -> None:
    anim = triangle_animation(frames=6, vertices=40)
    anim.faces = Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))
    anim.fps = 12.0
    write_animation(anim, tmp_path / f"nf.{ext}")
    doc = load_gltf(tmp_path / f"nf.{ext}")
    (prim,) = doc.gltf["meshes"][0]["primitives"]
    assert prim["mode"] == 0 and "indices" not in prim and len(prim["targets"]) == 5
    back = read_animation(tmp_path / f"nf.{ext}")
    assert back.faces.count == 0 and back.fps == 12.0
    np.testing.assert_allclose(back.positions, anim.positions, atol=1e-6)
    one = triangle_animation(frames=1, vertices=5)
    one.faces = anim.faces
    write_animation(one, tmp_path / f"one.{ext}")
    np.testing.assert_allclose(read_animation(tmp_path / f"one.{ext}").positions, one.positions,
                               atol=1e-6)

