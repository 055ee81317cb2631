"""glTF 2.0 / GLB animations: baked to per-frame positions on read, morph-per-frame on write.

Reading evaluates the scene at each frame: node TRS animation, morph-target `weights`
channels and linear-blend skinning, for every mesh primitive in the scene (concatenated into
one vertex array), in world space. Frames are the animation's keyframes when they are evenly
spaced, else a uniform sampling at `fps` (default 30) over the animation's time range.

Writing produces a viewer-playable GLB (or a `.gltf` with an embedded buffer): the first frame
is the base mesh, every later frame one morph target (position and normal deltas), and a
LINEAR `weights` animation steps through them at the sequence's fps. UV seams are split into
separate glTF vertices and polygons fan-triangulated; `mesh.extras.meshwave` stores the vertex,
UV and face-size maps so meshwave reads its own files back with the original vertices, UVs and
polygons. An animation without faces (a point cloud) is written as one POINTS (mode 0)
primitive with the same morph-target animation (positions only), and read back as such; a
scene is read as POINTS only when it has no triangle primitive. glTF texture coordinates
have v pointing down: they are flipped to OBJ's convention.
"""

from __future__ import annotations

import base64
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from codec.animation import Animation, Faces
from codec.errors import InputError
from codec.io.gltf_animation import Channel, morph_weights, node_matrices, parents, read_channels
from codec.io.gltf_container import GltfDocument, load_gltf
from codec.io.gltf_skinning import skin
from codec.io.limits import DEFAULT_LIMITS, Limits
from codec.io.obj_sequence import DEFAULT_FPS

_IGNORED_EXTENSION_PREFIXES = ("KHR_materials_", "KHR_texture_", "EXT_texture_")
_SUPPORTED_EXTENSIONS = {
    "KHR_mesh_quantization", "EXT_meshopt_compression", "KHR_meshopt_compression",
    "KHR_draco_mesh_compression", "KHR_lights_punctual",
}
DENSE_WEIGHTS_MAX_BYTES = 16 * 1024**2
"""Above this size the writer stores the weights animation as a sparse accessor."""


@dataclass
class _Targets:
    """A primitive's morph targets: accessor per target (None: no POSITION delta), each read
    (uncached) only when a baked frame range gives it a non-zero weight."""

    doc: GltfDocument
    refs: list[Any]

    def __len__(self) -> int:
        return len(self.refs)

    def get(self, k: int) -> np.ndarray | None:
        """Target `k`'s `(V, 3)` float32 position deltas, or None."""
        ref = self.refs[k]
        return None if ref is None else self.doc.accessor(ref, cache=False)


@dataclass
class _Primitive:
    node: int
    positions: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (n, 3) int64
    uvs: np.ndarray | None  # (V, 2) float32, glTF convention
    targets: _Targets | None  # m morph targets' position deltas, read when needed
    default_weights: np.ndarray  # (m,)
    joints: np.ndarray | None  # (V, K) int64
    weights: np.ndarray | None  # (V, K) float32
    extras: dict[str, Any]
    points: bool = False  # a POINTS (mode 0) primitive: vertices, no faces


def _check_required_extensions(doc: GltfDocument) -> None:
    req = doc.gltf.get("extensionsRequired", [])
    if not isinstance(req, list):
        raise InputError(f"{doc.source}: extensionsRequired must be an array")
    for name in req:
        if name in _SUPPORTED_EXTENSIONS or str(name).startswith(_IGNORED_EXTENSION_PREFIXES):
            continue
        raise InputError(f"{doc.source}: requires unsupported extension {name!r}")


def _scene_nodes(doc: GltfDocument) -> list[int]:
    """Nodes of the default scene (or of every root when there are no scenes), depth first."""
    parent = parents(doc)
    nodes = doc.items("nodes")
    scenes = doc.items("scenes")
    if scenes:
        s = doc.gltf.get("scene", 0)
        roots = doc.item("scenes", s).get("nodes", [])
        if not isinstance(roots, list):
            raise InputError(f"{doc.source}: scenes[{s}].nodes must be an array")
    else:
        roots = [i for i in range(len(nodes)) if parent[i] == -1]
    order: list[int] = []
    stack = list(reversed(roots))
    seen: set[int] = set()
    while stack:
        i = stack.pop()
        doc.item("nodes", i)
        if i in seen:
            continue
        seen.add(i)
        order.append(i)
        stack.extend(reversed(nodes[i].get("children", [])))
    return order


def _triangles(mode: int, idx: np.ndarray, where: str) -> np.ndarray:
    if mode == 4:
        if len(idx) % 3:
            raise InputError(f"{where}: {len(idx)} triangle indices is not a multiple of 3")
        return idx.reshape(-1, 3)
    if len(idx) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    k = np.arange(len(idx) - 2)
    if mode == 5:  # strip: alternate winding
        a, b, c = idx[k], idx[k + 1], idx[k + 2]
        odd = (k % 2) == 1
        return np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
    return np.stack([np.full(len(k), idx[0]), idx[k + 1], idx[k + 2]], axis=1)  # fan


def _draco(doc: GltfDocument, ext: Any, where: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    try:
        import DracoPy
    except ImportError:
        raise InputError(f"{where}: Draco-compressed; install 'DracoPy' to decode it") from None
    if not isinstance(ext, dict) or not isinstance(ext.get("attributes"), dict):
        raise InputError(f"{where}: malformed KHR_draco_mesh_compression")
    data, off, length, _ = doc.view(ext.get("bufferView"))  # type: ignore[arg-type]
    try:
        mesh = DracoPy.decode(bytes(data[off : off + length]))
    except Exception as e:  # DracoPy raises assorted errors on corrupt data
        raise InputError(f"{where}: Draco data does not decode ({e})") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1)
    by_id = {a["unique_id"]: np.asarray(a["data"]) for a in mesh.attributes}
    attrs: dict[str, np.ndarray] = {}
    for name, uid in ext["attributes"].items():
        if uid not in by_id:
            raise InputError(f"{where}: Draco attribute {name} (id {uid!r}) is missing")
        a = by_id[uid]
        attrs[name] = a.reshape(len(a), -1)
    return faces, attrs


def _read_primitive(doc: GltfDocument, node: int, mesh_i: int, p_i: int,
                    skinned: bool) -> _Primitive | None:
    mesh = doc.item("meshes", mesh_i)
    prims = mesh.get("primitives")
    if not isinstance(prims, list):
        raise InputError(f"{doc.source}: meshes[{mesh_i}].primitives must be an array")
    prim = prims[p_i]
    where = f"{doc.source}: meshes[{mesh_i}].primitives[{p_i}]"
    if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
        raise InputError(f"{where} has no attributes")
    mode = prim.get("mode", 4)
    if mode not in (0, 1, 2, 3, 4, 5, 6):
        raise InputError(f"{where}: unknown mode {mode!r}")
    if mode in (1, 2, 3):
        return None  # lines carry no faces
    targets_json = prim.get("targets", [])
    if not isinstance(targets_json, list):
        raise InputError(f"{where}: targets must be an array")
    ext = (prim.get("extensions") or {}).get("KHR_draco_mesh_compression")
    attrs_json = prim["attributes"]
    if ext is not None:
        if targets_json:
            raise InputError(f"{where}: Draco-compressed primitive with morph targets is not "
                             "supported (KHR_draco_mesh_compression cannot carry targets "
                             "portably); export without Draco")
        idx, attrs = _draco(doc, ext, where)
        for name in ("POSITION", "TEXCOORD_0", "JOINTS_0", "WEIGHTS_0"):
            if name in attrs_json and name not in attrs:
                raise InputError(f"{where}: attribute {name} is not in the Draco data")
    else:
        attrs = {name: doc.accessor(acc) for name, acc in attrs_json.items()
                 if name == "POSITION" or name == "TEXCOORD_0"
                 or (skinned and name.startswith(("JOINTS_", "WEIGHTS_")))}
        idx = np.arange(0)
    if "POSITION" not in attrs:
        raise InputError(f"{where} has no POSITION attribute")
    pos = attrs["POSITION"]
    if pos.shape[1] != 3:
        raise InputError(f"{where}: POSITION must be VEC3")
    pos = pos.astype(np.float32)
    nv = len(pos)
    for name, a in attrs.items():
        if len(a) != nv:
            raise InputError(f"{where}: attribute {name} has {len(a)} elements, POSITION {nv}")
    if not np.isfinite(pos).all():
        raise InputError(f"{where}: POSITION has non-finite values (vertex "
                         f"{int(np.argwhere(~np.isfinite(pos))[0][0])})")
    if ext is None:
        if "indices" in prim:
            idx = doc.accessor(prim["indices"], normalize=False)
            if idx.shape[1] != 1 or idx.dtype.kind not in "u":
                raise InputError(f"{where}: indices must be unsigned integer scalars")
            idx = idx.reshape(-1).astype(np.int64)
        else:
            idx = np.arange(nv, dtype=np.int64)
    if len(idx) and (idx.min() < 0 or idx.max() >= nv):
        raise InputError(f"{where}: an index is outside the {nv} vertices")
    tris = _triangles(int(mode), idx, where) if mode != 0 else np.zeros((0, 3), np.int64)
    uvs = attrs.get("TEXCOORD_0")
    if uvs is not None:
        uvs = uvs.astype(np.float32) if uvs.shape[1] == 2 else None
    targets = None
    name = f"meshes[{mesh_i}].primitives[{p_i}]"
    doc.charge(nv * 12, f"{name} positions")  # each instance gets its own copy
    if targets_json:
        doc.charge(len(targets_json) * nv * 12, f"{name} morph targets")
        targets = _Targets(doc, [None] * len(targets_json))
        for k, tg in enumerate(targets_json):
            if not isinstance(tg, dict):
                raise InputError(f"{where}: targets[{k}] must be an object")
            if "POSITION" in tg:  # checked now, read again (uncached) when a frame needs it
                d = doc.accessor(tg["POSITION"], cache=False)
                if d.shape != (nv, 3):
                    raise InputError(f"{where}: targets[{k}].POSITION must be {nv} VEC3")
                if not np.isfinite(d).all():
                    raise InputError(f"{where}: targets[{k}].POSITION has non-finite values")
                targets.refs[k] = tg["POSITION"]
    default = doc.item("nodes", node).get("weights", mesh.get("weights"))  # node wins
    try:
        weights_default = np.asarray(
            [0.0] * len(targets_json) if default is None else default, np.float64)
    except (TypeError, ValueError):
        weights_default = np.zeros(0)
    if weights_default.shape != (len(targets_json),) or not np.isfinite(weights_default).all():
        raise InputError(f"{doc.source}: default morph weights of node {node} / mesh {mesh_i} "
                         "must be one finite number per target")
    joints = weights = None
    if skinned:
        j_sets = sorted(k for k in attrs if k.startswith("JOINTS_"))
        w_sets = sorted(k for k in attrs if k.startswith("WEIGHTS_"))
        if not j_sets or len(j_sets) != len(w_sets):
            raise InputError(f"{where}: skinned node needs matching JOINTS_n / WEIGHTS_n")
        joints = np.concatenate([attrs[k] for k in j_sets], axis=1).astype(np.int64)
        weights = np.concatenate([attrs[k] for k in w_sets], axis=1).astype(np.float32)
        if joints.shape != weights.shape:
            raise InputError(f"{where}: JOINTS and WEIGHTS shapes differ")
        if not np.isfinite(weights).all() or (weights < 0).any():
            raise InputError(f"{where}: WEIGHTS must be finite and non-negative")
    extras = mesh.get("extras") if isinstance(mesh.get("extras"), dict) else {}
    return _Primitive(node, pos, tris, uvs, targets, weights_default, joints, weights,
                      extras or {}, points=mode == 0)


def _frame_times(channels: list[Channel], fps: float | None, limits: Limits,
                 src: str) -> tuple[np.ndarray, float]:
    if not channels:
        return np.zeros(1), float(fps) if fps is not None else DEFAULT_FPS
    keys = np.unique(np.concatenate([c.times for c in channels]))
    t0, t1 = float(keys[0]), float(keys[-1])
    if fps is None:
        if len(keys) == 1:
            return keys, DEFAULT_FPS
        d = np.diff(keys)
        if d.max() - d.min() <= 1e-3 * d.mean():
            rate = round(1.0 / float(d.mean()), 3)
            if len(keys) > limits.max_frames:
                raise InputError(f"{src}: {len(keys)} keyframes exceeds the limit of "
                                 f"{limits.max_frames} frames")
            return keys, rate
        fps = DEFAULT_FPS
    n = int(np.floor((t1 - t0) * fps + 1e-6)) + 1
    if n > limits.max_frames:
        raise InputError(f"{src}: {t1 - t0:.3f} s at {fps} fps is {n} frames, over the limit of "
                         f"{limits.max_frames}")
    return t0 + np.arange(n) / fps, float(fps)


def _morph(prim: _Primitive, w: np.ndarray) -> np.ndarray:
    """`(T, V, 3)` float64 base + weighted target deltas."""
    nt, nv = len(w), len(prim.positions)
    base = prim.positions.astype(np.float64)
    if prim.targets is None or not np.any(w):
        return np.broadcast_to(base, (nt, nv, 3))
    out = np.repeat(base[None], nt, axis=0)
    for k in np.flatnonzero(np.any(w != 0, axis=0)).tolist():
        d = prim.targets.get(k)  # only the targets these frames use are read
        if d is None:
            continue
        rows = np.flatnonzero(w[:, k])
        out[rows] += w[rows, k, None, None] * d.astype(np.float64)[None]
    return out


def _inverse_binds(doc: GltfDocument, skin_i: int, njoints: int) -> np.ndarray:
    s = doc.item("skins", skin_i)
    if "inverseBindMatrices" not in s:
        return np.broadcast_to(np.eye(4), (njoints, 4, 4))
    m = doc.accessor(s["inverseBindMatrices"]).astype(np.float64)
    if m.shape[1] != 16 or len(m) < njoints:
        raise InputError(f"{doc.source}: skins[{skin_i}].inverseBindMatrices must be {njoints} "
                         "MAT4")
    if not np.isfinite(m).all():
        raise InputError(f"{doc.source}: skins[{skin_i}].inverseBindMatrices has non-finite "
                         "values")
    return m[:njoints].reshape(njoints, 4, 4).transpose(0, 2, 1)


def _joint_list(doc: GltfDocument, skin_i: int) -> list[int]:
    joints = doc.item("skins", skin_i).get("joints")
    if not isinstance(joints, list) or not joints:
        raise InputError(f"{doc.source}: skins[{skin_i}].joints must be a non-empty array")
    for j in joints:
        doc.item("nodes", j)
    return joints


def read_gltf(
    path: str | Path, *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS,
    animation: int = 0,
) -> Animation:
    """Bake a glTF/GLB scene's animation `animation` to `(T, V, 3)` float32 world positions.

    Structural problems get specific messages; any other type confusion in the JSON (a list
    where a number belongs, ...) is still reported as an InputError naming the file.
    """
    try:
        return _read_gltf(path, fps, limits, animation)
    except (TypeError, AttributeError, KeyError, IndexError, ValueError) as e:
        raise InputError(f"{path}: malformed glTF ({type(e).__name__}: {str(e)[:200]})") \
            from None


class GltfScene:
    """A glTF scene ready to bake: primitives, skins, channels and frame times, read once;
    `bake(a, b)` evaluates frames `a..b-1` only (`(b - a, V, 3)` float32 world positions)."""

    def __init__(self, path: str | Path, fps: float | None, limits: Limits,
                 animation: int) -> None:
        doc = load_gltf(path, limits)
        self.doc = doc
        src = self.source = doc.source
        _check_required_extensions(doc)
        nodes = doc.items("nodes")
        prims: list[_Primitive] = []
        skins: dict[int, int] = {}
        instances = 0
        for n_i in _scene_nodes(doc):
            node = nodes[n_i]
            if "mesh" not in node:
                continue
            mesh = doc.item("meshes", node["mesh"])
            skinned = "skin" in node
            if skinned:
                doc.item("skins", node["skin"])
                skins[n_i] = node["skin"]
            prim_list = mesh.get("primitives", [])
            instances += len(prim_list) if isinstance(prim_list, list) else 0
            if instances > limits.max_gltf_items:
                raise InputError(f"{src}: more than {limits.max_gltf_items} mesh primitive "
                                 "instances")
            for p_i in range(len(prim_list)):
                p = _read_primitive(doc, n_i, node["mesh"], p_i, skinned)
                if p is not None:
                    prims.append(p)
        meshes = [p for p in prims if not p.points]
        prims = meshes or prims  # a point cloud only when the scene has no triangles
        if not prims:
            raise InputError(f"{src}: the scene has no triangle mesh (nor POINTS)")
        morph_counts = {p.node: len(p.default_weights) for p in prims}
        anims = doc.items("animations")
        if anims and not 0 <= animation < len(anims):
            raise InputError(f"{src}: animation {animation} does not exist ({len(anims)} "
                             "animations)")
        self.channels = read_channels(doc, animation, morph_counts) if anims else []
        self.times, self.rate = _frame_times(self.channels, fps, limits, src)
        self.vertices = sum(len(p.positions) for p in prims)
        if self.vertices > limits.max_vertices:
            raise InputError(f"{src}: {self.vertices} vertices, more than "
                             f"{limits.max_vertices} (limit max_vertices)")
        if len(self.times) * self.vertices * 12 > limits.max_position_bytes:
            raise InputError(f"{src}: {len(self.times)} frames x {self.vertices} vertices "
                             "exceeds the position-size limit")
        self.needed = sorted({p.node for p in prims} | {
            j for s_i in skins.values() for j in _joint_list(doc, s_i)})
        self.prims, self.skins, self.limits = prims, skins, limits
        self.triangles = np.concatenate(
            [p.triangles + at for p, at in zip(prims, self._starts(), strict=True)]
        ).astype(np.int64)
        self.uvs: list[np.ndarray | None] = [p.uvs for p in prims]

    def _starts(self) -> list[int]:
        out, at = [], 0
        for p in self.prims:
            out.append(at)
            at += len(p.positions)
        return out

    @property
    def frames(self) -> int:
        return int(len(self.times))

    def bake(self, start: int, stop: int) -> np.ndarray:
        """World positions of frames `start..stop-1`: `(stop - start, V, 3)` float32."""
        doc, src = self.doc, self.source
        times = self.times[start:stop]
        world = node_matrices(doc, self.channels, times, self.needed,
                              self.limits.max_position_bytes)
        out = np.empty((len(times), self.vertices, 3), dtype=np.float32)
        with np.errstate(over="ignore", invalid="ignore"):  # past float32: refused below
            self._bake_into(out, world, times)
        if not np.isfinite(out).all():
            t, v, _ = np.argwhere(~np.isfinite(out))[0]
            raise InputError(f"{src}: animation produces a non-finite position at frame "
                             f"{start + t}, vertex {v}")
        return out

    def _bake_into(self, out: np.ndarray, world: dict[int, np.ndarray],
                   times: np.ndarray) -> None:
        """Fill `out` `(T, V, 3)` with the world positions of every primitive at `times`
        (`world`: node -> `(T, 4, 4)` matrices)."""
        doc, src = self.doc, self.source
        for p, at in zip(self.prims, self._starts(), strict=True):
            w = morph_weights(doc, self.channels, p.node, len(p.default_weights),
                              p.default_weights, times)
            nv = len(p.positions)
            if p.node in self.skins and p.joints is not None and p.weights is not None:
                s_i = self.skins[p.node]
                joints = _joint_list(doc, s_i)
                if p.joints.max() >= len(joints) or p.joints.min() < 0:
                    raise InputError(f"{src}: a JOINTS index is outside skins[{s_i}]'s "
                                     f"{len(joints)} joints")
                jw = np.stack([world[j] for j in joints], axis=1)  # (T, J, 4, 4)
                jm = jw @ _inverse_binds(doc, s_i, len(joints))[None]
                out[:, at : at + nv] = skin(_morph(p, w), p.joints, p.weights, jm)
            else:
                m = world[p.node]
                morphed = _morph(p, w)
                out[:, at : at + nv] = np.einsum("tij,tvj->tvi", m[:, :3, :3], morphed) \
                    + m[:, None, :3, 3]

    def animation(self, positions: np.ndarray, name: str) -> Animation:
        """The Animation of baked `positions` (faces and UVs of the scene)."""
        faces = Faces.from_triangles(self.triangles)
        anim = Animation(positions, faces, self.rate, name=name)
        if all(u is not None for u in self.uvs):
            tex: np.ndarray = np.concatenate([u for u in self.uvs if u is not None])
            anim.uvs = np.stack([tex[:, 0], 1.0 - tex[:, 1]], axis=1).astype(np.float32)
            anim.uv_indices = faces.indices.copy()
        return anim


def _read_gltf(path: str | Path, fps: float | None, limits: Limits,
               animation: int) -> Animation:
    scene = GltfScene(path, fps, limits, animation)
    anim = scene.animation(scene.bake(0, scene.frames), Path(path).stem)
    if len(scene.prims) == 1:
        anim = restore_meshwave(scene.doc, scene.prims[0], anim, fps)[0]
    anim.validate(scene.source)
    return anim


def _whole(values: np.ndarray) -> np.ndarray:
    """`values` flattened to int64; ValueError unless they are all whole numbers (a float
    accessor may hold NaN or 1e30, which a cast would turn into garbage, with a warning)."""
    a = values.reshape(-1)
    if a.dtype.kind == "f" and not (np.isfinite(a).all() and (np.abs(a) < 2**53).all()
                                    and (a == np.round(a)).all()):
        raise ValueError("not whole numbers")
    return a.astype(np.int64)


def restore_meshwave(doc: GltfDocument, prim: _Primitive, anim: Animation,
                     fps: float | None) -> tuple[Animation, np.ndarray | None]:
    """Undo the writer's seam splitting and triangulation when `extras.meshwave` is present:
    (the animation, and the glTF vertex -> original vertex map it applied, or None)."""
    info = prim.extras.get("meshwave")
    if not isinstance(info, dict):
        return anim, None
    try:
        vmap = _whole(doc.accessor(info["vertexMap"], normalize=False))
        sizes = (_whole(doc.accessor(info["faceSizes"], normalize=False))
                 if "faceSizes" in info or not prim.points else np.zeros(0, np.int64))
        nverts = int(info["vertices"])
    except (KeyError, TypeError, ValueError, InputError):
        return anim, None
    g = anim.vertices
    tri = anim.faces.triangulate()
    if (len(vmap) != g or nverts < 1 or vmap.min(initial=0) < 0 or vmap.max(initial=0) >= nverts
            or len(np.unique(vmap)) != nverts or (sizes < 3).any()
            or int((sizes - 2).sum()) != len(tri)):
        return anim, None
    off = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=off[1:])
    first = np.zeros(len(sizes), dtype=np.int64)
    np.cumsum(sizes[:-1] - 2, out=first[1:])
    corners = np.empty(int(off[-1]), dtype=np.int64)
    corners[off[:-1]] = tri[first, 0]
    corners[off[:-1] + 1] = tri[first, 1]
    face_of = np.repeat(np.arange(len(sizes)), sizes - 2)
    j = np.arange(len(tri)) - first[face_of]
    corners[off[face_of] + 2 + j] = tri[:, 2]
    if not (np.array_equal(tri[:, 0], corners[off[face_of]])
            and np.array_equal(tri[:, 1], corners[off[face_of] + 1 + j])):
        return anim, None  # not a fan triangulation: the file was rewritten by another tool
    pos = np.empty((anim.frames, nverts, 3), dtype=np.float32)
    pos[:, vmap] = anim.positions
    rate = info.get("fps")
    if not (fps is None and isinstance(rate, int | float) and 0 < rate < 1e6):
        rate = anim.fps
    out = Animation(pos, Faces(vmap[corners], sizes), float(rate), name=anim.name)
    if anim.uvs is not None and "uvMap" in info:
        try:
            umap = doc.accessor(info["uvMap"], normalize=False).reshape(-1).astype(np.int64)
            umap[umap == 0xFFFFFFFF] = -1
            nuv = int(info["uvCount"])
        except (KeyError, TypeError, ValueError, InputError):
            return out, vmap
        if len(umap) == g and nuv >= 1 and umap.min() >= -1 and umap.max() < nuv:
            uvs = np.zeros((nuv, 2), dtype=np.float32)
            ok = umap >= 0
            uvs[umap[ok]] = anim.uvs[ok]
            if (umap[corners] >= 0).all():
                out.uvs, out.uv_indices = uvs, umap[corners]
    return out, vmap


# --------------------------------------------------------------------------- writing


NORMALS_CHUNK_BYTES = 64 * 1024**2
"""Frames are processed in chunks so the float64 face normals stay under about this size."""


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals `(T, V, 3)` float32 ((0, 0, 1) where undefined)."""
    nt, nv = positions.shape[:2]
    nf = len(triangles)
    inc = sp.csr_matrix(
        (np.ones(3 * nf), (triangles.reshape(-1), np.repeat(np.arange(nf), 3))), shape=(nv, nf))
    out = np.empty((nt, nv, 3), dtype=np.float32)
    step = max(1, NORMALS_CHUNK_BYTES // max(1, nf * 24 * 4))
    for t0 in range(0, nt, step):
        p = np.asarray(positions[t0 : t0 + step], dtype=np.float64)
        a, b, c = p[:, triangles[:, 0]], p[:, triangles[:, 1]], p[:, triangles[:, 2]]
        fn = np.cross(b - a, c - a)  # (t, F, 3), length = 2 * area
        n = np.asarray(inc @ fn.transpose(1, 0, 2).reshape(nf, -1))
        n = n.reshape(nv, len(p), 3).transpose(1, 0, 2)
        length = np.linalg.norm(n, axis=2, keepdims=True)
        ok = length > 1e-20
        out[t0 : t0 + step] = np.where(ok, n / np.where(ok, length, 1.0), [0.0, 0.0, 1.0])
    return out


class _Builder:
    """Accumulates 4-byte aligned buffer views and accessors of one binary buffer."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.views: list[dict[str, Any]] = []
        self.accessors: list[dict[str, Any]] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        v: dict[str, Any] = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.chunks.append(data)
        self.size += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, atype: str, *, target: int | None = None,
                 minmax: bool = False) -> int:
        ctype = {np.dtype("float32"): 5126, np.dtype("uint32"): 5125,
                 np.dtype("uint16"): 5123}[arr.dtype]
        a: dict[str, Any] = {
            "bufferView": self.view(np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<"))
                                    .tobytes(), target),
            "componentType": ctype, "count": int(len(arr)), "type": atype,
        }
        if minmax:
            flat = arr.reshape(len(arr), -1)
            a["min"] = [float(x) for x in flat.min(axis=0)]
            a["max"] = [float(x) for x in flat.max(axis=0)]
        self.accessors.append(a)
        return len(self.accessors) - 1

    def sparse_accessor(self, count: int, indices: np.ndarray, values: np.ndarray) -> int:
        a = {
            "componentType": 5126, "count": count, "type": "SCALAR",
            "sparse": {
                "count": int(len(indices)),
                "indices": {"bufferView": self.view(indices.astype("<u4").tobytes()),
                            "componentType": 5125},
                "values": {"bufferView": self.view(values.astype("<f4").tobytes())},
            },
        }
        self.accessors.append(a)
        return len(self.accessors) - 1

    def blob(self) -> bytes:
        data = b"".join(self.chunks)
        return data + b"\0" * ((-len(data)) % 4)


def _gltf_vertices(anim: Animation) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(glTF vertex -> original vertex, corner -> glTF vertex, glTF vertex -> uv or -1)."""
    nv = anim.vertices
    if anim.uvs is None or anim.uv_indices is None:
        return np.arange(nv), anim.faces.indices, None
    nuv = len(anim.uvs)
    key = anim.faces.indices * nuv + anim.uv_indices
    uniq, corner_to_g = np.unique(key, return_inverse=True)
    vmap, umap = uniq // nuv, uniq % nuv
    unused = np.setdiff1d(np.arange(nv), vmap)
    vmap = np.concatenate([vmap, unused])
    umap = np.concatenate([umap, np.full(len(unused), -1)])
    return vmap, corner_to_g.reshape(-1), umap


def gltf_json_and_buffer(anim: Animation) -> tuple[dict[str, Any], bytes]:
    """The glTF JSON (without buffer uri) and binary buffer for `anim` (see module docs)."""
    points = anim.faces.count == 0  # a point cloud: POINTS (mode 0), no normals, no UVs
    if points:
        vmap, umap = np.arange(anim.vertices), None
    else:
        vmap, corner_g, umap = _gltf_vertices(anim)
        tri = Faces(corner_g.astype(np.int64), anim.faces.sizes).triangulate()
    pos = np.asarray(anim.positions, dtype=np.float32)
    normals = None if points else vertex_normals(pos, anim.faces.triangulate())[:, vmap]
    gpos = pos[:, vmap]
    nt, g = gpos.shape[:2]
    b = _Builder()
    attrs = {"POSITION": b.accessor(gpos[0], "VEC3", target=34962, minmax=True)}
    if normals is not None:
        attrs["NORMAL"] = b.accessor(normals[0], "VEC3", target=34962)
    if umap is not None and anim.uvs is not None:
        uv = np.asarray(anim.uvs, dtype=np.float32)[np.maximum(umap, 0)]
        uv[umap < 0] = 0.0
        tex = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32)
        attrs["TEXCOORD_0"] = b.accessor(tex, "VEC2", target=34962)
    prim: dict[str, Any] = {"attributes": attrs, "mode": 0 if points else 4}
    if not points:
        itype = np.uint16 if g < 65535 else np.uint32
        prim["indices"] = b.accessor(tri.reshape(-1).astype(itype), "SCALAR", target=34963)
    targets = []
    for t in range(1, nt):
        dp = (gpos[t] - gpos[0]).astype(np.float32)
        target = {"POSITION": b.accessor(dp, "VEC3", target=34962, minmax=True)}
        if normals is not None:
            dn = (normals[t] - normals[0]).astype(np.float32)
            target["NORMAL"] = b.accessor(dn, "VEC3", target=34962)
        targets.append(target)
    meshwave: dict[str, Any] = {
        "vertexMap": b.accessor(vmap.astype(np.uint32), "SCALAR"),
        "vertices": anim.vertices,
        "fps": anim.fps,
    }
    if not points:  # an accessor cannot be empty: a point cloud has no face sizes
        meshwave["faceSizes"] = b.accessor(anim.faces.sizes.astype(np.uint32), "SCALAR")
    if umap is not None and anim.uvs is not None:
        meshwave["uvMap"] = b.accessor(np.where(umap < 0, 0xFFFFFFFF, umap).astype(np.uint32),
                                       "SCALAR")
        meshwave["uvCount"] = len(anim.uvs)
    mesh: dict[str, Any] = {"name": anim.name or "animation", "primitives": [prim],
                            "extras": {"meshwave": meshwave}}
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "meshwave codec.io"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": anim.name or "animation"}],
        "meshes": [mesh],
    }
    if targets:
        prim["targets"] = targets
        mesh["weights"] = [0.0] * len(targets)
        mesh["extras"]["targetNames"] = [f"frame_{t + 1:04d}" for t in range(1, nt)]
        times = (np.arange(nt) / anim.fps).astype(np.float32)
        m = nt - 1
        flat_ones = np.arange(1, nt) * m + np.arange(m)  # frame t shows target t-1 fully
        if nt * m * 4 <= DENSE_WEIGHTS_MAX_BYTES:
            w = np.zeros(nt * m, dtype=np.float32)
            w[flat_ones] = 1.0
            out_acc = b.accessor(w, "SCALAR")
        else:
            out_acc = b.sparse_accessor(nt * m, flat_ones, np.ones(m, np.float32))
        doc["animations"] = [{
            "name": "vertex_cache",
            "samplers": [{"input": b.accessor(times, "SCALAR", minmax=True),
                          "output": out_acc, "interpolation": "LINEAR"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }]
    doc["accessors"] = b.accessors
    doc["bufferViews"] = b.views
    blob = b.blob()
    doc["buffers"] = [{"byteLength": len(blob)}]
    return doc, blob


def write_gltf(anim: Animation, path: str | Path) -> None:
    """Write `.glb` (binary) or `.gltf` (JSON with an embedded base64 buffer), by extension."""
    p = Path(path)
    doc, blob = gltf_json_and_buffer(anim)
    if p.suffix.lower() == ".gltf":
        doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + \
            base64.b64encode(blob).decode()
        p.write_text(json.dumps(doc, separators=(",", ":")))
        return
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    with open(p, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<II", len(text), 0x4E4F534A))
        f.write(text)
        f.write(struct.pack("<II", len(blob), 0x004E4942))
        f.write(blob)
