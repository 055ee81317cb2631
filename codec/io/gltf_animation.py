"""glTF animation evaluation: sampler interpolation and per-frame node world matrices.

Samplers support STEP, LINEAR (quaternion slerp for rotations) and CUBICSPLINE (Hermite,
rotations renormalised), clamped outside their keyframe range, vectorised over frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from codec.errors import InputError
from codec.io.gltf_container import GltfDocument

PATH_SIZES = {"translation": 3, "rotation": 4, "scale": 3}


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation of `(T, 4)` unit quaternions by `(T,)` fractions (shortest arc)."""
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    d = np.abs(d)
    near = d > 0.9995
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin = np.sin(theta)
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(near, s, np.sin(s * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)


def sample(
    times: np.ndarray, values: np.ndarray, interpolation: str, t: np.ndarray, *,
    rotation: bool = False,
) -> np.ndarray:
    """Evaluate a sampler at times `t` `(T,)` seconds.

    times: `(K,)` increasing keyframe times; values: `(K, n)`, or `(K, 3, n)` (in-tangent,
    value, out-tangent) for CUBICSPLINE. Returns `(T, n)` float64.
    """
    k = len(times)
    vals = values.astype(np.float64)
    key = vals[:, 1] if interpolation == "CUBICSPLINE" else vals
    if k == 1:
        return np.repeat(key[:1], len(t), axis=0)
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, k - 2)
    t0, t1 = times[i], times[i + 1]
    dt = t1 - t0
    s = np.clip((t - t0) / np.where(dt > 0, dt, 1.0), 0.0, 1.0)
    before, after = t <= times[0], t >= times[-1]
    if interpolation == "STEP":
        out = key[np.where(s >= 1.0, i + 1, i)]
    elif interpolation == "LINEAR":
        if rotation:
            out = slerp(key[i], key[i + 1], s)
        else:
            out = key[i] + s[:, None] * (key[i + 1] - key[i])
    elif interpolation == "CUBICSPLINE":
        s2, s3 = s * s, s * s * s
        h00 = 2 * s3 - 3 * s2 + 1
        h10 = s3 - 2 * s2 + s
        h01 = -2 * s3 + 3 * s2
        h11 = s3 - s2
        out = (h00[:, None] * vals[i, 1] + (h10 * dt)[:, None] * vals[i, 2]
               + h01[:, None] * vals[i + 1, 1] + (h11 * dt)[:, None] * vals[i + 1, 0])
        if rotation:
            out = out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    else:
        raise ValueError(interpolation)
    out = np.where(before[:, None], key[0], out)
    return np.where(after[:, None], key[-1], out)


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """`(T, 3, 3)` rotation matrices from `(T, 4)` quaternions (x, y, z, w; normalised here)."""
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def _vector(node: dict[str, Any], key: str, default: list[float], src: str,
            where: str) -> list[float]:
    value = node.get(key, default)
    if (not isinstance(value, list) or len(value) != len(default)
            or not all(isinstance(x, int | float) and not isinstance(x, bool)
                       and math.isfinite(x) for x in value)):
        raise InputError(f"{src}: {where}.{key} must be {len(default)} finite numbers")
    return value


@dataclass
class Channel:
    """One animation channel, already read: node, path, keyframe times and values."""

    node: int
    path: str
    times: np.ndarray
    values: np.ndarray
    interpolation: str


def read_channels(doc: GltfDocument, index: int, morph_counts: dict[int, int]) -> list[Channel]:
    """The channels of animation `index`; `morph_counts` gives each node's morph-target count."""
    src = doc.source
    anim = doc.item("animations", index)
    samplers = anim.get("samplers", [])
    channels = anim.get("channels", [])
    if not isinstance(samplers, list) or not isinstance(channels, list):
        raise InputError(f"{src}: animations[{index}] samplers/channels must be arrays")
    out: list[Channel] = []
    for c_i, ch in enumerate(channels):
        where = f"animations[{index}].channels[{c_i}]"
        target = ch.get("target") if isinstance(ch, dict) else None
        if not isinstance(target, dict):
            raise InputError(f"{src}: {where} has no target")
        path, node = target.get("path"), target.get("node")
        if node is None or path not in ("translation", "rotation", "scale", "weights"):
            continue  # pointer or unsupported target: it does not move vertices here
        doc.item("nodes", node)
        s_i = ch.get("sampler")
        if isinstance(s_i, bool) or not isinstance(s_i, int) or not 0 <= s_i < len(samplers):
            raise InputError(f"{src}: {where}.sampler {s_i!r} does not exist")
        smp = samplers[s_i]
        interp = smp.get("interpolation", "LINEAR")
        if interp not in ("STEP", "LINEAR", "CUBICSPLINE"):
            raise InputError(f"{src}: animations[{index}].samplers[{s_i}] has unknown "
                             f"interpolation {interp!r}")
        times = doc.accessor(smp.get("input")).astype(np.float64)
        if times.shape[1] != 1 or not np.isfinite(times).all():
            raise InputError(f"{src}: {where}: sampler input must be finite scalar times")
        times = times[:, 0]
        if np.any(np.diff(times) < 0):
            raise InputError(f"{src}: {where}: keyframe times are not increasing")
        n = morph_counts.get(node, 0) if path == "weights" else PATH_SIZES[path]
        if n == 0:
            continue
        vals = doc.accessor(smp.get("output")).astype(np.float64).reshape(-1)
        per_key = 3 * n if interp == "CUBICSPLINE" else n
        if len(vals) != per_key * len(times):
            raise InputError(f"{src}: {where}: sampler output has {len(vals)} values, expected "
                             f"{per_key} x {len(times)} keyframes")
        shape = (len(times), 3, n) if interp == "CUBICSPLINE" else (len(times), n)
        if not np.isfinite(vals).all():
            raise InputError(f"{src}: {where}: non-finite keyframe values")
        out.append(Channel(int(node), path, times, vals.reshape(shape), interp))
    return out


def parents(doc: GltfDocument) -> np.ndarray:
    """`(N,)` parent index of each node (-1 for roots); rejects cycles and shared children."""
    nodes = doc.items("nodes")
    parent = np.full(len(nodes), -1, dtype=np.int64)
    for i, n in enumerate(nodes):
        children = n.get("children", [])
        if not isinstance(children, list):
            raise InputError(f"{doc.source}: nodes[{i}].children must be an array")
        for c in children:
            doc.item("nodes", c)
            if parent[c] != -1 or c == i:
                raise InputError(f"{doc.source}: node {c} has more than one parent")
            parent[c] = i
    # every node has at most one parent, so walking up either reaches a root or loops
    state = np.zeros(len(nodes), dtype=np.int8)  # 0 unseen, 1 on the current path, 2 done
    for i in range(len(nodes)):
        path = []
        j = i
        while j != -1 and state[j] == 0:
            state[j] = 1
            path.append(j)
            j = int(parent[j])
        if j != -1 and state[j] == 1:
            raise InputError(f"{doc.source}: node hierarchy has a cycle (node {j})")
        state[path] = 2
    return parent


def _trs_matrices(tr: np.ndarray, rot: np.ndarray, sc: np.ndarray) -> np.ndarray:
    """`(n, 4, 4)` matrices T @ R @ S from `(n, 3)`, `(n, 4)` (x, y, z, w) and `(n, 3)`."""
    m = np.zeros((len(tr), 4, 4))
    m[:, :3, :3] = quaternion_matrices(rot) * sc[:, None, :]
    m[:, :3, 3] = tr
    m[:, 3, 3] = 1.0
    return m


def _static_locals(doc: GltfDocument, ids: list[int]) -> np.ndarray:
    """`(n, 4, 4)` local matrices of un-animated nodes, vectorised over the nodes."""
    src = doc.source
    nodes = [doc.item("nodes", i) for i in ids]
    tr = np.array([_vector(n, "translation", [0.0] * 3, src, f"nodes[{i}]")
                   for i, n in zip(ids, nodes, strict=True)], dtype=np.float64).reshape(-1, 3)
    rot = np.array([_vector(n, "rotation", [0.0, 0.0, 0.0, 1.0], src, f"nodes[{i}]")
                    for i, n in zip(ids, nodes, strict=True)], dtype=np.float64).reshape(-1, 4)
    sc = np.array([_vector(n, "scale", [1.0] * 3, src, f"nodes[{i}]")
                   for i, n in zip(ids, nodes, strict=True)], dtype=np.float64).reshape(-1, 3)
    out = _trs_matrices(tr, rot, sc)
    for k, (i, n) in enumerate(zip(ids, nodes, strict=True)):
        if "matrix" in n:
            out[k] = np.array(_vector(n, "matrix", [0.0] * 16, src, f"nodes[{i}]")).reshape(4, 4).T
    return out


def _animated_local(doc: GltfDocument, i: int, anim: dict[str, Channel],
                    t: np.ndarray) -> np.ndarray:
    src, node, nt = doc.source, doc.item("nodes", i), len(t)
    where = f"nodes[{i}]"
    tr = np.broadcast_to(np.array(_vector(node, "translation", [0.0] * 3, src, where)), (nt, 3))
    rot = np.broadcast_to(np.array(_vector(node, "rotation", [0.0, 0.0, 0.0, 1.0], src, where)),
                          (nt, 4))
    sc = np.broadcast_to(np.array(_vector(node, "scale", [1.0] * 3, src, where)), (nt, 3))
    if "translation" in anim:
        c = anim["translation"]
        tr = sample(c.times, c.values, c.interpolation, t)
    if "rotation" in anim:
        c = anim["rotation"]
        rot = sample(c.times, c.values, c.interpolation, t, rotation=True)
    if "scale" in anim:
        c = anim["scale"]
        sc = sample(c.times, c.values, c.interpolation, t)
    return _trs_matrices(np.asarray(tr), np.asarray(rot), np.asarray(sc))


def node_matrices(
    doc: GltfDocument, channels: list[Channel], t: np.ndarray, needed: list[int],
    max_bytes: int,
) -> dict[int, np.ndarray]:
    """World matrices at times `t` of the `needed` nodes (and only their ancestors), animated
    TRS applied: `(T, 4, 4)`, or `(4, 4)` for nodes with no animated ancestor. A node with a
    `matrix` that is also animated uses its TRS (the spec forbids the combination)."""
    parent = parents(doc)
    closure: list[int] = []
    seen: set[int] = set()
    for i in needed:
        chain = []
        j = i
        while j != -1 and j not in seen:
            seen.add(j)
            chain.append(j)
            j = int(parent[j])
        closure.extend(reversed(chain))  # ancestors before descendants
    by_node: dict[int, dict[str, Channel]] = {}
    for ch in channels:
        if ch.path != "weights":
            by_node.setdefault(ch.node, {})[ch.path] = ch
    animated = [i for i in closure if i in by_node]
    if (len(animated) + len(needed)) * len(t) * 128 > max_bytes:
        raise InputError(f"{doc.source}: {len(closure)} nodes x {len(t)} frames of transforms "
                         "exceeds the memory limit")
    static_ids = [i for i in closure if i not in by_node]
    static = dict(zip(static_ids, _static_locals(doc, static_ids), strict=True))
    world: dict[int, np.ndarray] = {}
    for i in closure:
        local = static[i] if i in static else _animated_local(doc, i, by_node[i], t)
        p = int(parent[i])
        world[i] = local if p == -1 else world[p] @ local
    return {i: np.broadcast_to(world[i], (len(t), 4, 4)) for i in needed}


def morph_weights(doc: GltfDocument, channels: list[Channel], node: int, count: int,
                  default: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`(T, count)` morph weights of `node` at times `t` (its default weights if not animated)."""
    for ch in channels:
        if ch.node == node and ch.path == "weights":
            return sample(ch.times, ch.values, ch.interpolation, t)
    return np.broadcast_to(default.astype(np.float64), (len(t), count))
