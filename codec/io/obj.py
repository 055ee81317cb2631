"""Wavefront OBJ: one mesh (one animation frame) read from and written to text.

The parser keeps the file's vertex order, unreferenced vertices, polygon faces and every
`v`, `v/vt`, `v//vn`, `v/vt/vn` corner form (normals are ignored). It has a vectorised fast
path for the common layout and falls back to a line-by-line parser, which is also the one that
names the offending line in every error.

`parse_obj_stream` reads a file as a stream of byte pieces: large files are parsed piece by
piece (a few MiB at a time), so memory follows the geometry, not the text, and vertex, face
and corner counts are checked against `Limits` before each piece is parsed.
"""

from __future__ import annotations

import io
import re
import warnings
from array import array
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from codec.animation import Faces
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits

PIECE_BYTES = 4 * 1024**2
"""Text parsed at a time by `parse_obj_stream` (pieces end on a line boundary), in bytes."""
MAX_LINE_BYTES = 64 * 1024**2
"""Longest OBJ line accepted, in bytes (a file without newlines is refused past this)."""
SLOW_PARSE_MAX_BYTES = 16 * 1024**2
"""Largest OBJ file the line-by-line parser takes (irregular files: relative indices, mixed
corner forms), in bytes; larger regular files are parsed piece by piece."""

@dataclass
class ObjMesh:
    """One parsed OBJ file.

    positions: `(V, 3)` float64 in file units, file order (float32 when parsed piece by piece
    from a large file). faces: polygon faces (0-based).
    uvs: `(Vt, 2)` float64 or None; uv_indices: `(sum(sizes),)` int64 indices into `uvs`, one
    per face corner, or None (no `vt`, or only some corners have one).
    face_block: the `f` lines, each newline-terminated, used to compare frames cheaply.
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


def _runs(starts: np.ndarray, ends: np.ndarray, mask: np.ndarray) -> tuple[list[int], list[int]]:
    """Byte (start, end) lists of the runs of consecutive masked lines (empty: none masked)."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return [], []
    brk = np.flatnonzero(np.diff(idx) != 1)
    run_first = np.concatenate(([idx[0]], idx[brk + 1]))
    run_last = np.append(idx[brk], idx[-1])
    return starts[run_first].tolist(), ends[run_last].tolist()


def _gather(data: bytes, starts: np.ndarray, ends: np.ndarray, mask: np.ndarray) -> bytes:
    """The bytes of the masked lines, joined (contiguous runs are sliced, not split)."""
    s, e = _runs(starts, ends, mask)
    if not s:
        return b""
    if len(s) == 1:
        return data[s[0] : e[0]]
    return b"\n".join(data[a:b] for a, b in zip(s, e, strict=True))


def _face_text(data: bytes, starts: np.ndarray, ends: np.ndarray, mask: np.ndarray) -> bytes:
    """The masked (`f`) lines, each ending in one newline, concatenated: the same text for the
    same face lines wherever the file was cut into pieces."""
    s, e = _runs(starts, ends, mask)
    if not s:
        return b""
    out = [data[a:b] for a, b in zip(s, e, strict=True)]
    if not out[-1].endswith(b"\n"):
        out[-1] += b"\n"
    return out[0] if len(out) == 1 else b"".join(out)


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
    face_block = _face_text(data, starts, ends, kinds[2])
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
        return _slow_parse(_Lines(data), source, want_uvs=want_uvs, face_block=face_block)
    return ObjMesh(pos, faces, uvs, uv_idx, face_block)


def _fast_vertices(block: bytes, count: int) -> np.ndarray:
    """`v x y z` lines, or uniformly `v x y z w` / `v x y z r g b` (extra values dropped)."""
    buf = np.frombuffer(block, dtype=np.uint8)
    ws = (buf == 32) | (buf == 10) | (buf == 13) | (buf == 9)
    start = ~ws
    start[1:] &= ws[:-1]
    tok = np.flatnonzero(start)
    if len(tok) == 4 * count and np.all(buf[tok[::4]] == ord("v")) and \
            np.count_nonzero(buf[tok] == ord("v")) == count:
        # every line is `v x y z`: parsed without a list of tokens
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                vals = np.fromstring(block.replace(b"v", b" "), dtype=np.float64, sep=" ")
            except (DeprecationWarning, ValueError):
                vals = np.zeros(0)
        if len(vals) == 3 * count:
            return vals.reshape(-1, 3)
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


class _Lines:
    """The lines of `data`, re-iterable, made one at a time (no list of every line)."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __iter__(self) -> Iterator[bytes]:
        return (ln.rstrip(b"\n") for ln in io.BytesIO(self.data))


def _slow_parse(lines: Iterable[bytes], source: str, *, want_uvs: bool,
                face_block: bytes) -> ObjMesh:
    """Line-by-line reference parser; every error names the line. `lines` is iterated twice
    (counts, then values); values accumulate in typed arrays (memory follows the geometry)."""
    nv = sum(1 for ln in lines if _is(b"v", ln))
    nvt = sum(1 for ln in lines if _is(b"vt", ln))
    pos = array("d")
    uvs = array("d")
    vidx = array("q")
    tidx = array("q")
    sizes = array("q")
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
            pos.extend((x, y, z))
        elif key == b"vt":
            try:
                u = float(toks[1]) if len(toks) > 1 else 0.0
                v = float(toks[2]) if len(toks) > 2 else 0.0
            except ValueError:
                raise InputError(f"{where}: bad texture coordinate in {line[:80]!r}") from None
            if not abs(u) <= FLOAT32_MAX or not abs(v) <= FLOAT32_MAX:
                raise InputError(f"{where}: texture coordinate is not finite in float32")
            uvs.extend((u, v))
        elif key == b"f":
            corners = toks[1:]
            if len(corners) < 3:
                raise InputError(f"{where}: face has {len(corners)} corners (needs >= 3)")
            for c in corners:
                parts = c.split(b"/")
                if len(parts) > 3:
                    raise InputError(f"{where}: bad face corner {c!r}")
                vidx.append(_index(parts[0], len(pos) // 3, "vertex", where, nv))
                if len(parts) > 1 and parts[1]:
                    tidx.append(_index(parts[1], len(uvs) // 2, "texture", where, nvt))
                else:
                    all_uv = False
            sizes.append(len(corners))
    positions = np.frombuffer(pos, dtype=np.float64).reshape(-1, 3).copy()
    faces = Faces(np.frombuffer(vidx, dtype=np.int64).copy(),
                  np.frombuffer(sizes, dtype=np.int64).copy())
    uv_arr = uv_idx = None
    if want_uvs and all_uv and tidx and len(tidx) == len(vidx):
        uv_arr = np.frombuffer(uvs, dtype=np.float64).reshape(-1, 2).copy()
        uv_idx = np.frombuffer(tidx, dtype=np.int64).copy()
    return ObjMesh(positions, faces, uv_arr, uv_idx, face_block)


def _check_counts(source: str, nv: int, nf: int, nc: int, limits: Limits) -> None:
    if nv > limits.max_vertices:
        raise InputError(f"{source}: more than {limits.max_vertices} vertices "
                         "(limit max_vertices)")
    if nf > limits.max_faces:
        raise InputError(f"{source}: more than {limits.max_faces} faces (limit max_faces)")
    if nc > limits.max_corners:
        raise InputError(f"{source}: more than {limits.max_corners} face corners "
                         "(limit max_corners)")


def line_pieces(chunks: Iterable[bytes], source: str,
                piece_bytes: int | None = None) -> Iterator[bytes]:
    """Re-cut a byte stream into pieces of about `piece_bytes` that end on a line boundary
    (never inside a `\\` continuation); classic Mac `\\r` line ends become `\\n`."""
    piece_bytes = piece_bytes or PIECE_BYTES
    buf = bytearray()
    mac: bool | None = None
    for chunk in chunks:
        if mac is None and chunk:
            mac = chunk.find(b"\n") < 0 and chunk.find(b"\r") >= 0
        buf += chunk.replace(b"\r", b"\n") if mac else chunk
        while len(buf) >= piece_bytes:
            cut = buf.rfind(b"\n", 0, max(piece_bytes, 1))
            while cut > 0 and buf[cut - 1 : cut] == b"\\" or (
                    cut > 1 and buf[cut - 2 : cut] == b"\\\r"):
                cut = buf.rfind(b"\n", 0, cut - 1)
            if cut < 0:
                cut = buf.find(b"\n", piece_bytes)
                if cut < 0:
                    if len(buf) > MAX_LINE_BYTES:
                        raise InputError(f"{source}: a line longer than {MAX_LINE_BYTES} bytes")
                    break
            yield bytes(buf[: cut + 1])
            del buf[: cut + 1]
    if buf:
        yield bytes(buf)


class _Irregular(Exception):
    """The piecewise fast path cannot take this file: parse it line by line."""


def parse_obj_stream(
    open_chunks: Callable[[], Iterable[bytes]],
    source: str,
    *,
    want_uvs: bool = True,
    same_faces_as: bytes | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> ObjMesh:
    """Parse OBJ text given as a stream of byte pieces (`open_chunks()` starts it; it is called
    again only to re-read an irregular file for the line-by-line parser).

    A file that fits in one piece is `parse_obj`. A larger one is parsed piece by piece: the
    vertex, face and corner counts are checked against `limits` before each piece is parsed,
    and memory holds the geometry (float32 positions, int64 faces) and one piece of text. With
    `same_faces_as` (another frame's `face_block`) the faces are compared as text and not
    parsed when they are equal (`faces` is then empty, as in `parse_obj`).
    """
    pieces = line_pieces(open_chunks(), source)
    first = next(pieces, b"")
    second = next(pieces, None)
    if second is None:
        mesh = parse_obj(first, source, want_uvs=want_uvs, same_faces_as=same_faces_as)
        _check_counts(source, len(mesh.positions), mesh.faces.count, len(mesh.faces.indices),
                      limits)
        return mesh
    if b"\x00" in first[:4096]:
        raise InputError(f"{source}: not a text OBJ file (binary data at the start)")

    def all_pieces() -> Iterator[bytes]:
        yield first
        yield second
        yield from pieces

    try:
        try:
            return _parse_pieces(all_pieces(), source, want_uvs, same_faces_as, limits)
        except _Different:  # faces written differently: parse and compare them by value
            return _parse_pieces(line_pieces(open_chunks(), source), source, want_uvs, None,
                                 limits)
    except _Irregular:
        pass
    data = bytearray()
    for chunk in open_chunks():
        data += chunk
        if len(data) > SLOW_PARSE_MAX_BYTES:
            raise InputError(
                f"{source}: this OBJ needs the line-by-line parser (irregular vertex lines, "
                f"relative, mixed or out-of-range face indices) and is over its "
                f"{SLOW_PARSE_MAX_BYTES}-byte limit")
    mesh = parse_obj(bytes(data), source, want_uvs=want_uvs)
    _check_counts(source, len(mesh.positions), mesh.faces.count, len(mesh.faces.indices),
                  limits)
    return mesh


def _parse_pieces(pieces: Iterable[bytes], source: str, want_uvs: bool,
                  same_faces_as: bytes | None, limits: Limits) -> ObjMesh:
    """The piecewise fast path of `parse_obj_stream`; raises _Irregular for anything unusual
    (the caller then re-reads the file for the line-by-line parser)."""
    pos_parts: list[np.ndarray] = []
    uv_parts: list[np.ndarray] = []
    idx_parts: list[np.ndarray] = []
    size_parts: list[np.ndarray] = []
    uvi_parts: list[np.ndarray] = []
    has_uv: bool | None = None
    face_text: list[bytes] = []
    nv = nvt = nf = nc = 0
    f_at = 0  # bytes of `same_faces_as` matched so far
    same = same_faces_as is not None
    try:
        for raw in pieces:
            data = _normalise(raw)
            starts, ends, kinds = _line_kinds(data)
            n_v, n_vt, n_f = (int(np.count_nonzero(k)) for k in kinds)
            _check_counts(source, nv + n_v, nf + n_f, nc + 3 * n_f, limits)
            if n_v:
                pos = _fast_vertices(_gather(data, starts, ends, kinds[0]), n_v)
                if not (np.abs(pos) <= FLOAT32_MAX).all():
                    raise _Irregular
                pos_parts.append(pos.astype(np.float32))
            if n_vt and want_uvs:
                uv = _fast_uvs(_gather(data, starts, ends, kinds[1]), n_vt)
                if not (np.abs(uv) <= FLOAT32_MAX).all():
                    raise _Irregular
                uv_parts.append(uv.astype(np.float32))
            nv, nvt, nf = nv + n_v, nvt + n_vt, nf + n_f
            if not n_f:
                continue
            text = _face_text(data, starts, ends, kinds[2])
            if same:
                assert same_faces_as is not None
                if same_faces_as[f_at : f_at + len(text)] == text:
                    f_at += len(text)
                    continue
                raise _Different
            faces, uvi = _fast_faces(text, n_f, np.iinfo(np.int64).max)
            nc += len(faces.indices)
            _check_counts(source, nv, nf, nc, limits)
            piece_uv = uvi is not None
            if has_uv is None:
                has_uv = piece_uv
            elif has_uv != piece_uv:
                raise _Irregular
            idx_parts.append(faces.indices)
            size_parts.append(faces.sizes)
            if uvi is not None:
                uvi_parts.append(uvi)
            face_text.append(text)
    except (ValueError, IndexError):
        raise _Irregular from None
    if same and same_faces_as is not None and f_at != len(same_faces_as):
        raise _Different
    positions = np.concatenate(pos_parts) if pos_parts else np.zeros((0, 3), np.float32)
    del pos_parts
    if same:
        empty = Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))
        assert same_faces_as is not None
        return ObjMesh(positions, empty, None, None, same_faces_as)
    indices = np.concatenate(idx_parts) if idx_parts else np.zeros(0, np.int64)
    sizes = np.concatenate(size_parts) if size_parts else np.zeros(0, np.int64)
    if len(indices) and (indices.min() < 0 or indices.max() >= nv):
        raise _Irregular
    uvs = uv_idx = None
    if want_uvs and has_uv:
        uv_idx = np.concatenate(uvi_parts)
        uvs = np.concatenate(uv_parts) if uv_parts else np.zeros((0, 2), np.float32)
        if len(uv_idx) and (uv_idx.min() < 0 or uv_idx.max() >= len(uvs)):
            raise _Irregular
    return ObjMesh(positions, Faces(indices, sizes), uvs, uv_idx, b"".join(face_text))


class _Different(Exception):
    """A later frame's face text differs from the first frame's."""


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
