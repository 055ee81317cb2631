"""glTF animation evaluation: sampler interpolation and per-frame node world matrices.

Samplers support STEP, LINEAR (quaternion slerp for rotations) and CUBICSPLINE (Hermite,
rotations renormalised), clamped outside their keyframe range, vectorised over frames.
"""

from __future__ import annotations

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
            where: str) -> np.ndarray:
    value = node.get(key, default)
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{src}: {where}.{key} must be numbers") from None
    if arr.shape != (len(default),) or not np.isfinite(arr).all():
        raise InputError(f"{src}: {where}.{key} must be {len(default)} finite numbers")
    return arr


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
        for c in n.get("children", []):
            doc.item("nodes", c)
            if parent[c] != -1 or c == i:
                raise InputError(f"{doc.source}: node {c} has more than one parent")
            parent[c] = i
    # cycle check: walking up from any node must reach a root within N steps
    for i in range(len(nodes)):
        j, steps = i, 0
        while j != -1:
            j = int(parent[j])
            steps += 1
            if steps > len(nodes):
                raise InputError(f"{doc.source}: node hierarchy has a cycle (node {i})")
    return parent


def node_matrices(doc: GltfDocument, channels: list[Channel], t: np.ndarray) -> np.ndarray:
    """World matrices `(T, N, 4, 4)` of every node at times `t`, with animated TRS applied."""
    src = doc.source
    nodes = doc.items("nodes")
    nt = len(t)
    parent = parents(doc)
    by_node: dict[int, dict[str, Channel]] = {}
    for ch in channels:
        if ch.path != "weights":
            by_node.setdefault(ch.node, {})[ch.path] = ch
    local = np.empty((nt, len(nodes), 4, 4))
    for i, node in enumerate(nodes):
        where = f"nodes[{i}]"
        anim = by_node.get(i, {})
        if "matrix" in node and not anim:
            m = _vector(node, "matrix", [0.0] * 16, src, where)
            local[:, i] = m.reshape(4, 4).T
            continue
        tr = np.broadcast_to(_vector(node, "translation", [0.0, 0.0, 0.0], src, where), (nt, 3))
        rot = np.broadcast_to(_vector(node, "rotation", [0.0, 0.0, 0.0, 1.0], src, where),
                              (nt, 4))
        sc = np.broadcast_to(_vector(node, "scale", [1.0, 1.0, 1.0], src, where), (nt, 3))
        if "translation" in anim:
            c = anim["translation"]
            tr = sample(c.times, c.values, c.interpolation, t)
        if "rotation" in anim:
            c = anim["rotation"]
            rot = sample(c.times, c.values, c.interpolation, t, rotation=True)
        if "scale" in anim:
            c = anim["scale"]
            sc = sample(c.times, c.values, c.interpolation, t)
        m = np.zeros((nt, 4, 4))
        m[:, :3, :3] = quaternion_matrices(np.asarray(rot)) * np.asarray(sc)[:, None, :]
        m[:, :3, 3] = tr
        m[:, 3, 3] = 1.0
        local[:, i] = m
    world = np.empty_like(local)
    done = np.zeros(len(nodes), dtype=bool)

    def resolve(i: int) -> None:
        chain = []
        j = i
        while j != -1 and not done[j]:
            chain.append(j)
            j = int(parent[j])
        for k in reversed(chain):
            p = int(parent[k])
            world[:, k] = local[:, k] if p == -1 else world[:, p] @ local[:, k]
            done[k] = True

    for i in range(len(nodes)):
        resolve(i)
    return world


def morph_weights(doc: GltfDocument, channels: list[Channel], node: int, count: int,
                  default: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`(T, count)` morph weights of `node` at times `t` (its default weights if not animated)."""
    for ch in channels:
        if ch.node == node and ch.path == "weights":
            return sample(ch.times, ch.values, ch.interpolation, t)
    return np.broadcast_to(default.astype(np.float64), (len(t), count))
