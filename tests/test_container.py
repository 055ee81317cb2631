"""The `.mwv` container and the decoder's rejection of malformed streams.

Every malformed input must raise FormatError (never another exception type, never a hang, never
a huge allocation); a strict prefix of a stream may only decode when it ends on a chunk boundary
at or after the LF chunk.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from codec import segments
from codec.animation import Animation, Faces
from codec.coder import BAND_HEADER, decode, encode
from codec.connectivity import encode_connectivity
from codec.container import (
    CHUNK_HEADER,
    FILE_HEADER,
    STREAM_HEADER,
    StreamHeader,
    read_chunks,
    read_file_header,
    read_header,
    read_stream_info,
    write_chunk,
    write_file_header,
    write_header,
)
from codec.errors import FormatError
from codec.format import MAGIC, VERSION_MAJOR, VERSION_MINOR, ChunkType, Scheme, SpatialMode
from tests.conftest import lowrank_animation, run_isolated, tube

HEADER_FIELDS = ("frames", "vertices", "faces", "corners", "fps", "scheme", "levels", "spatial")


@pytest.fixture(scope="module")
def small_anim() -> Animation:
    return tube(9, rings=4, segments=6)  # 26 vertices


@pytest.fixture(scope="module")
def small_stream(small_anim) -> bytes:
    return encode(small_anim, kg=1.0, levels=3)


@pytest.fixture(scope="module")
def small_streams(small_anim, small_stream) -> list[bytes]:
    """Streams exercising different payload paths (spatial / i.i.d., KG / max-error,
    trajectory basis)."""
    basis = encode(lowrank_animation(9, 1), kg=0.5, levels=3)
    assert read_stream_info(basis).header.basis, "rank-1 motion should use the basis"
    return [
        small_stream,
        encode(small_anim, kg=1.0, levels=2, spatial=False, scheme="2,2"),
        encode(small_anim, max_error=1e-2, levels=3, scheme="2,0"),
        basis,
        # v1.1 and v1.2: three segments (4, 4, 6 frames at 2 levels), and one segment
        segments.encode(
            tube(14, rings=3, segments=5), kg=1.0, levels=2, segment_frames=4, layers=False
        ),
        segments.encode(small_anim, kg=1.0, levels=3, layers=False),
        segments.encode(tube(14, rings=3, segments=5), kg=1.0, levels=2, segment_frames=4),
        segments.encode(small_anim, kg=1.0, levels=3),
        segments.encode(lowrank_animation(9, 1), kg=0.5, levels=3),
    ]


def _chunk_list(data: bytes) -> list[tuple[int, int, bytes]]:
    return [(int(c.type), c.level, c.payload) for c in read_stream_info(data).chunks]


def _assemble(chunks: list[tuple[int, int, bytes]], head: bytes | None = None) -> bytes:
    """A stream from (type, level, payload) triples, every CRC valid."""
    out = [write_file_header() if head is None else head]
    for kind, level, payload in chunks:
        h = CHUNK_HEADER.pack(kind, level, 0, len(payload))
        out.append(h + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(h))))
    return b"".join(out)


def _with_header(data: bytes, **fields) -> bytes:
    """`data` with some HEADER fields replaced and the CRC recomputed."""
    chunks = _chunk_list(data)
    values = list(STREAM_HEADER.unpack(chunks[0][2]))
    for name, value in fields.items():
        values[HEADER_FIELDS.index(name)] = value
    chunks[0] = (chunks[0][0], 0, STREAM_HEADER.pack(*values))
    return _assemble(chunks)


def _decode_outcome(data: bytes, **kw) -> tuple[str, str]:
    """("ok", shape) / ("FormatError", message) / (other type name, message)."""
    try:
        out = decode(data, **kw)
    except FormatError as exc:
        return "FormatError", str(exc)
    except Exception as exc:  # the tests below report any other type as a failure
        return type(exc).__name__, str(exc)
    return "ok", str(out.positions.shape)


# ------------------------------------------------------------------------------ structure


def test_file_header_round_trip():
    head = write_file_header()  # the v1.0 form codec.coder writes
    assert len(head) == FILE_HEADER.size == 8
    assert head[:4] == MAGIC
    assert read_file_header(head) == (VERSION_MAJOR, 0)
    assert read_file_header(write_file_header(VERSION_MINOR)) == (VERSION_MAJOR, VERSION_MINOR)
    with pytest.raises(ValueError):
        write_file_header(VERSION_MINOR + 1)


def test_chunk_framing_and_crc():
    payload = b"hello chunk"
    framed = write_chunk(ChunkType.DETAIL, 7, payload)
    kind, level, reserved, length = CHUNK_HEADER.unpack_from(framed)
    assert (kind, level, reserved, length) == (ChunkType.DETAIL, 7, 0, len(payload))
    assert framed[8:-4] == payload
    assert struct.unpack("<I", framed[-4:])[0] == zlib.crc32(framed[:-4])
    chunks = read_chunks(write_file_header() + framed)
    assert [(c.type, c.level, c.payload, c.offset, c.length) for c in chunks] == [
        (ChunkType.DETAIL, 7, payload, 8, len(framed))
    ]


def test_stream_header_round_trip():
    h = StreamHeader(17, 26, 48, 144, 29.97, Scheme.S62, 4, SpatialMode.NONE)
    assert read_header(write_header(h), 16) == h
    assert h.scheme == "6,2"
    assert [h.frames_after(k) for k in range(5)] == [2, 3, 5, 9, 17]


def test_stream_info_of_an_encoded_stream(small_anim, small_stream):
    info = read_stream_info(small_stream)
    h = info.header
    assert (h.frames, h.vertices, h.faces) == (9, 26, small_anim.faces.count)
    assert h.corners == len(small_anim.faces.indices)
    assert h.fps == small_anim.fps
    assert (h.scheme, h.levels, h.spatial) == ("4,2", 3, SpatialMode.PARALLELOGRAM)
    assert h.version == "1.0"  # codec.coder writes the one-segment v1.0 form
    kinds = [(c.type, c.level) for c in info.chunks]
    assert kinds == [
        (ChunkType.HEADER, 0),
        (ChunkType.CONNECTIVITY, 0),
        (ChunkType.LF, 0),
        (ChunkType.DETAIL, 1),
        (ChunkType.DETAIL, 2),
        (ChunkType.DETAIL, 3),
    ]
    pos = 8
    for c in info.chunks:
        assert c.offset == pos and c.length == len(c.payload) + 12
        pos += c.length
    assert pos == len(small_stream) == info.size
    assert [(lv.index, lv.frames) for lv in info.levels] == [(0, 2), (1, 3), (2, 5), (3, 9)]
    doc = info.to_dict()
    for key in ("frames", "vertices", "faces", "fps", "scheme", "levels", "chunks"):
        assert key in doc
    assert [c["frames"] for c in doc["chunks"]] == [0, 0, 2, 3, 5, 9]
    assert doc["bytes"] == len(small_stream)


def test_stream_info_of_prefixes(small_stream):
    info = read_stream_info(small_stream)
    for n_chunks in range(1, len(info.chunks) + 1):
        last = info.chunks[n_chunks - 1]
        part = read_stream_info(small_stream[: last.offset + last.length])
        assert len(part.chunks) == n_chunks
        assert part.header == info.header
        assert part.levels == info.levels[: max(0, n_chunks - 2)]


# ------------------------------------------------------------------------------ file header


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ((0, b"MWV2"), "magic"),
        ((0, b"\x00\x00\x00\x00"), "magic"),
        ((0, b"mwv1"), "magic"),
        ((4, bytes([VERSION_MAJOR + 1])), "major"),
        ((4, bytes([VERSION_MAJOR - 1])), "major"),
        ((4, b"\xff"), "major"),
        ((5, bytes([VERSION_MINOR + 1])), "minor"),
        ((5, b"\xff"), "minor"),
        ((6, b"\x01\x00"), "flags"),
    ],
)
def test_file_header_rejected(small_stream, patch, match):
    at, new = patch
    bad = small_stream[:at] + new + small_stream[at + len(new) :]
    with pytest.raises(FormatError, match=match):
        decode(bad)
    with pytest.raises(FormatError, match=match):
        read_stream_info(bad)


def test_empty_and_tiny_inputs_rejected(small_stream):
    for data in (b"", b"M", small_stream[:7], small_stream[:8], b"\x00" * 64, b"not a stream"):
        with pytest.raises(FormatError):
            decode(data)


# ------------------------------------------------------------------------------ truncation


def test_truncation_at_every_byte(small_streams):
    for data in small_streams:
        info = read_stream_info(data)
        # valid prefixes end after an LF, DETAIL or (v1.2) LAYER chunk (v1.1, v1.2: not
        # between SEGMENT and its LF / LAYER 0)
        bands = (ChunkType.LF, ChunkType.DETAIL, ChunkType.LAYER)
        boundaries = {c.offset + c.length for c in info.chunks if c.type in bands}
        decoded = set()
        for n in range(len(data)):
            kind, msg = _decode_outcome(data[:n])
            if kind == "ok":
                decoded.add(n)
            else:
                assert kind == "FormatError", f"prefix of {n} bytes: {kind}: {msg}"
        assert decoded == boundaries - {len(data)}


def test_trailing_garbage_rejected(small_stream):
    info = read_stream_info(small_stream)
    last = info.chunks[-1]
    copy_of_last = small_stream[last.offset : last.offset + last.length]
    for tail in (b"\x00", b"\x00" * 12, b"garbage!", b"\x04\x04\x00\x00", copy_of_last):
        kind, msg = _decode_outcome(small_stream + tail)
        assert kind == "FormatError", (tail, kind, msg)
    # a well-framed extra chunk beyond the header's levels
    extra = write_chunk(ChunkType.DETAIL, info.header.levels + 1, last.payload)
    with pytest.raises(FormatError, match="level"):
        decode(small_stream + extra)


# ------------------------------------------------------------------------------ corruption


def test_flipped_byte_anywhere_is_a_format_error(small_stream):
    info = read_stream_info(small_stream)
    in_crc_cover = np.zeros(len(small_stream), dtype=bool)
    for c in info.chunks:
        in_crc_cover[c.offset : c.offset + c.length] = True
    for i in range(len(small_stream)):
        bad = bytearray(small_stream)
        bad[i] ^= 0x40
        kind, msg = _decode_outcome(bytes(bad))
        assert kind == "FormatError", f"byte {i}: {kind}: {msg}"
        chunk = next((c for c in info.chunks if c.offset <= i < c.offset + c.length), None)
        if chunk is not None and i >= chunk.offset + 8:  # payload or CRC: the CRC must catch it
            assert "CRC" in msg, f"byte {i}: {msg}"


def test_every_bit_of_a_payload_byte(small_stream):
    info = read_stream_info(small_stream)
    i = info.chunks[2].offset + 20
    for bit in range(8):
        bad = bytearray(small_stream)
        bad[i] ^= 1 << bit
        with pytest.raises(FormatError, match="CRC"):
            decode(bytes(bad))


def test_chunks_out_of_order_rejected(small_stream):
    chunks = _chunk_list(small_stream)
    h, c, lf, d1, d2, d3 = chunks
    orders = {
        "connectivity first": [c, h, lf, d1, d2, d3],
        "lf before connectivity": [h, lf, c, d1, d2, d3],
        "details swapped": [h, c, lf, d2, d1, d3],
        "detail missing": [h, c, lf, d1, d3],
        "lf missing": [h, c, d1, d2, d3],
        "connectivity missing": [h, lf, d1, d2, d3],
        "header missing": [c, lf, d1, d2, d3],
        "detail repeated": [h, c, lf, d1, d1, d2, d3],
        "header repeated": [h, h, c, lf, d1, d2, d3],
        "lf as detail 0": [h, c, (ChunkType.DETAIL, 0, lf[2]), d1, d2, d3],
        "detail as lf": [h, c, lf, (ChunkType.LF, 1, d1[2]), d2, d3],
        "detail relabelled": [h, c, lf, (d1[0], 2, d1[2]), d2, d3],
        "unknown chunk type": [h, c, lf, (9, 1, d1[2]), d2, d3],
    }
    for name, order in orders.items():
        kind, msg = _decode_outcome(_assemble(order))
        assert kind == "FormatError", f"{name}: {kind}: {msg}"


def test_reserved_chunk_bits_rejected(small_stream):
    bad = bytearray(small_stream)
    at = read_stream_info(small_stream).chunks[1].offset + 2
    bad[at] = 1
    end = at - 2 + 8 + struct.unpack_from("<I", bad, at + 2)[0]
    bad[end : end + 4] = struct.pack("<I", zlib.crc32(bytes(bad[at - 2 : end])))
    with pytest.raises(FormatError, match="reserved"):
        decode(bytes(bad))


@pytest.mark.parametrize(
    "fields",
    [
        {"frames": 0},
        {"vertices": 0},
        {"faces": 1000},  # more faces than corners allow
        {"corners": 145},  # disagrees with the connectivity chunk
        {"corners": 143},
        {"faces": 47},
        {"fps": 0.0},
        {"fps": -24.0},
        {"fps": float("nan")},
        {"fps": float("inf")},
        {"scheme": 0},
        {"scheme": 99},
        {"levels": 5},  # more than ceil(log2 9)
        {"levels": 2},  # fewer than the chunks present
        {"spatial": 7},
        {"vertices": 25},
        {"vertices": 27},
        {"frames": 8},  # the bands no longer match the frame count
        {"frames": 10},
    ],
    ids=lambda f: ",".join(f"{k}={v}" for k, v in f.items()),
)
def test_inconsistent_header_with_valid_crc_rejected(small_stream, fields):
    kind, msg = _decode_outcome(_with_header(small_stream, **fields))
    assert kind == "FormatError", f"{kind}: {msg}"


def test_header_flags_and_size_checked(small_stream):
    chunks = _chunk_list(small_stream)
    payload = bytearray(chunks[0][2])
    payload[-1] |= 0x80  # a flag bit no version defines
    with pytest.raises(FormatError, match="flags"):
        decode(_assemble([(1, 0, bytes(payload)), *chunks[1:]]))
    for cut in (chunks[0][2][:-1], chunks[0][2] + b"\x00"):
        with pytest.raises(FormatError, match="header payload"):
            decode(_assemble([(1, 0, cut), *chunks[1:]]))


# ------------------------------------------------------------------------------ absurd counts


def _tiny_stream(frames: int, vertices: int, levels: int, lf_mode: int, lf_fields: int) -> bytes:
    """A hand-made stream without faces whose LF chunk is only a band header and an empty
    residual payload: a few dozen bytes claiming `frames` x `vertices`."""
    h = StreamHeader(frames, vertices, 0, 0, 10.0, Scheme.S42, levels, SpatialMode.NONE)
    conn = encode_connectivity(Faces.from_lists([]), 1)  # no faces
    lf = BAND_HEADER.pack(lf_mode, 0, 0, lf_fields, 1.0, 1.0, 1.0) + struct.pack("<II", 0, 0)
    return _assemble([(1, 0, write_header(h)), (2, 0, conn), (3, 0, lf)])


ABSURD = {
    "frames=2^31": lambda s: _with_header(s, frames=2**31),
    "frames=2^32-1": lambda s: _with_header(s, frames=2**32 - 1),
    "frames=2^24": lambda s: _with_header(s, frames=2**24),
    "frames=2^24,levels=24": lambda s: _with_header(s, frames=2**24, levels=24),
    "vertices=2^26": lambda s: _with_header(s, vertices=2**26),
    "vertices=2^32-1": lambda s: _with_header(s, vertices=2**32 - 1),
    "faces=2^26,corners=2^28": lambda s: _with_header(s, faces=2**26, corners=2**28),
    "corners=2^28": lambda s: _with_header(s, corners=2**28),
    "tiny stream, vertices=2^26": lambda s: _tiny_stream(1, 2**26, 0, 0, 1),
    "tiny stream, 2^26 vertices x 2^24 frames": lambda s: _tiny_stream(2**24, 2**26, 24, 0, 1),
}


@pytest.mark.parametrize("case", sorted(ABSURD))
def test_absurd_counts_fail_fast(small_stream, case):
    """A header claiming huge counts (valid CRC, tiny payload) is refused at once: the child
    gets 2 s and 1 GiB more address space than the test process."""
    data = ABSURD[case](small_stream)
    assert len(data) < 1000
    res = run_isolated(lambda: _decode_outcome(data), timeout=2.0)
    assert res.kind == "returned", f"{case}: {res.kind} {res.value} {res.message}"
    kind, msg = res.value
    assert kind == "FormatError", f"{case}: {kind}: {msg}"
    assert res.seconds < 2.0


def test_many_claimed_vertices_fail_fast(small_stream):
    data = _with_header(small_stream, vertices=12_000)
    res = run_isolated(lambda: _decode_outcome(data), timeout=2.0)
    assert res.kind == "returned", f"{res.kind}: {res.message}"
    assert res.value[0] in ("FormatError", "ok"), res.value


# ------------------------------------------------------------------------------ fuzzing


@st.composite
def _mutations(draw):
    """A list of (chunk index, operation, position, byte) edits."""
    n = draw(st.integers(1, 4))
    return [
        (
            draw(st.integers(0, 5)),
            draw(st.sampled_from(["set", "xor", "insert", "delete", "truncate", "kind"])),
            draw(st.integers(0, 1 << 16)),
            draw(st.integers(0, 255)),
        )
        for _ in range(n)
    ]


@settings(
    max_examples=250,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(which=st.integers(0, 5), edits=_mutations())
def test_mutated_payloads_with_fixed_crcs(small_streams, which, edits):
    """Mutate chunk bytes, then re-frame with valid CRCs so the payload parsers see the damage:
    decode() gives a FormatError or a valid animation, nothing else (v1.0 and v1.1 streams)."""
    original = small_streams[which]
    chunks = [list(c) for c in _chunk_list(original)]
    for ci, op, pos, byte in edits:
        c = chunks[ci % len(chunks)]
        p = bytearray(c[2])
        i = pos % (len(p) + 1)
        if op == "set" and i < len(p):
            p[i] = byte
        elif op == "xor" and i < len(p):
            p[i] ^= byte or 1
        elif op == "insert":
            p.insert(i, byte)
        elif op == "delete" and i < len(p):
            del p[i]
        elif op == "truncate":
            del p[i:]
        elif op == "kind":
            c[byte % 2] = byte % 7  # chunk type or level
        c[2] = bytes(p)
    head = chunks[0][2]
    if len(head) >= 8 and chunks[0][0] == ChunkType.HEADER:
        frames, vertices = struct.unpack_from("<II", head)
        # huge outputs and the known-slow many-vertex case are tested above, not fuzzed
        assume(frames * vertices <= 1 << 20 and vertices <= 200)
    data = _assemble([tuple(c) for c in chunks], head=original[:8])
    try:
        out = segments.decode(data)
    except FormatError:
        return
    assert isinstance(out, Animation)
    info = read_stream_info(data)
    assert out.positions.dtype == np.float32
    assert out.positions.shape[1:] == (info.header.vertices, 3)
    assert out.frames == segments.plan_decode(data).frames
    assert np.all(np.isfinite(out.positions))
    out.validate()


@settings(max_examples=150, deadline=None)
@given(data=st.binary(min_size=0, max_size=300), minor=st.integers(0, VERSION_MINOR))
def test_random_bytes_after_a_valid_file_header(data, minor):
    kind, msg = _decode_outcome(write_file_header(minor) + data)
    assert kind == "FormatError", f"{kind}: {msg}"
