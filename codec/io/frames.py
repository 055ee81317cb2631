"""Incremental frame sources and cheap probes: read an animation a frame range at a time.

`open_frames(path)` gives a `FrameSource`: the connectivity (`faces`, UVs), `frames`,
`vertices` and `fps` at once, then `read(start, stop)` -> `(stop - start, V, 3)` float32 reading
only what those frames need: one file (OBJ folder) or member (OBJ zip) per frame, a memory map
of an uncompressed `.npz`'s positions (a compressed one is streamed once, forward, with bounded
memory), the glTF scene baked for those frames only, the PC2/MDD records by seeking.

`probe(path)` gives the real counts (`Probe`) by reading the structure and at most the first
frame, e.g. to estimate a job's memory before the heavy work. Errors are InputErrors naming the
file, member and limit, as for `read_animation`.

Writers that take frames in pieces (a decoder writing segment by segment): `open_writer(path,
faces, vertices, fps, total=T)` -> `FrameWriter.write(positions)` for OBJ folders, OBJ zips,
PC2, and (with `total`) npz and MDD.
"""

from __future__ import annotations

import io
import struct
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from codec.animation import Animation, Faces
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits


@dataclass(frozen=True)
class Probe:
    """Real counts of an input, read cheaply (structure and at most the first frame).

    frames: T; vertices: V; faces: F; corners: total face corners (sum of face sizes);
    fps: the stored frame rate, or None (OBJ stores none); format: the reader used;
    position_bytes: T * V * 12, the float32 `(T, V, 3)` positions a full read makes.
    """

    format: str
    frames: int
    vertices: int
    faces: int
    corners: int
    fps: float | None
    has_uvs: bool

    @property
    def position_bytes(self) -> int:
        return self.frames * self.vertices * 12


class FrameSource:
    """An animation read a frame range at a time; use as a context manager (or `close()`).

    frames: T; vertices: V; faces: the polygon faces; fps; uvs/uv_indices as in Animation;
    `read(start, stop)` -> `(stop - start, V, 3)` float32 positions of those frames.
    """

    format: str = ""
    frames: int
    vertices: int
    faces: Faces
    fps: float
    uvs: np.ndarray | None = None
    uv_indices: np.ndarray | None = None
    name: str = ""
    source: str = ""  # names the input in errors

    def _read(self, start: int, stop: int) -> np.ndarray:
        raise NotImplementedError

    def read(self, start: int, stop: int) -> np.ndarray:
        """Positions of frames `start..stop-1`, `(stop - start, V, 3)` float32."""
        if not (0 <= start <= stop <= self.frames):
            raise InputError(f"{self.source or 'animation'}: frames {start}:{stop} are outside "
                             f"0:{self.frames}")
        if start == stop:
            return np.zeros((0, self.vertices, 3), np.float32)
        out = self._read(start, stop)
        bad = ~np.isfinite(out)
        if bad.any():
            t, v, _ = np.argwhere(bad)[0]
            raise InputError(f"{self.source}: non-finite coordinate at frame {start + int(t)}, "
                             f"vertex {int(v)}")
        return out

    def animation(self) -> Animation:
        """Every frame as one Animation (what `read_animation` returns)."""
        anim = Animation(self.read(0, self.frames), self.faces, self.fps, self.uvs,
                         self.uv_indices, self.name)
        anim.validate(self.source)
        return anim

    def probe(self) -> Probe:
        return Probe(self.format, self.frames, self.vertices, self.faces.count,
                     int(len(self.faces.indices)), self.fps, self.uvs is not None)

    def close(self) -> None:
        """Release files and maps (idempotent)."""

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _check_size(self, limits: Limits) -> None:
        if self.frames > limits.max_frames:
            raise InputError(f"{self.source}: {self.frames} frames, more than {limits.max_frames} "
                             "(limit max_frames)")
        if self.vertices > limits.max_vertices:
            raise InputError(f"{self.source}: {self.vertices} vertices, more than "
                             f"{limits.max_vertices} (limit max_vertices)")


# ----------------------------------------------------------------------------- OBJ sequences


class ObjSource(FrameSource):
    """One OBJ file (or zip member) per frame; the first frame gives faces and UVs."""

    def __init__(self, names: Sequence[str], openers: Sequence[Callable[[], Any]], *,
                 fps: float | None, name: str, limits: Limits, fmt: str,
                 closer: Callable[[], None] | None = None) -> None:
        from codec.io.obj import parse_obj_stream
        from codec.io.obj_sequence import DEFAULT_FPS

        self.format, self.name, self._limits = fmt, name, limits
        self.source = name or (names[0] if names else "OBJ sequence")
        self._names, self._openers, self._closer = list(names), list(openers), closer
        self.frames = len(self._names)
        if self.frames < 1:
            raise InputError(f"{name or 'OBJ sequence'}: no .obj frames found")
        if self.frames > limits.max_frames:
            raise InputError(f"{name}: {self.frames} frames exceeds the limit of "
                             f"{limits.max_frames} (limit max_frames)")
        label = f"{self._names[0]} (frame 0)" if self.frames > 1 else self._names[0]
        first = parse_obj_stream(self._openers[0], label, limits=limits)
        self._first = first
        self._first_pos = np.asarray(first.positions, dtype=np.float32)
        self.vertices = len(first.positions)
        if self.vertices < 1:
            raise InputError(f"{self._names[0]}: empty mesh (no vertices)")
        if self.frames * self.vertices * 12 > limits.max_position_bytes:
            raise InputError(f"{name}: {self.frames} frames x {self.vertices} vertices "
                             f"exceeds the limit of {limits.max_position_bytes} bytes")
        self.faces = first.faces
        self.uvs = None if first.uvs is None else first.uvs.astype(np.float32)
        self.uv_indices = first.uv_indices
        self.fps = float(fps) if fps is not None else DEFAULT_FPS

    def _frame(self, t: int) -> np.ndarray:
        from codec.io.obj import parse_obj_stream
        from codec.io.obj_sequence import _first_face_difference

        if t == 0:
            return self._first_pos
        first, frame_name = self._first, self._names[t]
        mesh = parse_obj_stream(self._openers[t], f"{frame_name} (frame {t})", want_uvs=False,
                                same_faces_as=first.face_block, limits=self._limits)
        if len(mesh.positions) != self.vertices:
            raise InputError(f"{frame_name}: frame {t} has {len(mesh.positions)} vertices, "
                             f"{self.vertices} in the first frame ({self._names[0]})")
        if mesh.face_block != first.face_block and mesh.faces != first.faces:
            raise InputError(
                f"{frame_name}: frame {t} has different faces from the first frame "
                f"({self._names[0]}): {_first_face_difference(first.faces, mesh.faces)}")
        return np.asarray(mesh.positions, dtype=np.float32)

    def _read(self, start: int, stop: int) -> np.ndarray:
        out = np.empty((stop - start, self.vertices, 3), dtype=np.float32)
        for t in range(start, stop):
            out[t - start] = self._frame(t)
        return out

    def close(self) -> None:
        if self._closer is not None:
            self._closer()
            self._closer = None


def _obj_paths(paths: Sequence[Path]) -> list[Path]:
    from codec.io.obj_sequence import natural_key

    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"{dup}: two frames have the same file name")
    return sorted(paths, key=lambda p: natural_key(p.name))


def open_obj_files(paths: Sequence[str | Path], *, fps: float | None = None,
                   limits: Limits = DEFAULT_LIMITS, name: str | None = None,
                   fmt: str = "obj") -> ObjSource:
    """OBJ files, one frame each, natural order by file name."""
    from codec.io.obj_sequence import file_chunks

    ps = _obj_paths([Path(p) for p in paths])
    label = name if name is not None else (ps[0].parent.name if ps else "")
    return ObjSource([str(p) for p in ps], [file_chunks(p, limits) for p in ps], fps=fps,
                     name=label, limits=limits, fmt=fmt)


def open_obj_folder(folder: str | Path, *, fps: float | None = None,
                    limits: Limits = DEFAULT_LIMITS) -> ObjSource:
    """Every `*.obj` file directly inside `folder`, natural order."""
    d = Path(folder)
    try:
        ps = [p for p in d.iterdir() if p.suffix.lower() == ".obj" and p.is_file()]
    except OSError as e:
        raise InputError(f"{d}: cannot list folder ({e.strerror or e})") from None
    if not ps:
        raise InputError(f"{d}: no .obj files in this folder")
    return open_obj_files(ps, fps=fps, limits=limits, name=d.resolve().name, fmt="obj-folder")


def open_obj_zip(path: str | Path, *, fps: float | None = None,
                 limits: Limits = DEFAULT_LIMITS) -> ObjSource:
    """Every `.obj` member of a zip, natural order; members stream with `stream_entry` (one
    inflated-byte budget for the whole source)."""
    from codec.io.obj_sequence import natural_key
    from codec.io.zip_archive import Inflation, open_zip, stream_entry

    p = Path(path)
    with open_zip(p, limits) as zf:
        infos = [i for i in zf.infolist() if not i.is_dir()
                 and i.filename.lower().endswith(".obj") and not i.filename.startswith("__MACOSX/")]
    if not infos:
        raise InputError(f"{p}: no .obj entries in this archive")
    infos.sort(key=lambda i: natural_key(i.filename))
    inflation = Inflation(p, limits)

    def opener(info: zipfile.ZipInfo) -> Callable[[], Iterator[bytes]]:
        return lambda: stream_entry(p, info, inflation, limits)

    return ObjSource([f"{p}:{i.filename}" for i in infos], [opener(i) for i in infos], fps=fps,
                     name=p.stem, limits=limits, fmt="obj-zip")


# ------------------------------------------------------------------------------------- npz


class _Reader(io.RawIOBase):
    """A forward-only file object over a piece iterator (for numpy's header reader)."""

    def __init__(self, pieces: Iterator[bytes]) -> None:
        self._pieces, self._buf, self.pos = pieces, b"", 0

    def readable(self) -> bool:
        return True

    def read(self, n: int | None = -1) -> bytes:  # type: ignore[override]
        if n is None or n < 0:
            rest = self._buf + b"".join(self._pieces)
            self._buf = b""
            self.pos += len(rest)
            return rest
        parts, have = [self._buf], len(self._buf)
        while have < n:
            piece = next(self._pieces, None)
            if piece is None:
                break
            parts.append(piece)
            have += len(piece)
        data = b"".join(parts)
        out, self._buf = data[:n], data[n:]
        self.pos += len(out)
        return out


def _npy_header(fp: Any, where: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
    except InputError:
        raise
    except Exception as e:
        raise InputError(f"{where}: not a .npy array ({type(e).__name__}: {e})") from None
    if dtype.hasobject:
        raise InputError(f"{where}: object arrays are not allowed")
    return tuple(int(x) for x in shape), bool(fortran), dtype


def _small_array(data: bytes, where: str) -> np.ndarray:
    """A whole .npy member, its header checked against the bytes really there first."""
    fp = io.BytesIO(data)
    shape, _fortran, dtype = _npy_header(fp, where)
    nbytes = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    if nbytes > len(data) - fp.tell():
        raise InputError(f"{where}: header claims {nbytes} bytes but the entry holds "
                         f"{len(data) - fp.tell()}")
    fp.seek(0)
    try:
        return np.lib.format.read_array(fp, allow_pickle=False)
    except Exception as e:  # numpy raises ValueError/OSError/EOFError on corrupt members
        raise InputError(f"{where}: unreadable ({type(e).__name__}: {e})") from None


class NpzSource(FrameSource):
    """`.npz` positions: memory-mapped when the member is stored, else streamed forward."""

    def __init__(self, path: str | Path, *, fps: float | None = None,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        from codec.io.npz import animation_parts
        from codec.io.zip_archive import Inflation, open_zip, read_entry_bytes

        p = self._path = Path(path)
        self.format, self.name, self._limits = "npz", p.stem, limits
        self.source = str(p)
        src = str(p)
        with open_zip(p, limits) as zf:
            members = {i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")}
        if "positions" not in members:
            raise InputError(f"{src}: no 'positions' array (keys: {sorted(members)})")
        self._inflation = Inflation(p, limits)
        self._info = info = members["positions"]
        where = self._where = f"{src}: array {info.filename!r}"
        reader = _Reader(self._stream())
        shape, fortran, dtype = _npy_header(reader, where)
        if len(shape) != 3 or shape[2] != 3 or dtype.kind != "f":
            raise InputError(f"{src}: positions must be float (T, V, 3), got {dtype} {shape}")
        if fortran:
            raise InputError(f"{where}: Fortran-ordered positions are not supported")
        self._dtype, self._header = dtype, reader.pos
        self.frames, self.vertices = shape[0], shape[1]
        nbytes = self.frames * self.vertices * 3 * dtype.itemsize
        if self._header + nbytes != info.file_size:
            raise InputError(f"{where}: header claims {nbytes} bytes but the entry holds "
                             f"{info.file_size - self._header}")
        self._check_size(limits)
        small: dict[str, np.ndarray] = {}
        for k in ("faces", "face_indices", "face_sizes", "fps", "uvs", "uv_indices"):
            if k in members:
                info = members[k]
                where = f"{src}: array {info.filename!r}"
                data = read_entry_bytes(p, info, self._inflation, limits)
                small[k] = _small_array(data, where)
        faces, stored_fps, uvs, uv_idx = animation_parts(small, src, self.vertices)
        self.faces, self.uvs, self.uv_indices = faces, uvs, uv_idx
        self.fps = float(fps) if fps is not None else stored_fps
        self._map: np.ndarray | None = None
        self._cursor: tuple[_Reader, int] | None = None
        if info.compress_type == zipfile.ZIP_STORED and nbytes:
            self._map = self._memory_map(nbytes)

    @property
    def memory_mapped(self) -> bool:
        """True when `read` slices a memory map (the positions member is stored)."""
        return self._map is not None

    def _stream(self) -> Iterator[bytes]:
        from codec.io.zip_archive import stream_entry

        return stream_entry(self._path, self._info, None, self._limits)

    def _memory_map(self, nbytes: int) -> np.ndarray:
        with open(self._path, "rb") as f:
            f.seek(self._info.header_offset)
            local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise InputError(f"{self._where}: bad local header")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        at = self._info.header_offset + 30 + name_len + extra_len + self._header
        if at + nbytes > self._path.stat().st_size:
            raise InputError(f"{self._where}: truncated (the archive ends inside the array)")
        return np.memmap(self._path, dtype=self._dtype, mode="r", offset=at,
                         shape=(self.frames, self.vertices, 3))

    def _read(self, start: int, stop: int) -> np.ndarray:
        if self._map is not None:
            return np.array(self._map[start:stop], dtype=np.float32)
        row = self.vertices * 3 * self._dtype.itemsize
        if self._cursor is None or self._cursor[1] > start:  # (re)start the forward stream
            reader = _Reader(self._stream())
            reader.read(self._header)
            self._cursor = (reader, 0)
        reader, at = self._cursor
        while at < start:  # skip forward in bounded steps
            step = min(start - at, max(1, (16 << 20) // row))
            if len(reader.read(step * row)) != step * row:
                raise InputError(f"{self._where}: truncated at frame {at}")
            at += step
        data = reader.read((stop - start) * row)
        if len(data) != (stop - start) * row:
            raise InputError(f"{self._where}: truncated at frame {start}")
        self._cursor = (reader, stop)
        arr = np.frombuffer(data, dtype=self._dtype).reshape(stop - start, self.vertices, 3)
        return arr.astype(np.float32)

    def close(self) -> None:
        m, self._map = self._map, None
        if m is not None and hasattr(m, "_mmap") and m._mmap is not None:
            del m
        self._cursor = None


# ------------------------------------------------------------------------------------ glTF


class GltfSource(FrameSource):
    """A glTF/GLB scene baked a frame range at a time (see `codec.io.gltf.GltfScene`)."""

    def __init__(self, path: str | Path, *, fps: float | None = None,
                 limits: Limits = DEFAULT_LIMITS, animation: int = 0) -> None:
        from codec.io.gltf import GltfScene, restore_meshwave

        p = Path(path)
        self.format, self.name = ("glb" if p.suffix.lower() == ".glb" else "gltf"), p.stem
        self.source = str(p)
        try:
            self._scene = scene = GltfScene(p, fps, limits, animation)
            self.frames = scene.frames
            first = scene.animation(scene.bake(0, 1), p.stem)
            self._vmap: np.ndarray | None = None
            if len(scene.prims) == 1:
                first, self._vmap = restore_meshwave(scene.doc, scene.prims[0], first, fps)
        except (TypeError, AttributeError, KeyError, IndexError, ValueError) as e:
            raise InputError(f"{p}: malformed glTF ({type(e).__name__}: {str(e)[:200]})") \
                from None
        first.validate(scene.source)
        self.vertices, self.faces, self.fps = first.vertices, first.faces, first.fps
        self.uvs, self.uv_indices = first.uvs, first.uv_indices
        self._check_size(limits)

    def _read(self, start: int, stop: int) -> np.ndarray:
        baked = self._scene.bake(start, stop)
        if self._vmap is None:
            return baked
        out = np.empty((stop - start, self.vertices, 3), dtype=np.float32)
        out[:, self._vmap] = baked
        return out


# ------------------------------------------------------------------------------ point caches


class CacheSource(FrameSource):
    """PC2 / MDD records read by seeking (faces and UVs from a separate mesh)."""

    def __init__(self, path: str | Path, mesh: str | Path, *, fmt: str, fps: float | None,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        from codec.io.obj_sequence import DEFAULT_FPS

        p = self._path = Path(path)
        self.format, self.name, self.source = fmt, p.stem, str(p)
        if fmt == "pc2":
            from codec.io.pc2 import HEADER, pc2_layout

            frames, points = pc2_layout(p, limits)
            self._data_at, self._dtype, rate = HEADER.size, np.dtype("<f4"), None
        else:
            from codec.io.mdd import fps_from_times, mdd_layout, mdd_times

            frames, points, self._data_at = mdd_layout(p, limits)
            self._dtype = np.dtype(">f4")
            rate = fps_from_times(mdd_times(p, frames))
        self.frames, self.vertices = int(frames), int(points)
        self._check_size(limits)
        from codec.io.registry import mesh_format

        with open_frames(mesh_format(mesh)[0], limits=limits) as connectivity:
            if connectivity.vertices != self.vertices:
                raise InputError(f"{p}: cache has {self.vertices} points but the mesh "
                                 f"{connectivity.name or ''} has {connectivity.vertices} "
                                 "vertices")
            self.faces = connectivity.faces
            self.uvs, self.uv_indices = connectivity.uvs, connectivity.uv_indices
        self.fps = float(fps) if fps is not None else (rate if rate else DEFAULT_FPS)

    def _read(self, start: int, stop: int) -> np.ndarray:
        row = self.vertices * 3
        at = self._data_at + start * row * 4
        try:
            with open(self._path, "rb") as f:
                f.seek(at)
                a = np.fromfile(f, dtype=self._dtype, count=(stop - start) * row)
        except OSError as e:
            raise InputError(f"{self._path}: cannot read ({e.strerror or e})") from None
        if len(a) != (stop - start) * row:
            raise InputError(f"{self._path}: truncated at byte offset {at + 4 * len(a)}")
        out = a.astype(np.float32).reshape(stop - start, self.vertices, 3)
        bad = ~np.isfinite(out)
        if bad.any():
            t, v, c = (int(x) for x in np.argwhere(bad)[0])
            off = at + 4 * ((t * self.vertices + v) * 3 + c)
            raise InputError(f"{self._path}: non-finite coordinate at frame {start + t}, "
                             f"vertex {v} (byte offset {off})")
        return out


# ------------------------------------------------------------------------------ entry points


def open_frames(
    path: str | Path,
    *,
    fps: float | None = None,
    mesh: str | Path | None = None,
    limits: Limits | None = None,
) -> FrameSource:
    """A `FrameSource` over any input `read_animation` takes (same arguments and errors):
    `.frames`, `.vertices`, `.faces`, `.fps`, `.read(start, stop)` -> `(stop - start, V, 3)`
    float32 reading only those frames; close it (or use `with`)."""
    from codec.io.registry import check_request

    p, fmt, lim = check_request(path, fps=fps, mesh=mesh, limits=limits)
    if mesh is not None:  # a point cache (check_request: only those take a mesh)
        return CacheSource(p, mesh, fmt=fmt, fps=fps, limits=lim)
    if fmt == "obj-folder":
        return open_obj_folder(p, fps=fps, limits=lim)
    if fmt == "obj-zip":
        return open_obj_zip(p, fps=fps, limits=lim)
    if fmt == "obj":
        return open_obj_files([p], fps=fps, limits=lim)
    if fmt == "npz":
        return NpzSource(p, fps=fps, limits=lim)
    if fmt in ("gltf", "glb"):
        return GltfSource(p, fps=fps, limits=lim)
    raise InputError(f"reading {fmt} is not supported")


def probe(
    path: str | Path,
    *,
    fps: float | None = None,
    mesh: str | Path | None = None,
    limits: Limits | None = None,
) -> Probe:
    """Real frame, vertex, face and corner counts of an input, without reading every frame:
    the structure and at most the first frame (streamed, with the same limits and errors as
    `read_animation`)."""
    with open_frames(path, fps=fps, mesh=mesh, limits=limits) as src:
        return src.probe()


# ------------------------------------------------------------------------ incremental writers


class FrameWriter:
    """Writes an animation a frame range at a time: `write((n, V, 3))` then `close()` (or use
    it as a context manager; the file is complete only after close)."""

    def __init__(self, path: Path, faces: Faces, vertices: int, fps: float,
                 uvs: np.ndarray | None, uv_indices: np.ndarray | None,
                 total: int | None) -> None:
        self.path, self.faces, self.vertices, self.fps = path, faces, vertices, fps
        self.uvs, self.uv_indices, self.total = uvs, uv_indices, total
        self.written = 0

    def write(self, positions: np.ndarray) -> None:
        pos = np.asarray(positions)
        if pos.ndim != 3 or pos.shape[1:] != (self.vertices, 3):
            raise InputError(f"{self.path}: frames must be (n, {self.vertices}, 3), got "
                             f"{pos.shape}")
        if self.total is not None and self.written + len(pos) > self.total:
            raise InputError(f"{self.path}: more than the {self.total} frames announced")
        self._write(pos)
        self.written += len(pos)

    def _write(self, pos: np.ndarray) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Finish the file (idempotent)."""

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        if et is None:
            self.close()
            return
        try:  # the files are closed, but the error that stopped the writing is the one raised
            self.close()
        except InputError:
            pass


class _ObjWriter(FrameWriter):
    def __init__(self, *args: Any, zipped: bool) -> None:
        from codec.io.obj_sequence import frame_tail

        super().__init__(*args)
        self._tail = frame_tail(self.faces, self.uvs, self.uv_indices)
        self._zip: zipfile.ZipFile | None = None
        width = max(4, len(str(self.total or 0)))
        self._name = lambda k: f"frame_{k + 1:0{width}d}.obj"
        if zipped:
            self._zip = zipfile.ZipFile(self.path, "w", compression=zipfile.ZIP_DEFLATED,
                                        compresslevel=6)
        else:
            self.path.mkdir(parents=True, exist_ok=True)
            others = sorted(q.name for q in self.path.glob("*.obj"))
            if others:
                raise InputError(f"{self.path}: folder already holds .obj files ({others[0]}, "
                                 "...)")

    def _write(self, pos: np.ndarray) -> None:
        from codec.io.obj import format_vertices

        for k in range(len(pos)):
            text = format_vertices(pos[k]) + self._tail
            name = self._name(self.written + k)
            if self._zip is not None:
                self._zip.writestr(name, text)
            else:
                (self.path / name).write_bytes(text)

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None


class _Pc2Writer(FrameWriter):
    def __init__(self, *args: Any) -> None:
        from codec.io.pc2 import HEADER, MAGIC

        super().__init__(*args)
        self._f: Any = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._f.write(HEADER.pack(MAGIC, 1, self.vertices, 0.0, 1.0, 0))  # samples set in close

    def _write(self, pos: np.ndarray) -> None:
        self._f.write(np.ascontiguousarray(pos, dtype="<f4").tobytes())

    def close(self) -> None:
        if self._f is not None:
            self._f.seek(28)
            self._f.write(struct.pack("<i", self.written))
            self._f.close()
            self._f = None


class _MddWriter(FrameWriter):
    def __init__(self, *args: Any) -> None:
        from codec.io.mdd import HEADER

        super().__init__(*args)
        if self.total is None:
            raise InputError(f"{self.path}: an MDD is written frame range by frame range only "
                             "when the frame count (total) is known")
        self._f: Any = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._f.write(HEADER.pack(self.total, self.vertices))
        self._f.write((np.arange(self.total) / self.fps).astype(">f4").tobytes())

    def _write(self, pos: np.ndarray) -> None:
        self._f.write(np.ascontiguousarray(pos, dtype=">f4").tobytes())

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            if self.written != self.total:
                raise InputError(f"{self.path}: {self.written} frames written, "
                                 f"{self.total} announced")


class NpzWriter(FrameWriter):
    """`positions.npy` streamed into a deflated zip member, then the small arrays (the layout
    of `write_npz`)."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        if self.total is None:
            raise InputError(f"{self.path}: an .npz is written frame range by frame range only "
                             "when the frame count (total) is known")
        self._zip: zipfile.ZipFile | None = zipfile.ZipFile(  # level 1: float data deflates
            self.path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1)  # ~1 % less at 6
        self._member: Any = self._zip.open("positions.npy", "w", force_zip64=True)
        np.lib.format.write_array_header_1_0(self._member, {
            "descr": "<f4", "fortran_order": False, "shape": (self.total, self.vertices, 3)})

    def _write(self, pos: np.ndarray) -> None:
        self._member.write(np.ascontiguousarray(pos, dtype="<f4").tobytes())

    def close(self) -> None:
        if self._zip is None:
            return
        self._member.close()
        small: dict[str, np.ndarray] = {"fps": np.array(self.fps, dtype=np.float64)}
        if self.faces.is_triangles:
            small["faces"] = self.faces.indices.reshape(-1, 3).astype(np.int64)
        else:
            small["face_indices"] = self.faces.indices.astype(np.int64)
            small["face_sizes"] = self.faces.sizes.astype(np.int64)
        if self.uvs is not None and self.uv_indices is not None:
            small["uvs"] = np.asarray(self.uvs, dtype=np.float32)
            small["uv_indices"] = np.asarray(self.uv_indices, dtype=np.int64)
        for key, arr in small.items():
            with self._zip.open(f"{key}.npy", "w") as fp:
                np.lib.format.write_array(fp, arr, allow_pickle=False)
        self._zip.close()
        self._zip = None
        if self.written != self.total:
            raise InputError(f"{self.path}: {self.written} frames written, {self.total} "
                             "announced")


def open_writer(path: str | Path, faces: Faces, vertices: int, fps: float, *,
                uvs: np.ndarray | None = None, uv_indices: np.ndarray | None = None,
                total: int | None = None) -> FrameWriter:
    """An incremental writer by extension: OBJ folder (no extension or `/`), `.zip`, `.pc2`,
    and with `total` (the frame count, which their headers need first) `.npz` and `.mdd`.
    `total` also sizes the frame-number padding of OBJ names, as `write_animation` does.
    glTF needs every frame at once: use `write_animation`."""
    from codec.io.registry import output_format

    fmt = output_format(path)
    args = (Path(path), faces, vertices, float(fps), uvs, uv_indices, total)
    if fmt == "obj-folder":
        return _ObjWriter(*args, zipped=False)
    if fmt == "obj-zip":
        return _ObjWriter(*args, zipped=True)
    if fmt == "pc2":
        return _Pc2Writer(*args)
    if fmt == "mdd":
        return _MddWriter(*args)
    if fmt == "npz":
        return NpzWriter(*args)
    raise InputError(f"{path}: {fmt} cannot be written frame range by frame range (use a "
                     "folder, .zip, .npz, .pc2 or .mdd, or write_animation)")
