"""The glTF 2.0 container: `.gltf` JSON or `.glb`, its buffers, and bounds-checked accessors.

Nothing is trusted: the GLB header and chunk lengths are checked against the file size and
`Limits.max_json_bytes` before any read, buffers load lazily, and every accessor read checks
its count, offsets and stride against the buffer view and buffer before touching bytes.
Sparse accessors are densified, normalized integers dequantized (KHR_mesh_quantization), and
EXT/KHR_meshopt_compression buffer views decoded when the optional `meshopt` package is present.
"""

from __future__ import annotations

import base64
import binascii
import json
import mmap
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import unquote

import numpy as np

from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits

COMPONENT_DTYPES: dict[int, np.dtype[Any]] = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
MESHOPT_EXTENSIONS = ("EXT_meshopt_compression", "KHR_meshopt_compression")
ZERO_ACCESSOR_MAX_BYTES = 256 * 1024**2
"""Largest accessor without a buffer view (all zeros plus sparse values) we will allocate."""
GLB_MAGIC = b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942


def _int(value: Any, what: str, src: str, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise InputError(f"{src}: {what} must be an integer >= {lo}, got {value!r}")
    return value


@dataclass
class GltfDocument:
    """A parsed glTF: its JSON, the GLB binary chunk (if any) and lazily loaded buffers."""

    gltf: dict[str, Any]
    source: str
    base_dir: Path | None
    glb_bin: bytes | None
    limits: Limits
    _buffers: dict[int, bytes] = field(default_factory=dict)
    _views: dict[int, bytes] = field(default_factory=dict)
    _checked: dict[str, list[Any]] = field(default_factory=dict)
    _accessors: dict[tuple[int, bool], np.ndarray] = field(default_factory=dict)
    decoded_bytes: int = 0

    _charging = True

    def charge(self, nbytes: int, what: str) -> None:
        """Count `nbytes` of decoded data against `Limits.max_decoded_bytes` (before
        allocating it)."""
        if not self._charging:
            return
        self.decoded_bytes += int(nbytes)
        if self.decoded_bytes > self.limits.max_decoded_bytes:
            raise InputError(f"{self.source}: decoding {what} exceeds the limit of "
                             f"{self.limits.max_decoded_bytes} decoded bytes")

    def items(self, key: str) -> list[Any]:
        """The top-level array `key` (e.g. "nodes"), checked (once) to be a list of objects."""
        if key in self._checked:
            return self._checked[key]
        value = self.gltf.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise InputError(f"{self.source}: '{key}' must be an array of objects")
        if len(value) > self.limits.max_gltf_items:
            raise InputError(f"{self.source}: {len(value)} {key}, more than the limit of "
                             f"{self.limits.max_gltf_items}")
        self._checked[key] = value
        return value

    def item(self, key: str, index: Any) -> dict[str, Any]:
        """`gltf[key][index]`, with an error naming the bad reference."""
        arr = self.items(key)
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(arr):
            raise InputError(f"{self.source}: {key} index {index!r} does not exist "
                             f"({len(arr)} {key})")
        return arr[index]

    def buffer(self, index: int) -> bytes:
        """The bytes of buffer `index` (GLB chunk, data: URI or a file beside the .gltf)."""
        if index in self._buffers:
            return self._buffers[index]
        b = self.item("buffers", index)
        length = _int(b.get("byteLength"), f"buffers[{index}].byteLength", self.source, 1)
        if length > self.limits.max_file_bytes:
            raise InputError(f"{self.source}: buffers[{index}] of {length} bytes exceeds the limit")
        uri = b.get("uri")
        if uri is None:
            if index != 0 or self.glb_bin is None:
                raise InputError(f"{self.source}: buffers[{index}] has no uri and there is no GLB "
                                 "binary chunk")
            data = self.glb_bin
        elif not isinstance(uri, str):
            raise InputError(f"{self.source}: buffers[{index}].uri must be a string")
        elif uri.startswith("data:"):
            data = self._data_uri(uri, index, length)
        else:
            data = self._external(uri, index, length)
        if len(data) < length:
            raise InputError(f"{self.source}: buffers[{index}] declares {length} bytes but holds "
                             f"only {len(data)}")
        self._buffers[index] = data
        return data

    def _data_uri(self, uri: str, index: int, length: int) -> bytes:
        head, _, payload = uri.partition(",")
        if not head.endswith(";base64"):
            raise InputError(f"{self.source}: buffers[{index}] data URI is not base64")
        if len(payload) > 4 * (length // 3 + 4) + 16:
            raise InputError(f"{self.source}: buffers[{index}] data URI is longer than its "
                             "byteLength")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError):
            raise InputError(f"{self.source}: buffers[{index}] data URI is not valid base64")\
                from None

    def _external(self, uri: str, index: int, length: int) -> bytes:
        rel = unquote(uri)
        parts = PurePosixPath(rel.replace("\\", "/")).parts
        if self.base_dir is None or rel.startswith(("/", "\\")) or ".." in parts or ":" in rel:
            raise InputError(f"{self.source}: buffers[{index}] uri {uri!r} is not a plain relative "
                             "file beside the .gltf")
        p = self.base_dir / rel
        try:
            size = p.stat().st_size
            if size > max(length, 0) + 4096 or size > self.limits.max_file_bytes:
                raise InputError(f"{p}: {size} bytes, but buffers[{index}] declares {length}")
            return p.read_bytes()
        except OSError as e:
            raise InputError(f"{self.source}: buffers[{index}] file {rel!r} cannot be read "
                             f"({e.strerror or e})") from None

    def view(self, index: int) -> tuple[bytes, int, int, int | None]:
        """(data, byteOffset, byteLength, byteStride) of buffer view `index`, bounds checked.

        A meshopt-compressed view is decoded once and returned with offset 0.
        """
        v = self.item("bufferViews", index)
        where = f"bufferViews[{index}]"
        stride = v.get("byteStride")
        if stride is not None:
            stride = _int(stride, f"{where}.byteStride", self.source, 1)
        ext = v.get("extensions") or {}
        for name in MESHOPT_EXTENSIONS:
            if name in ext:
                if index not in self._views:
                    self._views[index] = self._meshopt(ext[name], where, name)
                return self._views[index], 0, len(self._views[index]), stride
        buf = self.buffer(_int(v.get("buffer"), f"{where}.buffer", self.source))
        off = _int(v.get("byteOffset", 0), f"{where}.byteOffset", self.source)
        length = _int(v.get("byteLength"), f"{where}.byteLength", self.source, 1)
        if off + length > len(buf):
            raise InputError(f"{self.source}: {where} (byte offset {off}, length {length}) runs "
                             f"past the end of its buffer ({len(buf)} bytes)")
        return buf, off, length, stride

    def _meshopt(self, ext: Any, where: str, name: str) -> bytes:
        try:
            import meshopt  # type: ignore[import-not-found]
        except ImportError:
            raise InputError(f"{self.source}: {where} uses {name}; install the 'meshopt' package "
                             "to decode it") from None
        if not isinstance(ext, dict):
            raise InputError(f"{self.source}: {where}.extensions.{name} must be an object")
        buf = self.buffer(_int(ext.get("buffer"), f"{where} {name}.buffer", self.source))
        off = _int(ext.get("byteOffset", 0), f"{where} {name}.byteOffset", self.source)
        length = _int(ext.get("byteLength"), f"{where} {name}.byteLength", self.source, 1)
        stride = _int(ext.get("byteStride"), f"{where} {name}.byteStride", self.source, 1)
        count = _int(ext.get("count"), f"{where} {name}.count", self.source, 1)
        mode = ext.get("mode")
        filt = ext.get("filter", "NONE")
        if off + length > len(buf):
            raise InputError(f"{self.source}: {where} compressed range runs past its buffer")
        if count * stride > self.limits.max_file_bytes:
            raise InputError(f"{self.source}: {where} decodes to {count * stride} bytes, over the "
                             "limit")
        if mode not in ("ATTRIBUTES", "TRIANGLES", "INDICES"):
            raise InputError(f"{self.source}: {where} has unknown meshopt mode {mode!r}")
        try:
            out = meshopt.decode_gltf_buffer(
                buf[off : off + length], count, stride, mode,
                None if filt in (None, "NONE") else filt,
            )
        except Exception as e:  # the decoder raises on malformed streams
            raise InputError(f"{self.source}: {where} meshopt data does not decode ({e})") \
                from None
        arr = np.asarray(out)
        if mode != "ATTRIBUTES" and arr.dtype.itemsize != stride:
            arr = arr.astype(np.uint32 if stride == 4 else np.uint16)
        return arr.tobytes()

    def accessor(self, index: Any, *, normalize: bool = True, cache: bool = True) -> np.ndarray:
        """Accessor `index` as `(count, components)`: float32 for float or normalized data
        (dequantized when `normalize`), else the integer type. Sparse values are applied.
        Results are cached (read-only); their size counts against `max_decoded_bytes`. With
        `cache=False` (re-reading an accessor already checked, e.g. one morph target per baked
        frame range) nothing is kept or charged."""
        a = self.item("accessors", index)
        key = (index, normalize)
        if not cache:
            if key in self._accessors:
                return self._accessors[key]
            charge, self._charging = self._charging, False
            try:
                return self._read_accessor(a, index, normalize)
            finally:
                self._charging = charge
        if key not in self._accessors:
            out = self._read_accessor(a, index, normalize)
            out.flags.writeable = False
            self._accessors[key] = out
        return self._accessors[key]

    def _read_accessor(self, a: dict[str, Any], index: int, normalize: bool) -> np.ndarray:
        where = f"accessors[{index}]"
        ctype = a.get("componentType")
        if not isinstance(ctype, int) or ctype not in COMPONENT_DTYPES:
            raise InputError(f"{self.source}: {where} has unknown componentType {ctype!r}")
        dtype = COMPONENT_DTYPES[ctype]
        atype = a.get("type")
        if not isinstance(atype, str) or atype not in TYPE_SIZES:
            raise InputError(f"{self.source}: {where} has unknown type {atype!r}")
        ncomp = TYPE_SIZES[atype]
        if atype in ("MAT2", "MAT3") and dtype.itemsize < 4:
            raise InputError(f"{self.source}: {where}: padded {atype} of small integers is not "
                             "supported")
        count = _int(a.get("count"), f"{where}.count", self.source, 1)
        elem = ncomp * dtype.itemsize
        if count * elem > self.limits.max_file_bytes:
            raise InputError(f"{self.source}: {where} claims {count} elements, over the limit")
        self.charge(count * ncomp * 8, where)  # bound on the raw copy plus a float32 one
        if "bufferView" not in a and count * elem > ZERO_ACCESSOR_MAX_BYTES:
            raise InputError(f"{self.source}: {where} without a buffer view claims {count} "
                             "elements, over the limit")
        if "bufferView" in a:
            data, view_off, view_len, stride = self.view(
                _int(a["bufferView"], f"{where}.bufferView", self.source))
            off = _int(a.get("byteOffset", 0), f"{where}.byteOffset", self.source)
            step = stride or elem
            if step < elem:
                raise InputError(f"{self.source}: {where}: byteStride {step} is smaller than an "
                                 f"element ({elem} bytes)")
            need = off + step * (count - 1) + elem
            if need > view_len:
                raise InputError(f"{self.source}: {where} needs {need} bytes (byte offset {off}, "
                                 f"{count} x {step}) but its buffer view holds {view_len}")
            if off % dtype.itemsize or (view_off + off) % dtype.itemsize:
                raw = np.frombuffer(bytes(data[view_off + off : view_off + need]), np.uint8)
                start = 0
            else:
                raw = np.frombuffer(data, np.uint8)
                start = view_off + off
            out = np.ndarray((count, ncomp), dtype=dtype, buffer=raw, offset=start,
                             strides=(step, dtype.itemsize)).copy()
        else:
            out = np.zeros((count, ncomp), dtype=dtype)
        sparse = a.get("sparse")
        if sparse is not None:
            self._apply_sparse(out, sparse, where)
        if dtype.kind == "f":
            return out.astype(np.float32, copy=False)
        if normalize and a.get("normalized"):
            return dequantize(out)
        return out

    def _apply_sparse(self, out: np.ndarray, sparse: Any, where: str) -> None:
        if not isinstance(sparse, dict):
            raise InputError(f"{self.source}: {where}.sparse must be an object")
        n = _int(sparse.get("count"), f"{where}.sparse.count", self.source, 1)
        if n > len(out):
            raise InputError(f"{self.source}: {where}.sparse.count {n} exceeds the accessor count")
        ind, val = sparse.get("indices"), sparse.get("values")
        if not isinstance(ind, dict) or not isinstance(val, dict):
            raise InputError(f"{self.source}: {where}.sparse needs indices and values")
        itype = ind.get("componentType")
        if not isinstance(itype, int) or itype not in (5121, 5123, 5125):
            raise InputError(f"{self.source}: {where}.sparse.indices componentType {itype!r}")
        idx = self._packed(ind, COMPONENT_DTYPES[itype], n, 1, f"{where}.sparse.indices")
        vals = self._packed(val, out.dtype, n, out.shape[1], f"{where}.sparse.values")
        idx = idx.reshape(-1).astype(np.int64)
        if len(idx) and (idx.max() >= len(out) or np.any(np.diff(idx) <= 0)):
            raise InputError(f"{self.source}: {where}.sparse.indices must be strictly increasing "
                             f"and below {len(out)}")
        out[idx] = vals

    def _packed(self, ref: dict[str, Any], dtype: np.dtype, n: int, ncomp: int,
                where: str) -> np.ndarray:
        data, view_off, view_len, _ = self.view(
            _int(ref.get("bufferView"), f"{where}.bufferView", self.source))
        off = _int(ref.get("byteOffset", 0), f"{where}.byteOffset", self.source)
        need = off + n * ncomp * dtype.itemsize
        if need > view_len:
            raise InputError(f"{self.source}: {where} needs {need} bytes but its buffer view "
                             f"holds {view_len}")
        chunk = bytes(data[view_off + off : view_off + need])
        return np.frombuffer(chunk, dtype=dtype).reshape(n, ncomp)


def dequantize(values: np.ndarray) -> np.ndarray:
    """Normalized integers to float32 as the glTF spec says (signed: max(c / max, -1))."""
    info = np.iinfo(values.dtype)
    f = values.astype(np.float32) / np.float32(info.max)
    return np.maximum(f, -1.0) if info.min < 0 else f


def _parse_json(text: bytes, src: str) -> dict[str, Any]:
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise InputError(f"{src}: glTF JSON does not parse ({type(e).__name__}: "
                         f"{str(e)[:200]})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{src}: glTF JSON must be an object")
    asset = doc.get("asset")
    version = asset.get("version") if isinstance(asset, dict) else None
    if not isinstance(version, str) or not version.startswith("2."):
        raise InputError(f"{src}: not a glTF 2.0 file (asset.version {version!r})")
    return doc


def _map(f: Any, offset: int, length: int) -> bytes:
    """`length` bytes of open file `f` from `offset`: a read-only memory map (pages are read
    when an accessor touches them), or a plain read where the file cannot be mapped."""
    if length == 0:
        return b""
    try:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        f.seek(offset)
        data: bytes = f.read(length)
        f.seek(offset + length)
        return data
    f.seek(offset + length)
    return memoryview(mm)[offset : offset + length]  # type: ignore[return-value]


def load_gltf(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> GltfDocument:
    """Open a `.gltf` or `.glb` (sniffed by the `glTF` magic), checking sizes before reading."""
    p = Path(path)
    src = str(p)
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            magic = f.read(4)
            if magic != GLB_MAGIC:
                if size > limits.max_json_bytes:
                    raise InputError(f"{src}: glTF JSON of {size} bytes exceeds the limit of "
                                     f"{limits.max_json_bytes}")
                text = magic + f.read(size)
                return GltfDocument(_parse_json(text, src), src, p.parent, None, limits)
            return _load_glb(f, size, src, limits, p.parent)
    except OSError as e:
        raise InputError(f"{src}: cannot read ({e.strerror or e})") from None


def _load_glb(f: Any, size: int, src: str, limits: Limits, base: Path) -> GltfDocument:
    head = f.read(8)
    if len(head) < 8:
        raise InputError(f"{src}: truncated GLB header ({4 + len(head)} of 12 bytes)")
    version, length = struct.unpack("<II", head)
    if version != 2:
        raise InputError(f"{src}: GLB version {version} is not 2 (byte offset 4)")
    if length > size:
        raise InputError(f"{src}: GLB header declares {length} bytes but the file has {size} "
                         "(truncated)")
    pos = 12
    doc: dict[str, Any] | None = None
    bin_chunk: bytes | None = None
    while pos + 8 <= length:
        chunk_len, chunk_type = struct.unpack("<II", f.read(8))
        body_at = pos + 8
        if body_at + chunk_len > length:
            raise InputError(f"{src}: GLB chunk at byte offset {pos} declares {chunk_len} bytes, "
                             f"past the end of the file ({length} bytes)")
        if doc is None:
            if chunk_type != CHUNK_JSON:
                raise InputError(f"{src}: first GLB chunk (byte offset {pos}) is not JSON")
            if chunk_len > limits.max_json_bytes:
                raise InputError(f"{src}: GLB JSON chunk of {chunk_len} bytes exceeds the limit "
                                 f"of {limits.max_json_bytes}")
            doc = _parse_json(f.read(chunk_len), src)
        elif chunk_type == CHUNK_BIN and bin_chunk is None:
            if chunk_len > limits.max_file_bytes:
                raise InputError(f"{src}: GLB binary chunk of {chunk_len} bytes exceeds the limit")
            bin_chunk = _map(f, body_at, chunk_len)
        else:
            f.seek(chunk_len, 1)
        pos = body_at + chunk_len
    if doc is None:
        raise InputError(f"{src}: GLB has no JSON chunk")
    if pos != length:
        raise InputError(f"{src}: GLB ends inside a chunk header at byte offset {pos}")
    return GltfDocument(doc, src, base, bin_chunk, limits)
