"""A job's memory: the input's real counts (streamed, bounded memory), the estimate of the
encoder's peak from them, and the per-worker budget.

`probe` reads the upload the way a bomb cannot exploit: archives are inflated piece by piece
and only counted (OBJ `v`/`f` lines, `.npy` headers checked against the bytes that really
follow), never held, and declared sizes are never trusted. It stops as soon as what it has
seen already needs more than the budget, so a 3 GiB zip bomb is refused after reading the
first ~100 MiB. `estimate_bytes` is the model fitted on measured encoder peaks (resident
set of a worker, encode + verifying decode): about 170-280 bytes per vertex-frame of one
segment (the worker encodes segment by segment) plus the worker's own base, with margin.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any

import numpy as np

from codec.errors import MeshwaveError

BYTES_PER_VERTEX_FRAME = 400
"""Encoder peak per vertex-frame (measured 170-280 B at kg 0.1 % and bpvf 4 on 0.1-3.6 M
vertex-frames; the rest is margin)."""
BYTES_PER_STREAM_VERTEX_FRAME = 4
"""Per vertex-frame of the whole animation: the stream, held about three times while it is
verified (its bytes, the chunk table's payloads, one segment's v1.0 sub-stream), at up to
~10 bpvf."""
BYTES_PER_ELEMENT = 1024
"""Per vertex and per face, once: connectivity, stencils, prediction layers, parsing."""
JOB_OVERHEAD = 64 << 20
"""Fixed part above the worker's base: measured 20-100 MiB on the six real sequences
(0.04-0.5 M vertex-frames, where the per-element terms are small)."""
TEXT_FACTOR = 2
"""Times the largest single text file (an OBJ frame), which a reader may hold while parsing."""
CHUNK = 1 << 20
DEFAULT_FPS = 30.0


class OverBudget(MeshwaveError):
    """The input needs more memory than one worker may use (the message says how much)."""


@dataclass
class Counts:
    """What the input really holds (the largest frame's vertices; faces of the mesh)."""

    frames: int = 0
    vertices: int = 0
    faces: int = 0
    largest_text: int = 0
    """Bytes of the largest OBJ text (one frame), read whole by a reader."""
    raw_bytes: int = 0
    """Other input bytes a reader holds at once (a GLB, a glTF's buffers)."""
    partial: bool = False
    """The probe stopped early (over budget): the counts are lower bounds."""


def segment_bound(frames: int, segment_frames: int | None = None, levels: int = 4) -> int:
    """The most frames one segment of a `frames`-frame stream holds (docs/format.md 10.3: S,
    the last one up to 2S - 1), S = `segment_frames` or the encoder's default for `levels`."""
    from codec.segments import DEFAULT_SEGMENT_FRAMES

    if segment_frames is None:
        unit = 1 << max(0, min(levels, 24))
        segment_frames = -(-DEFAULT_SEGMENT_FRAMES // unit) * unit
    return min(frames, 2 * max(segment_frames, 1) - 1)


def estimate_bytes(c: Counts, base: int, segment_frames: int | None = None, levels: int = 4) -> int:
    """Estimated peak resident bytes of a worker encoding `c`, `base` = its size before.

    The encoder works one segment at a time (codec.segments.encode_to over a FrameSource),
    so the per-vertex-frame term counts the frames of the largest segment
    (`segment_bound`), not T; the stream itself (held a few times while it is verified)
    grows with T."""
    seg = segment_bound(c.frames, segment_frames, levels)
    return int(
        base
        + JOB_OVERHEAD
        + BYTES_PER_VERTEX_FRAME * seg * c.vertices
        + BYTES_PER_STREAM_VERTEX_FRAME * c.frames * c.vertices
        + BYTES_PER_ELEMENT * (c.vertices + c.faces)
        + TEXT_FACTOR * c.largest_text
        + c.raw_bytes
    )


def machine_memory() -> int:
    """Bytes of memory this process may use: physical memory, or a lower cgroup limit."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return int(total)


def default_worker_budget(workers: int, total: int | None = None) -> int:
    """Per-worker memory: 80 % of the machine's, less 512 MiB for the server, shared by the
    workers; at least 512 MiB."""
    total = machine_memory() if total is None else total
    return max(512 << 20, int((0.8 * total - (512 << 20)) / max(workers, 1)))


def resident_bytes(pid: int | str = "self") -> int:
    """Resident set size of process `pid` in bytes (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, IndexError, ValueError):
        return 0


def _mib(n: int) -> str:
    return f"{n / 2**20:,.0f} MiB"


# -- probing ---------------------------------------------------------------------------------


class _Probe:
    def __init__(
        self,
        budget: int,
        base: int,
        max_unpacked: int,
        segment_frames: int | None = None,
        levels: int = 4,
    ) -> None:
        self.budget, self.base, self.max_unpacked = budget, base, max_unpacked
        self.segment_frames, self.levels = segment_frames, levels
        self.counts = Counts()
        self.inflation: Any = None
        """codec.io.zip_archive.Inflation of the archive being read (real bytes, capped)."""

    def check(self, where: str) -> None:
        est = estimate_bytes(self.counts, self.base, self.segment_frames, self.levels)
        if est > self.budget:
            self.counts.partial = True
            c = self.counts
            what = f"{c.frames} frame(s) x {'at least ' if c.partial else ''}{c.vertices} vertices"
            raise OverBudget(
                f"{where}: too large to encode here: {what} need about {_mib(est)} or more, "
                f"over this server's memory budget of {_mib(self.budget)} per job "
                "(MESHWAVE_WORKER_MEMORY_BYTES)"
            )

    # OBJ text: count `v` and `f` lines as the bytes stream by
    def obj(self, chunks: Iterable[bytes], where: str) -> None:
        c = self.counts
        verts = faces = size = 0
        prev = b"\n"
        for chunk in chunks:
            size += len(chunk)
            text = prev + chunk
            verts += text.count(b"\nv ")
            faces += text.count(b"\nf ")
            if b"\t" in text or b"\r" in text:  # rare: tabs after the tag, CR-only lines
                verts += text.count(b"\nv\t") + text.count(b"\rv ") + text.count(b"\rv\t")
                faces += text.count(b"\nf\t") + text.count(b"\rf ") + text.count(b"\rf\t")
            prev = chunk[-2:] if len(chunk) >= 2 else (prev + chunk)[-2:]
            # lines split across chunks are counted once: only the 2-byte overlap is reread,
            # and a 3-byte pattern needs its line break inside that overlap
            if verts > c.vertices or size > c.largest_text:
                c.vertices, c.largest_text = max(c.vertices, verts), max(c.largest_text, size)
                self.check(where)
        c.faces = max(c.faces, faces)
        self.check(where)


def _file_chunks(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as fh:
        while chunk := fh.read(CHUNK):
            yield chunk


def _member_chunks(p: _Probe, path: Path, info: zipfile.ZipInfo) -> Iterator[bytes]:
    """The inflated bytes of one member, piece by piece (codec.io's bounded zip reader: every
    decompressor call bounded in output, bzip2 included; stops past the member's declared
    size, the archive's real inflated-byte budget or the compression-ratio limit)."""
    from codec.io import Limits
    from codec.io.zip_archive import Inflation, stream_entry

    if p.inflation is None:
        p.inflation = Inflation(path, Limits(max_uncompressed_bytes=p.max_unpacked))
    return stream_entry(path, info, p.inflation, p.inflation.limits)


def _open_zip(path: Path, name: str, max_unpacked: int) -> zipfile.ZipFile:
    """The archive after codec.io's checks of its directory (entry count, paths, declared
    total size; the real sizes are counted while streaming)."""
    from codec.io import Limits
    from codec.io.zip_archive import open_zip

    try:
        return open_zip(path, Limits(max_uncompressed_bytes=max_unpacked))
    except MeshwaveError as exc:
        raise type(exc)(str(exc).replace(str(path), name)) from None


def _npy_shape(fh: IO[bytes], where: str) -> tuple[tuple[int, ...], int]:
    """(shape, item size) from a `.npy` header (the data is checked by counting)."""
    from numpy.lib import format as npy

    try:
        version = npy.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = npy.read_array_header_1_0(fh)
        else:
            shape, _, dtype = npy.read_array_header_2_0(fh)
    except (ValueError, OSError, EOFError, zlib.error, zipfile.BadZipFile) as exc:
        raise OverBudget(f"{where}: not a readable .npy array ({exc})") from None
    return tuple(int(x) for x in shape), int(np.dtype(dtype).itemsize)


def _probe_npz(p: _Probe, path: Path, name: str) -> None:
    with _open_zip(path, name, p.max_unpacked) as zf:
        infos = zf.infolist()
    for info in infos:
        key = PurePosixPath(info.filename).stem
        if key not in ("positions", "faces", "face_sizes"):
            continue
        where = f"{name}: {info.filename}"
        chunks = _member_chunks(p, path, info)
        head = b""
        for chunk in chunks:
            head += chunk
            if len(head) >= 1 << 16:
                break
        fh = io.BytesIO(head)
        shape, item = _npy_shape(fh, where)
        real = len(head) - fh.tell()
        vertices = shape[1] if key == "positions" and len(shape) == 3 else 0
        for chunk in chunks:
            real += len(chunk)
            if vertices > 0:
                p.counts.vertices = vertices
                p.counts.frames = max(p.counts.frames, real // (item * 3 * vertices))
                p.check(where)
        if vertices > 0:
            p.counts.vertices = vertices
            p.counts.frames = max(p.counts.frames, real // (item * 3 * vertices))
        elif key == "faces" and shape:
            p.counts.faces = min(shape[0], real // max(item * int(np.prod(shape[1:])), 1))
        elif key == "face_sizes" and shape:
            p.counts.faces = min(shape[0], real // max(item, 1))


def _probe_point_cache(p: _Probe, path: Path, name: str) -> None:
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(32)
    if path.suffix.lower() == ".pc2":
        if len(head) < 32:
            return  # the reader says what is wrong
        verts, _, _, frames = struct.unpack("<i2fi", head[16:32])
        per_frame, data = 12 * max(verts, 0), size - 32
    else:  # .mdd: big-endian frames, points, then one time per frame
        if len(head) < 8:
            return
        frames, verts = struct.unpack(">2i", head[:8])
        per_frame, data = 12 * max(verts, 0) + 4, size - 8
    if verts <= 0 or frames <= 0:
        return
    p.counts.vertices = max(p.counts.vertices, verts)
    p.counts.frames = max(p.counts.frames, min(frames, data // max(per_frame, 1)))
    p.check(name)


def _probe_gltf(p: _Probe, path: Path, name: str, fps: float | None) -> None:
    size = path.stat().st_size
    try:
        with open(path, "rb") as fh:
            if path.suffix.lower() == ".glb":
                head = fh.read(20)
                if len(head) < 20 or head[:4] != b"glTF":
                    return  # the reader says what is wrong
                json_len = int.from_bytes(head[12:16], "little")
                if json_len > min(size, 64 << 20):
                    return
                doc = json.loads(fh.read(json_len))
            else:
                if size > 64 << 20:
                    return
                doc = json.loads(fh.read())
    except (OSError, ValueError, UnicodeDecodeError):
        return  # the reader says what is wrong
    if not isinstance(doc, dict):
        return
    acc = doc.get("accessors") or []

    def count(i: object) -> int:
        if isinstance(i, int) and 0 <= i < len(acc) and isinstance(acc[i], dict):
            n = acc[i].get("count", 0)
            return n if isinstance(n, int) and n > 0 else 0
        return 0

    verts = faces = targets = 0
    for mesh in doc.get("meshes") or []:
        for prim in (mesh or {}).get("primitives") or [] if isinstance(mesh, dict) else []:
            if not isinstance(prim, dict):
                continue
            n = count((prim.get("attributes") or {}).get("POSITION"))
            verts += n
            faces += count(prim.get("indices")) // 3
            targets += n * len(prim.get("targets") or [])
    frames = 1
    rate = fps or DEFAULT_FPS
    for anim in doc.get("animations") or []:
        for s in (anim or {}).get("samplers") or [] if isinstance(anim, dict) else []:
            i = s.get("input") if isinstance(s, dict) else None
            if not (isinstance(i, int) and 0 <= i < len(acc) and isinstance(acc[i], dict)):
                continue
            lo, hi = acc[i].get("min") or [0], acc[i].get("max") or [0]
            try:
                span = float(hi[0]) - float(lo[0])
            except (TypeError, ValueError, IndexError):
                span = 0.0
            sampled = int(min(max(span, 0.0), 1e7) * rate) + 1
            frames = max(frames, count(i), sampled)
    p.counts.vertices = max(p.counts.vertices, verts)
    p.counts.faces = max(p.counts.faces, faces)
    p.counts.frames = max(p.counts.frames, frames)
    p.counts.raw_bytes += 2 * size + 12 * targets  # the file, its decoded accessors, targets
    p.check(name)


def _natural_obj(infos: Iterable[zipfile.ZipInfo]) -> list[zipfile.ZipInfo]:
    return [
        i
        for i in infos
        if not i.is_dir()
        and i.filename.lower().endswith(".obj")
        and not PurePosixPath(i.filename).name.startswith("._")
    ]


def probe(
    frames: list[Path],
    mesh: Path | None,
    *,
    budget: int,
    base: int,
    max_unpacked: int,
    fps: float | None = None,
    names: Callable[[Path], str] = lambda p: p.name,
    segment_frames: int | None = None,
    levels: int = 4,
) -> Counts:
    """The real counts of an upload (the files a job reads); raises `OverBudget` as soon as
    they need more than `budget` bytes with a worker of `base` bytes (encoding segments of
    `segment_frames` frames, None: the default, with `levels` temporal levels), or an archive
    inflates past `max_unpacked`. Problems that are not about size are left to the readers."""
    p = _Probe(budget, base, max_unpacked, segment_frames, levels)
    if len(frames) > 1 or frames[0].suffix.lower() == ".obj":
        p.counts.frames = len(frames)
        for f in frames:
            p.obj(_file_chunks(f), names(f))
        return p.counts
    path = frames[0]
    name = names(path)
    ext = path.suffix.lower()
    if ext == ".zip":
        with _open_zip(path, name, p.max_unpacked) as zf:
            members = _natural_obj(zf.infolist())
            p.counts.frames = len(members)
            for info in members:
                where = f"{name}: {info.filename}"
                p.obj(_member_chunks(p, path, info), where)
    elif ext == ".npz":
        _probe_npz(p, path, name)
    elif ext in (".pc2", ".mdd"):
        if mesh is not None:
            inner = probe([mesh], None, budget=budget, base=base, max_unpacked=max_unpacked,
                          names=names)  # fmt: skip
            p.counts.faces, p.counts.largest_text = inner.faces, inner.largest_text
            p.counts.raw_bytes = inner.raw_bytes
        _probe_point_cache(p, path, name)
    elif ext in (".glb", ".gltf"):
        _probe_gltf(p, path, name, fps)
    p.check(name)
    return p.counts
