"""gltfpack (meshoptimizer, npm `gltfpack` wasm build) as a baseline, if node and it exist.

The input GLB has positions only: frame 0 as the base mesh, frames 1..T-1 as one POSITION
morph target each, fan-triangulated indices, and a weights animation with one keyframe per
frame (one-hot). `gltfpack -cc -af 0 -vp N` quantizes positions and morph deltas to N bits
and meshopt-compresses every buffer; the size is the output file's. To get the error the
output is decoded for real: `decode_meshopt.cjs` (the npm `meshoptimizer` decoder) undoes
EXT_meshopt_compression, `read_morph_glb` evaluates base + weights . targets through the
node transforms (gltfpack's dequantization), and since gltfpack reorders
(and may merge) vertices, each input vertex is matched to the output vertex with the nearest
trajectory (positions at 4 frames). Node modules live in `$MESHWAVE_NODE_DIR`
(default /tmp/mw-node: `npm install --prefix /tmp/mw-node gltfpack meshoptimizer`).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from codec.animation import Animation

NODE_DIR = Path(os.environ.get("MESHWAVE_NODE_DIR", "/tmp/mw-node"))

_DECODER_JS = r"""
const fs = require('fs');
const path = require('path');
const MeshoptDecoder = require(path.join(process.argv[4], 'meshoptimizer',
                                             'meshopt_decoder.cjs'));
(async () => {
  await MeshoptDecoder.ready;
  const buf = fs.readFileSync(process.argv[2]);
  const jlen = buf.readUInt32LE(12);
  const doc = JSON.parse(buf.subarray(20, 20 + jlen).toString('utf8'));
  let off = 20 + jlen;
  const blen = buf.readUInt32LE(off);
  const bin = buf.subarray(off + 8, off + 8 + blen);
  const parts = []; let total = 0;
  for (const bv of doc.bufferViews) {
    const ex = bv.extensions && (bv.extensions.EXT_meshopt_compression ||
                                 bv.extensions.KHR_meshopt_compression);
    let data;
    if (ex) {
      const src = bin.subarray(ex.byteOffset || 0, (ex.byteOffset || 0) + ex.byteLength);
      data = new Uint8Array(ex.count * ex.byteStride);
      MeshoptDecoder.decodeGltfBuffer(data, ex.count, ex.byteStride, src, ex.mode,
                                      ex.filter || 'NONE');
      delete bv.extensions;
    } else {
      data = bin.subarray(bv.byteOffset || 0, (bv.byteOffset || 0) + bv.byteLength);
    }
    const pad = (16 - (total % 16)) % 16;
    if (pad) { parts.push(new Uint8Array(pad)); total += pad; }
    bv.buffer = 0; bv.byteOffset = total; bv.byteLength = data.length;
    parts.push(data); total += data.length;
  }
  const pad = (4 - (total % 4)) % 4; if (pad) { parts.push(new Uint8Array(pad)); total += pad; }
  doc.buffers = [{ byteLength: total }];
  for (const k of ['extensionsUsed', 'extensionsRequired']) {
    if (doc[k]) {
      doc[k] = doc[k].filter(e => !e.endsWith('meshopt_compression'));
      if (!doc[k].length) delete doc[k];
    }
  }
  let js = Buffer.from(JSON.stringify(doc), 'utf8');
  js = Buffer.concat([js, Buffer.alloc((4 - js.length % 4) % 4, 0x20)]);
  const head = Buffer.alloc(12); head.write('glTF', 0); head.writeUInt32LE(2, 4);
  head.writeUInt32LE(12 + 8 + js.length + 8 + total, 8);
  const jh = Buffer.alloc(8); jh.writeUInt32LE(js.length, 0); jh.writeUInt32LE(0x4E4F534A, 4);
  const bh = Buffer.alloc(8); bh.writeUInt32LE(total, 0); bh.writeUInt32LE(0x004E4942, 4);
  fs.writeFileSync(process.argv[3], Buffer.concat([head, jh, js, bh, ...parts]));
})().catch(e => { console.error(e); process.exit(1); });
"""


def available() -> str | None:
    """None if node, gltfpack and meshoptimizer are usable, else the reason."""
    if shutil.which("node") is None:
        return "node not on PATH"
    for p in ("gltfpack/cli.js", "meshoptimizer/meshopt_decoder.cjs"):
        if not (NODE_DIR / "node_modules" / p).exists():
            return f"{NODE_DIR / 'node_modules' / p} missing (npm install --prefix {NODE_DIR} " \
                   "gltfpack meshoptimizer)"
    return None


def write_morph_glb(anim: Animation, path: Path) -> None:
    """Positions-only GLB: base = frame 0, one morph target per later frame, one-hot weights."""
    pos = np.asarray(anim.positions, dtype=np.float32)
    t, v, _ = pos.shape
    tri = anim.faces.triangulate().astype(np.uint32).reshape(-1)
    chunks: list[bytes] = []
    views: list[dict[str, object]] = []
    accs: list[dict[str, object]] = []
    offset = 0

    def add(arr: np.ndarray, kind: str, comp: int, target: int | None = None,
            minmax: bool = False) -> int:
        nonlocal offset
        raw = np.ascontiguousarray(arr).tobytes()
        view: dict[str, object] = {"buffer": 0, "byteOffset": offset, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        views.append(view)
        chunks.append(raw + b"\0" * ((-len(raw)) % 4))
        offset += len(raw) + ((-len(raw)) % 4)
        acc: dict[str, object] = {"bufferView": len(views) - 1, "componentType": comp,
                                  "count": int(arr.shape[0]), "type": kind}
        if minmax:
            acc["min"] = arr.min(axis=0).tolist() if arr.ndim > 1 else [float(arr.min())]
            acc["max"] = arr.max(axis=0).tolist() if arr.ndim > 1 else [float(arr.max())]
        accs.append(acc)
        return len(accs) - 1

    prim: dict[str, object] = {
        "attributes": {"POSITION": add(pos[0], "VEC3", 5126, 34962, True)},
        "indices": add(tri, "SCALAR", 5125, 34963),
        "mode": 4,
    }
    doc: dict[str, object] = {
        "asset": {"version": "2.0", "generator": "meshwave benchmarks"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
    }
    mesh: dict[str, object] = {"primitives": [prim]}
    if t > 1:
        prim["targets"] = [{"POSITION": add(pos[i] - pos[0], "VEC3", 5126, 34962, True)}
                           for i in range(1, t)]
        mesh["weights"] = [0.0] * (t - 1)
        w = np.zeros((t, t - 1), dtype=np.float32)
        w[np.arange(1, t), np.arange(t - 1)] = 1.0
        times = (np.arange(t) / anim.fps).astype(np.float32)
        doc["animations"] = [{
            "samplers": [{"input": add(times, "SCALAR", 5126, None, True),
                          "output": add(w.reshape(-1), "SCALAR", 5126), "interpolation": "STEP"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }]
    doc["meshes"] = [mesh]
    doc["accessors"] = accs
    doc["bufferViews"] = views
    blob = b"".join(chunks)
    doc["buffers"] = [{"byteLength": len(blob)}]
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * ((-len(text)) % 4)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(text) + 8 + len(blob)))
        f.write(struct.pack("<II", len(text), 0x4E4F534A) + text)
        f.write(struct.pack("<II", len(blob), 0x004E4942) + blob)


_COMP = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
         5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(doc: dict[str, Any], bin_: bytes, i: int) -> np.ndarray:
    """Accessor `i` as float64 `(count, n)`, dequantizing normalized ints (no sparse)."""
    acc = doc["accessors"][i]
    if "sparse" in acc:
        raise RuntimeError("sparse accessors are not supported here")
    bv = doc["bufferViews"][acc["bufferView"]]
    dt = np.dtype(_COMP[acc["componentType"]]).newbyteorder("<")
    n = _NCOMP[acc["type"]]
    cnt = acc["count"]
    stride = bv.get("byteStride", dt.itemsize * n)
    start = bv.get("byteOffset", 0) + acc.get("byteOffset", 0)
    raw = np.frombuffer(bin_, dtype=np.uint8, count=stride * (cnt - 1) + dt.itemsize * n,
                        offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(cnt, dt.itemsize * n),
                                           strides=(stride, 1))
    out = np.ascontiguousarray(rows).view(dt).reshape(cnt, n).astype(np.float64)
    if acc.get("normalized"):
        hi = float(np.iinfo(_COMP[acc["componentType"]]).max)  # type: ignore[type-var]
        out = np.maximum(out / hi, -1.0) if dt.kind == "i" else out / hi
    return out


def _node_matrix(node: dict[str, Any]) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m[:3, :3] = r * np.array(node.get("scale", [1.0, 1.0, 1.0]))[None, :]
    m[:3, 3] = node.get("translation", [0.0, 0.0, 0.0])
    return m


def read_morph_glb(path: Path) -> np.ndarray:
    """Frames `(T, W, 3)` of a one-mesh morph GLB: base + weights[t] . targets, world space.

    The weights come from the file's (one) weights animation, one frame per keyframe."""
    buf = path.read_bytes()
    jlen = struct.unpack_from("<I", buf, 12)[0]
    doc = json.loads(buf[20 : 20 + jlen])
    off = 20 + jlen
    blen = struct.unpack_from("<I", buf, off)[0]
    bin_ = buf[off + 8 : off + 8 + blen]
    nodes = doc["nodes"]
    mesh_node = next(i for i, n in enumerate(nodes) if "mesh" in n)
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    world = np.eye(4)
    j: int | None = mesh_node
    while j is not None:
        world = _node_matrix(nodes[j]) @ world
        j = parent.get(j)
    prim = doc["meshes"][nodes[mesh_node]["mesh"]]["primitives"][0]
    base = _accessor(doc, bin_, prim["attributes"]["POSITION"])
    targets = np.stack([_accessor(doc, bin_, tg["POSITION"]) for tg in prim.get("targets", [])])
    k = len(targets)
    smp = doc["animations"][0]["samplers"][0]
    w = _accessor(doc, bin_, smp["output"]).reshape(-1, k) if k else np.zeros((1, 0))
    local = base[None] + np.einsum("tk,kvc->tvc", w, targets)
    out: np.ndarray = local @ world[:3, :3].T + world[:3, 3]
    return out


def _match(anim: Animation, out: np.ndarray) -> np.ndarray:
    """`out` (T, W, 3) in gltfpack's vertex order -> (T, V, 3) in the input order."""
    from scipy.spatial import cKDTree

    a = np.asarray(anim.positions, dtype=np.float64)
    t = a.shape[0]
    fr = sorted({0, t // 3, (2 * t) // 3, t - 1})
    feat_in = a[fr].transpose(1, 0, 2).reshape(a.shape[1], -1)
    feat_out = out[fr].astype(np.float64).transpose(1, 0, 2).reshape(out.shape[1], -1)
    _, j = cKDTree(feat_out).query(feat_in)
    matched: np.ndarray = out[:, j]
    return matched


def gltfpack_baseline(anim: Animation, bits: float) -> tuple[int, np.ndarray]:
    """(bytes of the `gltfpack -cc` GLB, decoded positions) at `-vp round(bits)` (1..16)."""
    why = available()
    if why:
        raise RuntimeError(f"gltfpack unavailable: {why}")
    vp = int(min(max(round(bits), 1), 16))
    with tempfile.TemporaryDirectory(prefix="mw-gltfpack-") as td:
        d = Path(td)
        src, packed, plain = d / "in.glb", d / "packed.glb", d / "plain.glb"
        write_morph_glb(anim, src)
        cli = NODE_DIR / "node_modules" / "gltfpack" / "cli.js"
        subprocess.run(["node", str(cli), "-i", str(src), "-o", str(packed), "-cc", "-af", "0",
                        "-vp", str(vp)], check=True, capture_output=True, timeout=3600)
        n = packed.stat().st_size
        js = d / "decode_meshopt.cjs"
        js.write_text(_DECODER_JS)
        subprocess.run(["node", str(js), str(packed), str(plain), str(NODE_DIR / "node_modules")],
                       check=True, capture_output=True, timeout=3600)
        pos = read_morph_glb(plain).astype(np.float32)
    if pos.shape[0] != anim.frames:
        raise RuntimeError(f"gltfpack output has {pos.shape[0]} frames, input {anim.frames}")
    return n, _match(anim, pos)
