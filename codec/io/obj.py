"""Wavefront OBJ: one mesh (one animation frame) read from and written to text.

The parser keeps the file's vertex order, unreferenced vertices, polygon faces and every
`v`, `v/vt`, `v//vn`, `v/vt/vn` corner form (normals are ignored). It has a vectorised fast
path for the common layout and falls back to a line-by-line parser, which is also the one that
names the offending line in every error.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from codec.animation import Faces
from codec.errors import InputError


@dataclass
class ObjMesh:
    """One parsed OBJ file.

    positions: `(V, 3)` float64 in file units, file order. faces: polygon faces (0-based).
    uvs: `(Vt, 2)` float64 or None; uv_indices: `(sum(sizes),)` int64 indices into `uvs`, one
    per face corner, or None (no `vt`, or only some corners have one).
    face_block: the raw `f` lines, used to compare frames cheaply.
    """

    positions: np.ndarray
    faces: Faces
    uvs: np.ndarray | None
    uv_indices: np.ndarray | None
    face_block: bytes


_CONTINUATION = re.compile(rb"\\\r?\n")
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _normalise(data: bytes) -> bytes:
    """Join `\\` line continuations and strip leading blanks (both rare: checked cheaply)."""
    if data.find(b"\n") < 0 and data.find(b"\r") >= 0:
        data = data.replace(b"\r", b"\n")  # classic Mac line endings
    if data.find(b"\\") >= 0:
        data = _CONTINUATION.sub(b" ", data)  # line continuations (shifts line numbers)
    buf = np.frombuffer(data, dtype=np.uint8)
    if len(buf):
        first = np.concatenate(([buf[0]], buf[1:][buf[:-1] == 10]))
        if np.any((first == 32) | (first == 9)):
            data = b"\n".join(ln.lstrip() for ln in data.split(b"\n"))
    return data


def _is(prefix: bytes, line: bytes) -> bool:
    return line[: len(prefix)] == prefix and line[len(prefix) : len(prefix) + 1] in (b" ", b"\t")


def _line_kinds(data: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Line start/end byte offsets and masks of `v`, `vt`, `f` lines, vectorised."""
    buf = np.frombuffer(data + b"\n\n\n", dtype=np.uint8)
    nl = np.flatnonzero(buf[: len(data)] == 10)
    starts = np.concatenate(([0], nl + 1))
    starts = starts[starts < len(data)]
    ends = np.append(starts[1:], len(data))
    c0, c1, c2 = buf[starts], buf[starts + 1], buf[starts + 2]
    sep1 = (c1 == 32) | (c1 == 9)
    is_v = (c0 == ord("v")) & sep1
    is_vt = (c0 == ord("v")) & (c1 == ord("t")) & ((c2 == 32) | (c2 == 9))
    is_f = (c0 == ord("f")) & sep1
    return starts, ends, np.stack([is_v, is_vt, is_f])


def _gather(data: bytes, starts: np.ndarray, ends: np.ndarray, mask: np.ndarray) -> bytes:
    """The bytes of the masked lines, joined (contiguous runs are sliced, not split)."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return b""
    brk = np.flatnonzero(np.diff(idx) != 1)
    run_first = np.concatenate(([idx[0]], idx[brk + 1]))
    run_last = np.append(idx[brk], idx[-1])
    s, e = starts[run_first].tolist(), ends[run_last].tolist()
    if len(s) == 1:
        return data[s[0] : e[0]]
    return b"\n".join(data[a:b] for a, b in zip(s, e, strict=True))


def parse_obj(
    data: bytes, source: str, *, want_uvs: bool = True, same_faces_as: bytes | None = None
) -> ObjMesh:
    """Parse OBJ text. `source` names the file in errors.

    If `same_faces_as` equals this file's raw face block, the faces are not parsed again and the
    returned `faces` is empty (the caller reuses its own).
    """
    if b"\x00" in data[:4096]:
        raise InputError(f"{source}: not a text OBJ file (binary data at the start)")
    data = _normalise(data)
    starts, ends, kinds = _line_kinds(data)
    n_v, n_vt, n_f = (int(k.sum()) for k in kinds)
    face_block = _gather(data, starts, ends, kinds[2])
    try:
        pos = _fast_vertices(_gather(data, starts, ends, kinds[0]), n_v)
        if not (np.abs(pos) <= FLOAT32_MAX).all():  # NaN, inf or beyond float32
            raise ValueError
        if same_faces_as is not None and face_block == same_faces_as:
            faces = Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))
            uv_idx = None
        else:
            faces, uv_idx = _fast_faces(face_block, n_f, len(pos))
        uvs = None
        if want_uvs and uv_idx is not None:
            uvs = _fast_uvs(_gather(data, starts, ends, kinds[1]), n_vt)
            if len(uv_idx) and (uv_idx.min() < 0 or uv_idx.max() >= len(uvs)):
                raise ValueError
            if not (np.abs(uvs) <= FLOAT32_MAX).all():
                raise ValueError
        if not want_uvs:
            uv_idx = None
    except (ValueError, IndexError):
        return _slow_parse(data.split(b"\n"), source, want_uvs=want_uvs, face_block=face_block)
    return ObjMesh(pos, faces, uvs, uv_idx, face_block)


def _fast_vertices(block: bytes, count: int) -> np.ndarray:
    """`v x y z` lines, or uniformly `v x y z w` / `v x y z r g b` (extra values dropped)."""
    toks = block.split()
    if len(toks) == 4 * count:
        del toks[::4]
        return np.array(toks, dtype=np.float64).reshape(-1, 3)
    for k in (5, 7):
        if count and len(toks) == k * count and set(toks[::k]) == {b"v"}:
            rows = np.array(toks, dtype=object).reshape(count, k)
            return rows[:, 1:4].astype(np.float64)
    raise ValueError("irregular v lines")


def _fast_uvs(block: bytes, count: int) -> np.ndarray:
    toks = block.split()
    if len(toks) == 3 * count:
        del toks[::3]
        return np.array(toks, dtype=np.float64).reshape(-1, 2)
    if len(toks) == 4 * count:
        return np.array(toks, dtype=object).reshape(-1, 4)[:, 1:3].astype(np.float64)
    raise ValueError("irregular vt lines")


def _fast_faces(block: bytes, nfaces: int, nverts: int) -> tuple[Faces, np.ndarray | None]:
    """Vectorised `f` block parser: token boundaries and per-corner slash counts from the bytes,
    integers with one `np.fromstring`. Raises ValueError for anything unusual."""
    if nfaces == 0:
        return Faces(np.zeros(0, np.int64), np.zeros(0, np.int64)), None
    if block.find(b"-") >= 0:
        raise ValueError("relative indices: use the sequential parser")
    buf = np.frombuffer(block, dtype=np.uint8)
    ws = (buf == 32) | (buf == 10) | (buf == 13) | (buf == 9)
    start = ~ws
    start[1:] &= ws[:-1]
    is_f = start & (buf == ord("f"))
    tok_face = np.cumsum(is_f)[start] - 1  # face of each token ('f' tokens included)
    if int(is_f.sum()) != nfaces or tok_face[0] != 0:
        raise ValueError
    sizes = np.bincount(tok_face, minlength=nfaces) - 1
    if sizes.min() < 3:
        raise ValueError("face with fewer than 3 corners")
    n = int(sizes.sum())
    text = block.replace(b"f", b" ")
    uv_idx = None
    slash = buf == ord("/")
    if not slash.any():
        vi = np.fromstring(text, dtype=np.int64, sep=" ")
        if len(vi) != n:
            raise ValueError
    else:
        tok_id = np.cumsum(start) - 1
        per_tok = np.bincount(tok_id[slash], minlength=len(tok_face))
        per_corner = per_tok[buf[start] != ord("f")]
        k = int(per_corner[0])
        if k not in (1, 2) or np.any(per_corner != k) or np.any(per_tok[buf[start] == ord("f")]):
            raise ValueError("mixed corner forms")
        arr = np.fromstring(text.replace(b"//", b"/0/").replace(b"/", b" "), dtype=np.int64,
                            sep=" ")
        if len(arr) != (k + 1) * n:
            raise ValueError
        arr = arr.reshape(n, k + 1)
        vi = arr[:, 0]
        if (arr[:, 1] > 0).all():
            uv_idx = arr[:, 1] - 1
        elif (arr[:, 1] != 0).any():
            raise ValueError("some corners without vt: use the sequential parser")
    if vi.min() < 1 or vi.max() > nverts:
        raise ValueError("index out of range")
    return Faces(vi - 1, sizes.astype(np.int64)), uv_idx


def _index(tok: bytes, count: int, what: str, where: str, limit: int) -> int:
    try:
        i = int(tok)
    except ValueError:
        raise InputError(f"{where}: bad {what} index {tok!r}") from None
    if i < 0:
        i = count + i  # relative: -1 is the last one defined so far
    else:
        i -= 1
    if i < 0 or i >= limit:
        raise InputError(f"{where}: {what} index {tok.decode(errors='replace')} out of range")
    return i


def _slow_parse(lines: list[bytes], source: str, *, want_uvs: bool, face_block: bytes) -> ObjMesh:
    """Line-by-line reference parser; every error names the line."""
    nv = sum(1 for ln in lines if _is(b"v", ln))
    nvt = sum(1 for ln in lines if _is(b"vt", ln))
    pos: list[tuple[float, float, float]] = []
    uvs: list[tuple[float, float]] = []
    vidx: list[int] = []
    tidx: list[int] = []
    sizes: list[int] = []
    all_uv = True
    for lineno, line in enumerate(lines, 1):
        toks = line.split()
        if not toks:
            continue
        key = toks[0]
        where = f"{source}: line {lineno}"
        if key == b"v":
            if len(toks) < 4:
                raise InputError(f"{where}: vertex needs 3 coordinates")
            try:
                x, y, z = (float(t) for t in toks[1:4])
            except ValueError:
                raise InputError(f"{where}: bad vertex coordinate in {line[:80]!r}") from None
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                raise InputError(f"{where}: non-finite vertex coordinate (NaN or inf)")
            if max(abs(x), abs(y), abs(z)) > FLOAT32_MAX:
                raise InputError(f"{where}: vertex coordinate beyond the float32 range")
            pos.append((x, y, z))
        elif key == b"vt":
            try:
                u = float(toks[1]) if len(toks) > 1 else 0.0
                v = float(toks[2]) if len(toks) > 2 else 0.0
            except ValueError:
                raise InputError(f"{where}: bad texture coordinate in {line[:80]!r}") from None
            if not abs(u) <= FLOAT32_MAX or not abs(v) <= FLOAT32_MAX:
                raise InputError(f"{where}: texture coordinate is not finite in float32")
            uvs.append((u, v))
        elif key == b"f":
            corners = toks[1:]
            if len(corners) < 3:
                raise InputError(f"{where}: face has {len(corners)} corners (needs >= 3)")
            for c in corners:
                parts = c.split(b"/")
                if len(parts) > 3:
                    raise InputError(f"{where}: bad face corner {c!r}")
                vidx.append(_index(parts[0], len(pos), "vertex", where, nv))
                if len(parts) > 1 and parts[1]:
                    tidx.append(_index(parts[1], len(uvs), "texture", where, nvt))
                else:
                    all_uv = False
            sizes.append(len(corners))
    positions = np.array(pos, dtype=np.float64).reshape(-1, 3)
    faces = Faces(np.array(vidx, dtype=np.int64), np.array(sizes, dtype=np.int64))
    uv_arr = uv_idx = None
    if want_uvs and all_uv and tidx and len(tidx) == len(vidx):
        uv_arr = np.array(uvs, dtype=np.float64).reshape(-1, 2)
        uv_idx = np.array(tidx, dtype=np.int64)
    return ObjMesh(positions, faces, uv_arr, uv_idx, face_block)


def read_obj(path: str | Path) -> ObjMesh:
    """Read one OBJ file (see `parse_obj`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror or e})") from None
    return parse_obj(data, str(p))


def format_faces(faces: Faces, uv_indices: np.ndarray | None = None) -> bytes:
    """The `f` lines (1-based, `v/vt` when `uv_indices` is given), newline-terminated."""
    if faces.count == 0:
        return b""
    idx = faces.indices + 1
    if uv_indices is not None:
        corner = np.char.add(np.char.add(idx.astype(str), "/"), (uv_indices + 1).astype(str))
    else:
        corner = idx.astype(str)
    off = faces.offsets
    lines = ["f " + " ".join(corner[off[i] : off[i + 1]]) for i in range(faces.count)]
    return ("\n".join(lines) + "\n").encode()


def format_vertices(positions: np.ndarray) -> bytes:
    """`v x y z` lines for `(V, 3)` positions, with enough digits to round-trip float32."""
    p = np.asarray(positions)
    fmt = "v %.9g %.9g %.9g\n" if p.dtype == np.float32 else "v %.17g %.17g %.17g\n"
    return ((fmt * len(p)) % tuple(p.reshape(-1).tolist())).encode()


def format_uvs(uvs: np.ndarray) -> bytes:
    """`vt u v` lines for `(Vt, 2)` texture coordinates."""
    u = np.asarray(uvs, dtype=np.float64)
    return (("vt %.9g %.9g\n" * len(u)) % tuple(u.reshape(-1).tolist())).encode()


def write_obj(
    path: str | Path,
    positions: np.ndarray,
    faces: Faces,
    uvs: np.ndarray | None = None,
    uv_indices: np.ndarray | None = None,
) -> None:
    """Write one OBJ file: `v` lines in order, then `vt` (if any), then `f` lines."""
    has_uv = uvs is not None and uv_indices is not None
    parts = [format_vertices(positions)]
    if has_uv:
        parts.append(format_uvs(uvs))  # type: ignore[arg-type]
    parts.append(format_faces(faces, uv_indices if has_uv else None))
    Path(path).write_bytes(b"".join(parts))
