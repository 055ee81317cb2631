"""The `.mwv` container: file header, chunk framing with CRC32, stream header, chunk table.

Layout (little-endian, see docs/format.md):

    file header   MAGIC (4) | major u8 | minor u8 | flags u16 (0)
    chunk         type u8 | level u8 | reserved u16 (0) | length u32 | payload | crc32 u32

The CRC32 (zlib polynomial) covers the chunk's 8 header bytes and its payload. Chunks come in
stream order. v1.0: HEADER, CONNECTIVITY, LF (level 0), then DETAIL levels 1..N (coarse to
fine). v1.1 (segments): HEADER (32 bytes, with the nominal segment length S), CONNECTIVITY,
then per segment s = 0, 1, ...: SEGMENT s, LF, DETAIL 1..N. `read_stream_info` reads both.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

from codec.errors import FormatError
from codec.format import (
    HEADER_FLAG_BASIS,
    MAGIC,
    SCHEME_NAMES,
    SEGMENT_FLAG_BASIS,
    VERSION_MAJOR,
    VERSION_MINOR,
    ChunkType,
    LayerKind,
    Scheme,
    SpatialMode,
)
from codec.lifting import effective_levels, subband_lengths

FILE_HEADER = struct.Struct("<4sBBH")
CHUNK_HEADER = struct.Struct("<BBHI")
CRC = struct.Struct("<I")
STREAM_HEADER = struct.Struct("<IIIIdBBBB")
"""frames, vertices, faces, corners, fps, scheme, levels, spatial mode, flags (v1.0, 28 bytes)."""

STREAM_HEADER_V11 = struct.Struct("<IIIIdBBBBI")
"""v1.1 (32 bytes): the v1.0 fields, then u32 S, the nominal segment length in frames."""

SEGMENT_PAYLOAD = struct.Struct("<IIIBBH")
"""SEGMENT chunk: index, first frame, frame count, flags, reserved u8, overlap u16 (16 bytes;
the overlap is format 1.2's, docs/format.md 10.9: reserved, 0, in 1.1)."""

SEGMENT_OVERLAP_AT = 14
"""Byte offset of the overlap field in the SEGMENT payload."""

LAYER_HEAD = struct.Struct("<BBHd")
"""v1.2 LAYER payload head: kind, layer count n, flags (0), KG percent (docs/format.md 11.3)."""

MAX_LAYERS = 255
"""Most layers a v1.2 segment may have (the level byte holds the index)."""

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
    version: str = "1.0"
    segment_frames: int | None = None
    """v1.1: the nominal segment length S in frames (docs/format.md 3); None for v1.0."""

    @property
    def scheme(self) -> str:
        return SCHEME_NAMES[self.scheme_id]

    @property
    def segmented(self) -> bool:
        """True for a v1.1 (segmented) header."""
        return self.segment_frames is not None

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
class UnitInfo:
    """A streaming unit (docs/format.md 10.7, 11.6): level 0 = the segment's SEGMENT and LF
    chunks (v1.0: the LF chunk alone; v1.2: SEGMENT and LAYER 0), level k = its DETAIL k chunk
    (v1.2: LAYER k); `frames`: what the segment decodes to with the LF and details 1..level,
    at fps / 2^(N - level) (v1.2: every frame, at fps). v1.2 only: `kind` (LayerKind name),
    `kg` (the KG percent of the segment decoded from layers 0..level, as the encoder measured
    it) and `bytes` (head + units 0..level: what decoding the segment at this layer needs)."""

    segment: int
    level: int
    offset: int
    length: int
    frames: int
    kind: str = ""
    kg: float | None = None
    bytes: int = 0


@dataclass(frozen=True)
class SegmentInfo:
    """One segment: original frames [first, first + frames), its chunks (SEGMENT (v1.1), LF,
    DETAIL 1..details) and streaming units."""

    index: int
    first: int
    frames: int
    basis: bool
    chunks: list[Chunk]
    units: list[UnitInfo]
    layers: int = 0
    """v1.2: the segment's layer count n (all of them, present or not); 0 before v1.2."""
    overlap: int = 0
    """Frames of the next segment this one also codes (docs/format.md 10.9; 0 for the last)."""

    @property
    def layered(self) -> bool:
        """True for a v1.2 segment (quality layers, docs/format.md 11)."""
        return self.layers > 0

    @property
    def coded(self) -> int:
        """Frames the segment's bands code: its own `frames` and the `overlap` after them."""
        return self.frames + self.overlap

    @property
    def details(self) -> int:
        """Detail levels present (-1 when the LF chunk is missing)."""
        return len(self.units) - 1

    @property
    def stop(self) -> int:
        return self.first + self.frames


@dataclass(frozen=True)
class StreamInfo:
    """Header and chunk table of a stream (or of a prefix ending on a chunk boundary).

    `levels` are the v1.0 streaming levels; for a v1.1 stream they are those of segment 0
    (for one segment: the same meaning as v1.0, level 0 = bytes [0, end of LF)). `segments`
    lists every segment present with its units (a v1.0 stream is one segment); `head` is the
    byte length of file header + HEADER + CONNECTIVITY (what every segment needs)."""

    header: StreamHeader
    chunks: list[Chunk]
    levels: list[LevelInfo]
    size: int
    segments: list[SegmentInfo] = field(default_factory=list)
    head: int = 0

    def to_dict(self) -> dict[str, Any]:
        h = self.header
        frames_of: dict[tuple[int, int], int] = {}
        seg_of: dict[int, int] = {}
        for sg in self.segments:
            for c in sg.chunks:
                seg_of[c.offset] = sg.index
            for u in sg.units:
                frames_of[(sg.index, u.level)] = u.frames
        chunks = []
        for c in self.chunks:
            doc: dict[str, Any] = {
                "type": c.type.name,
                "level": c.level,
                "offset": c.offset,
                "length": c.length,
                "frames": 0,
            }
            if c.offset in seg_of:
                s = seg_of[c.offset]
                if c.type in (ChunkType.LF, ChunkType.DETAIL):
                    doc["frames"] = frames_of.get((s, c.level), 0)
                if h.segmented:
                    doc["segment"] = s
            chunks.append(doc)
        fine = 1 << h.levels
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
            "basis": h.basis if not h.segmented else any(s.basis for s in self.segments),
            "bytes": self.size,
            "segment_frames": h.segment_frames if h.segmented else h.frames,
            "head": {"offset": 0, "length": self.head},
            "chunks": chunks,
            "streaming_levels": [asdict(lv) for lv in self.levels],
            "segments": [
                {
                    "index": sg.index,
                    "first_frame": sg.first,
                    "frames": sg.frames,
                    "start_time": sg.first / h.fps,
                    "end_time": sg.stop / h.fps,
                    "basis": sg.basis,
                    "overlap": sg.overlap,
                    # v1.2: the temporal details a decode applies (all N in a basis segment,
                    # whose every layer carries every subband; else its BAND layers - 1)
                    "details": (
                        (h.levels if sg.basis and sg.units else sg.details)
                        if sg.layered
                        else sg.details
                    ),
                    "units": [_unit_dict(u, h.fps, fine, sg.layered) for u in sg.units],
                    **({"layers": sg.layers} if sg.layered else {}),
                }
                for sg in self.segments
            ],
        }


def _unit_dict(u: UnitInfo, fps: float, fine: int, layered: bool) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "level": u.level,
        "offset": u.offset,
        "length": u.length,
        "frames": u.frames,
        "fps": fps if layered else fps * (1 << u.level) / fine,
    }
    if layered:
        doc.update(kind=u.kind, kg=u.kg, bytes=u.bytes)
    return doc


def write_file_header(minor: int = 0) -> bytes:
    """The 8-byte file header of version 1.`minor` (default 1.0: codec.coder's one-segment
    form; codec.segments writes 1.1)."""
    if not 0 <= minor <= VERSION_MINOR:
        raise ValueError(f"no format version 1.{minor}")
    return FILE_HEADER.pack(MAGIC, VERSION_MAJOR, minor, 0)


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
    """The HEADER chunk payload: 28 bytes (v1.0), or 32 with the segment length (v1.1)."""
    fields = (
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
    if h.segment_frames is None:
        return STREAM_HEADER.pack(*fields)
    if h.basis:
        raise ValueError("a v1.1 HEADER has no basis flag (it is per segment)")
    return STREAM_HEADER_V11.pack(*fields, h.segment_frames)


def read_header(payload: bytes, offset: int, minor: int = 0) -> StreamHeader:
    """Parse and validate the HEADER chunk payload of a version 1.`minor` stream (`offset`:
    where the payload starts)."""
    where = "HEADER"
    layout = STREAM_HEADER_V11 if minor >= 1 else STREAM_HEADER
    if len(payload) != layout.size:
        raise FormatError(
            f"header payload is {len(payload)} bytes, expected {layout.size}",
            chunk=where,
            offset=offset,
        )
    values = layout.unpack(payload)
    frames, vertices, faces, corners, fps, scheme, levels, spatial, flags = values[:9]
    segment_frames: int | None = values[9] if minor >= 1 else None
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
    allowed = HEADER_FLAG_BASIS if segment_frames is None else 0
    if flags & ~allowed:
        raise FormatError(f"unknown header flags {flags:#x}", chunk=where, offset=offset + 27)
    if segment_frames is not None and (
        segment_frames < 1 or (segment_frames < frames and segment_frames % (1 << levels))
    ):
        raise FormatError(
            f"segment length {segment_frames} is not a positive multiple of 2^{levels} "
            f"(or >= the {frames} frames)",
            chunk=where,
            offset=offset + 28,
        )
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
        version=f"{VERSION_MAJOR}.{min(minor, VERSION_MINOR)}",
        segment_frames=segment_frames,
    )


def plan_segments(frames: int, segment_frames: int) -> list[tuple[int, int]]:
    """The segments (first frame, frame count) of a v1.1 stream of `frames` frames and nominal
    length S = `segment_frames` (docs/format.md 4): one segment when frames <= S, else
    floor(frames / S) segments of S frames, the last one taking the remainder."""
    if frames < 1 or segment_frames < 1:
        raise ValueError(f"frames {frames} and segment length {segment_frames} must be >= 1")
    if frames <= segment_frames:
        return [(0, frames)]
    n = frames // segment_frames
    out = [(s * segment_frames, segment_frames) for s in range(n)]
    out[-1] = (out[-1][0], frames - out[-1][0])
    return out


def segment_range(frames: int, segment_frames: int, index: int) -> tuple[int, int] | None:
    """(first frame, frame count) of segment `index` (None beyond the last), computed without
    listing the segments (a header may claim 2^24 of them)."""
    n = segment_count(frames, segment_frames)
    if not 0 <= index < n:
        return None
    first = index * segment_frames if n > 1 else 0
    return first, (segment_frames if index < n - 1 else frames - first)


def segment_count(frames: int, segment_frames: int) -> int:
    """Number of segments `plan_segments` gives (without building the list)."""
    return 1 if frames <= segment_frames else frames // segment_frames


def write_segment(index: int, first: int, frames: int, basis: bool, overlap: int = 0) -> bytes:
    """A SEGMENT chunk payload (16 bytes); `overlap`: frames of the next segment it also codes
    (format 1.2, docs/format.md 10.9)."""
    flags = SEGMENT_FLAG_BASIS if basis else 0
    return SEGMENT_PAYLOAD.pack(index, first, frames, flags, 0, overlap)


def check_overlap(
    overlap: int, index: int, n_segments: int, header: StreamHeader, minor: int, offset: int
) -> None:
    """The rules of docs/format.md 10.9 for segment `index`'s overlap field (read from a
    version 1.`minor` stream; `offset`: the field's byte offset, named by the FormatError):
    0 before 1.2 (reserved), below the segment length S, 0 on the last segment."""
    if not overlap:
        return
    where = f"SEGMENT {index}"
    if minor < 2:
        raise FormatError(
            f"SEGMENT reserved bytes set (overlap {overlap} needs format 1.2, stream is "
            f"1.{minor})",
            chunk=where,
            offset=offset,
        )
    s_len = header.segment_frames
    assert s_len is not None
    if index >= n_segments - 1:
        raise FormatError(
            f"overlap {overlap} on the last segment ({index}): there is no next segment",
            chunk=where,
            offset=offset,
        )
    if overlap >= s_len:
        raise FormatError(
            f"overlap {overlap} is not below the segment length {s_len}",
            chunk=where,
            offset=offset,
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
            name = f"{ctype.name}" + (
                f" {level}" if ctype in (ChunkType.DETAIL, ChunkType.LAYER) else ""
            )
        except ValueError:
            raise FormatError(f"unknown chunk type {kind}", chunk=name, offset=pos) from None
        end = pos + CHUNK_HEADER.size + length
        if end + CRC.size > len(data):
            after_header = len(data) - pos - CHUNK_HEADER.size
            raise FormatError(
                f"truncated chunk: it claims {length} payload bytes + {CRC.size} CRC bytes, "
                f"only {after_header} remain after its {CHUNK_HEADER.size}-byte header",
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


def usable_prefix(data: bytes) -> int:
    """The length of the longest prefix of `data` that ends on a complete chunk and not right
    after a SEGMENT chunk (docs/format.md 11.6: a download cut inside a chunk decodes up to
    its last complete layer or chunk). Only the framing is looked at here: the chunks' CRCs
    and order are checked when the prefix is read."""
    if len(data) < FILE_HEADER.size:
        return len(data)
    pos = FILE_HEADER.size
    end = pos
    last_type = -1
    before_segment = pos
    while pos + CHUNK_HEADER.size <= len(data):
        kind, _, _, length = CHUNK_HEADER.unpack_from(data, pos)
        nxt = pos + CHUNK_HEADER.size + length + CRC.size
        if nxt > len(data):
            break
        if kind == ChunkType.SEGMENT:
            before_segment = pos
        last_type = kind
        pos = end = nxt
    if last_type == ChunkType.SEGMENT:
        return before_segment
    return end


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


def _check_size_bounds(header: StreamHeader, data_len: int, offset: int) -> None:
    if header.vertices > VERTICES_PER_BYTE * data_len + 4096:
        raise FormatError(
            f"{header.vertices} vertices cannot be coded in {data_len} bytes",
            chunk="HEADER",
            offset=offset + 4,
        )


def _check_vertex_frames(frames: int, vertices: int, nbytes: int, chunk: str, offset: int) -> None:
    if frames * vertices > VERTEX_FRAMES_PER_BYTE * nbytes + (1 << 22):
        raise FormatError(
            f"{frames} x {vertices} vertex-frames cannot be coded in {nbytes} bytes",
            chunk=chunk,
            offset=offset,
        )


def _frames_at(frames: int, levels: int, k: int) -> int:
    return -(-frames // (1 << (levels - k)))


def read_stream_info(data: bytes) -> StreamInfo:
    """Header, chunk table, segments and streaming levels of a stream or of a chunk-aligned
    prefix (v1.0 or v1.1). Raises FormatError naming the chunk and byte offset."""
    _, minor = read_file_header(data)
    chunks = read_chunks(data)
    if not chunks:
        raise FormatError("stream has no chunks", chunk="HEADER", offset=FILE_HEADER.size)
    _expect_order(chunks[:1], None)
    payload_at = chunks[0].offset + CHUNK_HEADER.size
    header = read_header(chunks[0].payload, payload_at, minor)
    _check_size_bounds(header, len(data), payload_at)
    if minor >= 1:
        return _read_segmented(data, chunks, header, minor)
    _expect_order(chunks, header)
    _check_vertex_frames(header.frames, header.vertices, len(data), "HEADER", payload_at)
    levels: list[LevelInfo] = []
    segments: list[SegmentInfo] = []
    if len(chunks) >= 3:
        end0 = chunks[2].offset + chunks[2].length
        levels.append(LevelInfo(0, 0, end0, header.frames_after(0)))
        for c in chunks[3:]:
            levels.append(LevelInfo(c.level, c.offset, c.length, header.frames_after(c.level)))
        units = [
            UnitInfo(0, c.level, c.offset, c.length, header.frames_after(c.level))
            for c in chunks[2:]
        ]
        segments.append(SegmentInfo(0, 0, header.frames, header.basis, chunks[2:], units))
    head = chunks[1].offset + chunks[1].length if len(chunks) >= 2 else len(data)
    return StreamInfo(
        header=header, chunks=chunks, levels=levels, size=len(data), segments=segments, head=head
    )


def _read_segmented(
    data: bytes, chunks: list[Chunk], header: StreamHeader, minor: int = 1
) -> StreamInfo:
    """The v1.1 chunk order (docs/format.md 10.5): HEADER, CONNECTIVITY, then per segment
    SEGMENT s, LF, DETAIL 1..N; v1.2 (11.2): SEGMENT s, LAYER 0..n-1. A stream may end early
    but not skip or repeat."""
    layered = minor >= 2
    if len(chunks) >= 2 and chunks[1].type != ChunkType.CONNECTIVITY:
        c = chunks[1]
        raise FormatError(
            f"expected CONNECTIVITY, found {c.type.name} level {c.level}",
            chunk="#1",
            offset=c.offset,
        )
    assert header.segment_frames is not None
    n_levels = header.levels
    n_segments = segment_count(header.frames, header.segment_frames)
    s_len = header.segment_frames
    head = chunks[1].offset + chunks[1].length if len(chunks) >= 2 else len(data)
    segments: list[SegmentInfo] = []
    seg_chunks: list[Chunk] = []
    units: list[UnitInfo] = []
    cur: tuple[int, int, int, bool, int] | None = None  # index, first, frames, basis, overlap
    layer_shape: list[int] = [0, 0]  # v1.2: the segment's layer count n and BASIS layers L

    def close() -> None:
        if cur is None:
            return
        s, first, count, basis, overlap = cur
        nbytes = head + sum(c.length for c in seg_chunks)
        _check_vertex_frames(
            count + overlap, header.vertices, nbytes, f"SEGMENT {s}", seg_chunks[0].offset
        )
        segments.append(
            SegmentInfo(
                s, first, count, basis, list(seg_chunks), list(units), layer_shape[0], overlap
            )
        )

    for i, c in enumerate(chunks[2:], start=2):
        name = f"{c.type.name}" + (
            f" {c.level}" if c.type in (ChunkType.DETAIL, ChunkType.LAYER) else ""
        )
        if cur is not None:
            name += f" of segment {cur[0]}"
        if c.type == ChunkType.SEGMENT:
            if c.level != 0:
                raise FormatError(
                    f"SEGMENT chunk with level {c.level}", chunk=name, offset=c.offset
                )
            if len(c.payload) != SEGMENT_PAYLOAD.size:
                raise FormatError(
                    f"SEGMENT payload is {len(c.payload)} bytes, expected {SEGMENT_PAYLOAD.size}",
                    chunk=name,
                    offset=c.offset,
                )
            index, first, count, flags, reserved, overlap = SEGMENT_PAYLOAD.unpack(c.payload)
            want = 0 if cur is None else cur[0] + 1
            complete = layer_shape[0] if layered else n_levels + 1
            if cur is not None and (len(units) < complete or not units):
                if layered:
                    missing = f"LAYER {len(units)}"
                else:
                    missing = "its LF chunk" if not units else f"DETAIL {len(units)}"
                raise FormatError(
                    f"SEGMENT {index} before segment {cur[0]}'s {missing} (a stream may only "
                    "end early, not skip chunks)",
                    chunk=f"#{i}",
                    offset=c.offset,
                )
            if index != want:
                what = "duplicated" if cur is not None and index <= cur[0] else "out of order"
                raise FormatError(
                    f"SEGMENT index {index} {what}: expected segment {want}",
                    chunk=f"SEGMENT {index}",
                    offset=c.offset + CHUNK_HEADER.size,
                )
            if index >= n_segments:
                raise FormatError(
                    f"segment {index} beyond the {n_segments} segments of {header.frames} frames "
                    f"in segments of {s_len}",
                    chunk=f"SEGMENT {index}",
                    offset=c.offset + CHUNK_HEADER.size,
                )
            want_first = index * s_len
            want_count = s_len if index < n_segments - 1 else header.frames - want_first
            if (first, count) != (want_first, want_count):
                raise FormatError(
                    f"segment {index} covers frames [{first}, {first + count}), the header's "
                    f"segmentation gives [{want_first}, {want_first + want_count}) (overlap or "
                    "hole)",
                    chunk=f"SEGMENT {index}",
                    offset=c.offset + CHUNK_HEADER.size + 4,
                )
            if flags & ~SEGMENT_FLAG_BASIS or reserved:
                raise FormatError(
                    f"unknown SEGMENT flags {flags:#x} or reserved bytes set",
                    chunk=f"SEGMENT {index}",
                    offset=c.offset + CHUNK_HEADER.size + 12,
                )
            at = c.offset + CHUNK_HEADER.size + SEGMENT_OVERLAP_AT
            check_overlap(overlap, index, n_segments, header, minor, at)
            close()
            cur = (index, first, count, bool(flags & SEGMENT_FLAG_BASIS), overlap)
            seg_chunks, units = [c], []
            layer_shape[:] = [0, 0]
            continue
        if layered != (c.type == ChunkType.LAYER) and c.type in (
            ChunkType.LF, ChunkType.DETAIL, ChunkType.LAYER
        ):
            raise FormatError(
                f"{c.type.name} chunk in a v1.{minor} stream (LAYER chunks are v1.2's, LF and "
                "DETAIL chunks v1.0's and v1.1's)",
                chunk=f"#{i} ({name})",
                offset=c.offset,
            )
        if cur is None:
            raise FormatError(
                f"{c.type.name} chunk before the first SEGMENT chunk",
                chunk=f"#{i}",
                offset=c.offset,
            )
        if c.type == ChunkType.LAYER:
            units.append(_layer_unit(c, cur[:4], units, layer_shape, header, head, seg_chunks))
        elif c.type == ChunkType.LF and not units and c.level == 0:
            start = seg_chunks[0].offset
            units.append(
                UnitInfo(
                    cur[0], 0, start, c.offset + c.length - start,
                    _frames_at(cur[2], n_levels, 0),
                )
            )
        elif c.type == ChunkType.DETAIL and units and c.level == len(units):
            if c.level > n_levels:
                raise FormatError(
                    f"detail level {c.level} beyond the header's {n_levels} levels",
                    chunk=name,
                    offset=c.offset,
                )
            units.append(
                UnitInfo(cur[0], c.level, c.offset, c.length, _frames_at(cur[2], n_levels, c.level))
            )
        else:
            expected = "LF" if not units else f"DETAIL {len(units)} or the next SEGMENT"
            raise FormatError(
                f"expected {expected}, found {c.type.name} level {c.level}",
                chunk=f"#{i} ({name})",
                offset=c.offset,
            )
        seg_chunks.append(c)
    close()
    present = sum(sg.frames for sg in segments)
    _check_vertex_frames(present, header.vertices, len(data), "HEADER", chunks[0].offset + 8)
    levels: list[LevelInfo] = []
    if segments and segments[0].units:
        u0 = segments[0].units
        levels.append(LevelInfo(0, 0, u0[0].offset + u0[0].length, u0[0].frames))
        levels.extend(LevelInfo(u.level, u.offset, u.length, u.frames) for u in u0[1:])
    return StreamInfo(
        header=header, chunks=chunks, levels=levels, size=len(data), segments=segments, head=head
    )


def _layer_unit(
    c: Chunk,
    cur: tuple[int, int, int, bool],
    units: list[UnitInfo],
    shape: list[int],
    header: StreamHeader,
    head: int,
    seg_chunks: list[Chunk],
) -> UnitInfo:
    """Check a v1.2 LAYER chunk against its segment's layers so far (docs/format.md 11.2,
    11.3; `shape` = [n, L], set by layer 0) and return its unit."""
    s, _, count, basis = cur
    j = len(units)
    name = f"LAYER {c.level} of segment {s}"
    if c.level != j:
        what = "duplicated" if c.level < j else "out of order"
        raise FormatError(
            f"LAYER {c.level} {what}: expected LAYER {j} of segment {s}", chunk=name,
            offset=c.offset + 1,
        )
    if len(c.payload) < LAYER_HEAD.size:
        raise FormatError("LAYER payload shorter than its head", chunk=name, offset=c.offset)
    kind, n, flags, kg = LAYER_HEAD.unpack_from(c.payload, 0)
    at = c.offset + CHUNK_HEADER.size
    if flags:
        raise FormatError(f"unknown LAYER flags {flags:#x}", chunk=name, offset=at + 2)
    if not (kg >= 0.0 and kg < float("inf")):
        raise FormatError(f"LAYER KG {kg} is not a finite number >= 0", chunk=name, offset=at + 4)
    try:
        layer_kind = LayerKind(kind)
    except ValueError:
        raise FormatError(f"unknown layer kind {kind}", chunk=name, offset=at) from None
    n_levels = header.levels
    if j == 0:
        if basis:
            if layer_kind != LayerKind.BASIS or len(c.payload) < LAYER_HEAD.size + 5:
                raise FormatError(
                    "layer 0 of a basis segment must be a BASIS layer with the basis header",
                    chunk=name,
                    offset=at,
                )
            n_basis = c.payload[LAYER_HEAD.size + 4]
            if not (1 <= n_basis <= n and n in (n_basis, n_basis + n_levels + 1)):
                raise FormatError(
                    f"{n} layers with {n_basis} BASIS layers (expected L >= 1 of them, then "
                    f"none or {n_levels + 1} BAND layers)",
                    chunk=name,
                    offset=at + 1,
                )
        else:
            n_basis = 0
            if n != n_levels + 1:
                raise FormatError(
                    f"a plain segment has {n_levels + 1} layers (LF and {n_levels} details), "
                    f"this one says {n}",
                    chunk=name,
                    offset=at + 1,
                )
        shape[:] = [n, n_basis]
    elif n != shape[0]:
        raise FormatError(
            f"layer count {n} differs from layer 0's {shape[0]}", chunk=name, offset=at + 1
        )
    if j >= shape[0]:
        raise FormatError(
            f"LAYER {j} beyond the segment's {shape[0]} layers", chunk=name, offset=c.offset + 1
        )
    want = LayerKind.BASIS if j < shape[1] else LayerKind.BAND
    if layer_kind != want:
        raise FormatError(
            f"layer {j} is a {layer_kind.name} layer, expected {want.name}", chunk=name, offset=at
        )
    start = seg_chunks[0].offset if j == 0 else c.offset
    size = c.offset + c.length - start
    before = head + sum(u.length for u in units)
    return UnitInfo(s, j, start, size, count, layer_kind.name, float(kg), before + size)


def subband_frame_counts(header: StreamHeader) -> tuple[int, list[int]]:
    """Lengths of the LF and detail subbands (coarsest first) the header implies."""
    return subband_lengths(header.frames, header.levels)
