"""The `.mwv` container: file header, chunk framing with CRC32, stream header, chunk table.

Layout (little-endian, see docs/format.md):

    file header   MAGIC (4) | major u8 | minor u8 | flags u16 (0)
    chunk         type u8 | level u8 | reserved u16 (0) | length u32 | payload | crc32 u32

The CRC32 (zlib polynomial) covers the chunk's 8 header bytes and its payload. Chunks come in
stream order: HEADER, CONNECTIVITY, LF (level 0), then DETAIL levels 1..N (coarse to fine).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import asdict, dataclass
from typing import Any

from codec.errors import FormatError
from codec.format import (
    HEADER_FLAG_BASIS,
    MAGIC,
    SCHEME_NAMES,
    VERSION_MAJOR,
    VERSION_MINOR,
    ChunkType,
    Scheme,
    SpatialMode,
)
from codec.lifting import effective_levels, subband_lengths

FILE_HEADER = struct.Struct("<4sBBH")
CHUNK_HEADER = struct.Struct("<BBHI")
CRC = struct.Struct("<I")
STREAM_HEADER = struct.Struct("<IIIIdBBBB")
"""frames, vertices, faces, corners, fps, scheme, levels, spatial mode, flags."""

MAX_FRAMES = 1 << 24
MAX_VERTICES = 1 << 26
MAX_CORNERS = 1 << 28
VERTEX_FRAMES_PER_BYTE = 1 << 14
"""Likewise for frames x vertices (+2^22): the decoded positions stay proportional to the input."""

VERTICES_PER_BYTE = 64
"""A stream may not claim more vertices than this per byte of its own size (+4096): bounds
what a decoder allocates by what it was given."""


@dataclass(frozen=True)
class StreamHeader:
    """What the HEADER chunk says."""

    frames: int
    vertices: int
    faces: int
    corners: int
    fps: float
    scheme_id: Scheme
    levels: int
    spatial: SpatialMode
    basis: bool = False
    version: str = f"{VERSION_MAJOR}.{VERSION_MINOR}"

    @property
    def scheme(self) -> str:
        return SCHEME_NAMES[self.scheme_id]

    def frames_after(self, detail_levels: int) -> int:
        """Frames decoded from the LF plus the `detail_levels` coarsest detail levels."""
        return -(-self.frames // (1 << (self.levels - detail_levels)))


@dataclass(frozen=True)
class Chunk:
    """One chunk of a stream: its type, level, byte range (framing included) and payload."""

    type: ChunkType
    level: int
    offset: int
    length: int
    payload: bytes


@dataclass(frozen=True)
class LevelInfo:
    """A streaming level: its byte range in the stream and the frames its prefix decodes to."""

    index: int
    offset: int
    length: int
    frames: int


@dataclass(frozen=True)
class StreamInfo:
    """Header and chunk table of a stream (or of a prefix ending on a chunk boundary)."""

    header: StreamHeader
    chunks: list[Chunk]
    levels: list[LevelInfo]
    size: int

    def to_dict(self) -> dict[str, Any]:
        h = self.header
        frames_of = {0: h.frames_after(0)}
        for k in range(1, h.levels + 1):
            frames_of[k] = h.frames_after(k)
        return {
            "version": h.version,
            "frames": h.frames,
            "vertices": h.vertices,
            "faces": h.faces,
            "corners": h.corners,
            "fps": h.fps,
            "scheme": h.scheme,
            "levels": h.levels,
            "spatial": h.spatial.name.lower(),
            "basis": h.basis,
            "bytes": self.size,
            "chunks": [
                {
                    "type": c.type.name,
                    "level": c.level,
                    "offset": c.offset,
                    "length": c.length,
                    "frames": frames_of[c.level] if c.type >= ChunkType.LF else 0,
                }
                for c in self.chunks
            ],
            "streaming_levels": [asdict(lv) for lv in self.levels],
        }


def write_file_header() -> bytes:
    """The 8-byte file header of the newest format version."""
    return FILE_HEADER.pack(MAGIC, VERSION_MAJOR, VERSION_MINOR, 0)


def read_file_header(data: bytes) -> tuple[int, int]:
    """Check magic and version; returns (major, minor)."""
    if len(data) < FILE_HEADER.size:
        raise FormatError("stream shorter than the file header", chunk="file header", offset=0)
    magic, major, minor, flags = FILE_HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise FormatError(f"bad magic {magic!r}, not a .mwv stream", chunk="file header", offset=0)
    if major != VERSION_MAJOR:
        raise FormatError(
            f"unsupported major version {major} (this decoder reads {VERSION_MAJOR})",
            chunk="file header",
            offset=4,
        )
    if minor > VERSION_MINOR:
        raise FormatError(
            f"stream minor version {minor} is newer than this decoder's {VERSION_MINOR}",
            chunk="file header",
            offset=5,
        )
    if flags != 0:
        raise FormatError(f"unknown file flags {flags:#x}", chunk="file header", offset=6)
    return major, minor


def write_chunk(kind: ChunkType, level: int, payload: bytes) -> bytes:
    """One framed chunk with its CRC32."""
    head = CHUNK_HEADER.pack(int(kind), level, 0, len(payload))
    crc = zlib.crc32(payload, zlib.crc32(head))
    return head + payload + CRC.pack(crc)


def write_header(h: StreamHeader) -> bytes:
    """The HEADER chunk payload."""
    return STREAM_HEADER.pack(
        h.frames,
        h.vertices,
        h.faces,
        h.corners,
        h.fps,
        int(h.scheme_id),
        h.levels,
        int(h.spatial),
        HEADER_FLAG_BASIS if h.basis else 0,
    )


def read_header(payload: bytes, offset: int) -> StreamHeader:
    """Parse and validate the HEADER chunk payload (`offset`: where the payload starts)."""
    where = "HEADER"
    if len(payload) != STREAM_HEADER.size:
        raise FormatError(
            f"header payload is {len(payload)} bytes, expected {STREAM_HEADER.size}",
            chunk=where,
            offset=offset,
        )
    frames, vertices, faces, corners, fps, scheme, levels, spatial, flags = (
        STREAM_HEADER.unpack(payload)
    )
    if not 1 <= frames <= MAX_FRAMES:
        raise FormatError(f"frame count {frames} out of range", chunk=where, offset=offset)
    if not 1 <= vertices <= MAX_VERTICES:
        raise FormatError(f"vertex count {vertices} out of range", chunk=where, offset=offset + 4)
    if faces * 3 > corners or corners > MAX_CORNERS:
        raise FormatError(
            f"face/corner counts {faces}/{corners} inconsistent", chunk=where, offset=offset + 8
        )
    if not (fps > 0 and fps < 1e6):
        raise FormatError(f"fps {fps} out of range", chunk=where, offset=offset + 16)
    try:
        scheme_id = Scheme(scheme)
    except ValueError:
        raise FormatError(f"unknown scheme id {scheme}", chunk=where, offset=offset + 24) from None
    if levels != effective_levels(frames, levels) or levels > 24:
        raise FormatError(
            f"{levels} levels impossible for {frames} frames", chunk=where, offset=offset + 25
        )
    try:
        spatial_mode = SpatialMode(spatial)
    except ValueError:
        raise FormatError(
            f"unknown spatial mode {spatial}", chunk=where, offset=offset + 26
        ) from None
    if flags & ~HEADER_FLAG_BASIS:
        raise FormatError(f"unknown header flags {flags:#x}", chunk=where, offset=offset + 27)
    return StreamHeader(
        frames,
        vertices,
        faces,
        corners,
        fps,
        scheme_id,
        levels,
        spatial_mode,
        basis=bool(flags & HEADER_FLAG_BASIS),
    )


def read_chunks(data: bytes) -> list[Chunk]:
    """Split a stream into CRC-checked chunks, in order; rejects partial chunks and garbage."""
    read_file_header(data)
    pos = FILE_HEADER.size
    chunks: list[Chunk] = []
    while pos < len(data):
        if pos + CHUNK_HEADER.size > len(data):
            raise FormatError("truncated chunk header", chunk=f"#{len(chunks)}", offset=pos)
        kind, level, reserved, length = CHUNK_HEADER.unpack_from(data, pos)
        name = f"#{len(chunks)}"
        try:
            ctype = ChunkType(kind)
            name = f"{ctype.name}" + (f" {level}" if ctype == ChunkType.DETAIL else "")
        except ValueError:
            raise FormatError(f"unknown chunk type {kind}", chunk=name, offset=pos) from None
        end = pos + CHUNK_HEADER.size + length
        if end + CRC.size > len(data):
            raise FormatError(
                f"chunk claims {length} payload bytes, only {len(data) - pos - 8} remain",
                chunk=name,
                offset=pos,
            )
        (crc,) = CRC.unpack_from(data, end)
        if zlib.crc32(data[pos:end]) != crc:
            raise FormatError("CRC mismatch", chunk=name, offset=pos)
        if reserved != 0:
            raise FormatError("reserved chunk bits set", chunk=name, offset=pos + 2)
        chunks.append(
            Chunk(ctype, level, pos, end + CRC.size - pos, bytes(data[pos + 8 : end]))
        )
        pos = end + CRC.size
    return chunks


def _expect_order(chunks: list[Chunk], header: StreamHeader | None) -> None:
    expected = [ChunkType.HEADER, ChunkType.CONNECTIVITY, ChunkType.LF]
    for i, c in enumerate(chunks):
        if i < 3:
            want, level = expected[i], 0
        else:
            want, level = ChunkType.DETAIL, i - 2
        if c.type != want or c.level != level:
            raise FormatError(
                f"expected {want.name} level {level}, found {c.type.name} level {c.level}",
                chunk=f"#{i}",
                offset=c.offset,
            )
        if header is not None and level > header.levels:
            raise FormatError(
                f"detail level {level} beyond the header's {header.levels} levels",
                chunk=f"DETAIL {level}",
                offset=c.offset,
            )


def read_stream_info(data: bytes) -> StreamInfo:
    """Header, chunk table and streaming levels of a stream or of a chunk-aligned prefix."""
    chunks = read_chunks(data)
    if not chunks:
        raise FormatError("stream has no chunks", chunk="HEADER", offset=FILE_HEADER.size)
    _expect_order(chunks[:1], None)
    header = read_header(chunks[0].payload, chunks[0].offset + CHUNK_HEADER.size)
    _expect_order(chunks, header)
    if header.vertices > VERTICES_PER_BYTE * len(data) + 4096:
        raise FormatError(
            f"{header.vertices} vertices cannot be coded in {len(data)} bytes",
            chunk="HEADER",
            offset=chunks[0].offset + CHUNK_HEADER.size + 4,
        )
    if header.frames * header.vertices > VERTEX_FRAMES_PER_BYTE * len(data) + (1 << 22):
        raise FormatError(
            f"{header.frames} x {header.vertices} vertex-frames cannot be coded in {len(data)} "
            "bytes",
            chunk="HEADER",
            offset=chunks[0].offset + CHUNK_HEADER.size,
        )
    levels: list[LevelInfo] = []
    if len(chunks) >= 3:
        end0 = chunks[2].offset + chunks[2].length
        levels.append(LevelInfo(0, 0, end0, header.frames_after(0)))
        for c in chunks[3:]:
            levels.append(LevelInfo(c.level, c.offset, c.length, header.frames_after(c.level)))
    return StreamInfo(header=header, chunks=chunks, levels=levels, size=len(data))


def subband_frame_counts(header: StreamHeader) -> tuple[int, list[int]]:
    """Lengths of the LF and detail subbands (coarsest first) the header implies."""
    return subband_lengths(header.frames, header.levels)
