"""Format 1.2 overlapping segments (docs/format.md 10.9): no seam at segment boundaries, each
segment still decodes alone, the concatenation rule (cross-fade of the two decodes), prefixes,
seeking into cross-faded frames, and malformed overlap fields."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from codec import segments
from codec.animation import Animation
from codec.cli import main as cli_main
from codec.container import CHUNK_HEADER, read_stream_info
from codec.errors import FormatError
from codec.format import VERSION_MAJOR, VERSION_MINOR, ChunkType
from tests.conftest import tube

S, O, LEVELS = 32, 4, 3  # noqa: E741  (O is no multiple of 2^N = 8: ceil(O / step) per level)


@pytest.fixture(scope="module")
def anim() -> Animation:
    return tube(96, rings=4, segments=6)  # 26 vertices; segments of 32, 32, 32


@pytest.fixture(scope="module")
def stream(anim) -> bytes:
    return segments.encode(anim, kg=0.3, levels=LEVELS, segment_frames=S, overlap=O)


def _chunks(data: bytes) -> list[tuple[int, int, bytes]]:
    return [(int(c.type), c.level, c.payload) for c in read_stream_info(data).chunks]


def _assemble(chunks: list[tuple[int, int, bytes]], file_head: bytes) -> bytes:
    out = [file_head]
    for kind, level, payload in chunks:
        h = CHUNK_HEADER.pack(kind, level, 0, len(payload))
        out.append(h + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(h))))
    return b"".join(out)


def _velocity(ref: np.ndarray, dec: np.ndarray) -> np.ndarray:
    """Per-frame velocity error, percent: 100 ||(D_t - D_t-1) - (A_t - A_t-1)|| / ||A_t - E(A_t)||
    (frame 0: 0)."""
    a = ref.astype(np.float64)
    diff = a - dec.astype(np.float64)
    c = a - a.mean(axis=1, keepdims=True)
    extent = np.sqrt(np.einsum("tvc,tvc->t", c, c))
    dv = np.diff(diff, axis=0)
    out = np.zeros(len(a))
    out[1:] = 100.0 * np.sqrt(np.einsum("tvc,tvc->t", dv, dv)) / extent[1:]
    return out


def _units(data: bytes, seg) -> list[bytes]:
    return [data[u.offset : u.offset + u.length] for u in seg.units]


# ------------------------------------------------------------------------------ seams


def test_no_seam_at_the_boundaries(anim, stream):
    """The velocity error (the jump seen when played) at a boundary and over the cross-faded
    frames is not above the largest inside a segment; without overlap it is."""
    firsts = [S, 2 * S]
    near = np.zeros(anim.frames, dtype=bool)
    for f in firsts:
        near[f : f + O + 1] = True
    plain = segments.encode(anim, kg=0.3, levels=LEVELS, segment_frames=S, overlap=0)
    v0 = _velocity(anim.positions, segments.decode(plain, full_rate=True).positions)
    inside0 = v0[~near][1:]
    assert max(v0[f] for f in firsts) > inside0.max()  # the seam the overlap removes
    v = _velocity(anim.positions, segments.decode(stream, full_rate=True).positions)
    inside = v[~near][1:]
    assert v[near].max() <= inside.max()
    assert v[near].mean() <= 1.1 * inside.mean()
    assert len(plain) < len(stream) < (1 + O / S) * len(plain)  # at most O / S more frames coded


def test_stream_lists_the_overlap(stream):
    info = read_stream_info(stream)
    assert info.header.version == f"{VERSION_MAJOR}.{VERSION_MINOR}"
    assert [(s.first, s.frames, s.overlap, s.coded) for s in info.segments] == [
        (0, 32, O, 32 + O), (32, 32, O, 32 + O), (64, 32, 0, 32)
    ]
    for seg in info.segments:  # 1.2 units: the segment's own frames, every one of them
        assert seg.layered and [u.frames for u in seg.units] == [32] * len(seg.units)
    doc = info.to_dict()
    assert [s["overlap"] for s in doc["segments"]] == [O, O, 0]
    assert json.loads(json.dumps(doc)) == doc


def test_overlap_option(anim):
    assert segments.overlap_length(1000, 256) == segments.DEFAULT_OVERLAP_FRAMES
    assert segments.overlap_length(1000, 64) == 4  # at most S / 16
    assert segments.overlap_length(100, 8) == 0
    assert segments.overlap_length(100, 256, 16) == 0  # one segment: nothing to overlap
    assert segments.overlap_length(100, 32, 31) == 31
    for bad in (-1, 32, 40):
        with pytest.raises(ValueError, match="overlap"):
            segments.encode(anim, kg=1.0, levels=LEVELS, segment_frames=S, overlap=bad)


# ------------------------------------------------------------------------------ decoding


@pytest.mark.parametrize("full_rate, levels", [(True, None), (False, None), (False, 1),
                                               (True, 0), (False, 0)])
def test_segments_alone_and_the_concatenation_rule(stream, full_rate, levels):
    """decode_units gives a segment alone; the whole decode is the segments' own frames with
    the first ceil(O / step) of each later segment cross-faded with the previous segment's
    decode of them (docs/format.md 10.9)."""
    info = read_stream_info(stream)
    head = stream[: info.head]
    k = LEVELS if levels is None else levels
    step = 1 if full_rate else 1 << (LEVELS - k)
    whole = segments.decode(stream, full_rate=full_rate, levels=levels).positions
    parts, tail = [], None
    for seg in info.segments:
        alone = segments.decode_units(head, _units(stream, seg), levels=levels,
                                      full_rate=full_rate).positions
        coded = segments.decode_units(head, _units(stream, seg), levels=levels,
                                      full_rate=full_rate, overlap=True).positions
        own = -(-seg.frames // step)
        assert len(alone) == own and len(coded) == own + -(-seg.overlap // step)
        assert np.array_equal(coded[:own], alone)
        # each segment's decode is the v1.0 decode of its coded frames
        sub = segments.decode_segment(stream, info, seg, levels=k, full_rate=full_rate,
                                      overlap=True)
        assert np.array_equal(sub.positions, coded)
        head_frames = alone.copy()
        if tail is not None:
            n = len(tail)
            head_frames[:n] = segments.crossfade(tail, alone[:n], O, step)
            w = (np.arange(n) * step + 1.0) / (O + 1.0)  # the weights, written out
            ref = (1 - w)[:, None, None] * tail.astype(np.float64) + w[:, None, None] * alone[
                :n
            ].astype(np.float64)
            assert np.array_equal(head_frames[:n], ref.astype(np.float32))
            assert not np.array_equal(head_frames[:n], alone[:n])
        parts.append(head_frames)
        tail = coded[own:] if seg.overlap else None
    assert np.array_equal(np.concatenate(parts), whole)
    streamed = np.concatenate(list(segments.iter_decode(stream, full_rate=full_rate,
                                                        levels=levels)))
    assert np.array_equal(streamed, whole)


def test_prefixes_cross_fade_what_each_segment_holds(stream):
    """A prefix ending inside segment s+1's layers: every frame at full rate, each segment from
    the layers it holds (docs/format.md 11.6), the cross-faded frames blending segment s (all
    its layers) with segment s+1 (the layers present)."""
    info = read_stream_info(stream)
    head = stream[: info.head]
    seg0, seg1 = info.segments[:2]
    whole0 = segments.decode_units(head, _units(stream, seg0), overlap=True).positions
    alone0 = whole0[: seg0.frames]
    tail0 = whole0[seg0.frames :]
    assert len(tail0) == O
    for j, u in enumerate(seg1.units):
        prefix = stream[: u.offset + u.length]
        out = segments.decode(prefix)
        assert out.frames == 64 and out.fps == 24.0
        head1 = segments.decode_units(head, _units(stream, seg1)[: j + 1]).positions
        assert np.array_equal(out.positions[:32], alone0)
        assert np.array_equal(out.positions[32 + O :], head1[O:])
        assert np.array_equal(out.positions[32 : 32 + O],
                              segments.crossfade(tail0, head1[:O], O, 1))
    # a prefix ending with segment 0 complete: its own frames, no overlap frames
    end0 = seg0.units[-1]
    out = segments.decode(stream[: end0.offset + end0.length])
    assert out.frames == 32 and np.array_equal(out.positions, alone0)


def test_layer_kg_covers_the_coded_frames(anim, stream):
    """Each LAYER records the KG of its segment's coded frames (own and overlap) decoded from
    layers 0..j: what decode_units(..., overlap=True) gives."""
    from codec.metrics import kg_error

    info = read_stream_info(stream)
    head = stream[: info.head]
    for seg in info.segments:
        ref = anim.positions[seg.first : seg.first + seg.coded]
        for j, u in enumerate(seg.units):
            out = segments.decode_units(head, _units(stream, seg)[: j + 1], overlap=True)
            assert out.positions.shape == ref.shape
            assert kg_error(ref, out.positions) == pytest.approx(u.kg, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("lo, hi", [(32, 34), (33, 40), (35, 36), (36, 50), (30, 70),
                                    (64, 96), (68, 90), (0, 96)])
def test_seeking_into_cross_faded_frames(stream, lo, hi):
    """--frames A:B with A among a segment's first O frames decodes the previous segment too
    (its keep slice empty); the frames equal those of the whole decode."""
    for full_rate, levels in ((True, None), (False, None), (False, 1)):
        whole = segments.decode(stream, full_rate=full_rate, levels=levels)
        part = segments.decode(stream, full_rate=full_rate, levels=levels, frames=(lo, hi))
        step = 1 if full_rate else 1 << (LEVELS - (LEVELS if levels is None else levels))
        assert np.array_equal(part.positions, whole.positions[-(-lo // step) : -(-hi // step)])
    plan = segments.plan_decode(stream, frames=(lo, hi), full_rate=True)
    first = lo // S
    prev = lo % S < O and first > 0
    assert [s.index for s in plan.segments][0] == (first - 1 if prev else first)
    if prev:
        assert plan.keep[0] == slice(0, 0)


# ------------------------------------------------------------------------------ malformed


def _with_segment_bytes(stream: bytes, seg: int, at: int, value: bytes,
                        minor: int | None = None) -> bytes:
    """`stream` with bytes [at, at + len(value)) of segment `seg`'s SEGMENT payload replaced
    (CRC redone) and, if given, the file header's minor version."""
    chunks = _chunks(stream)
    n = 0
    for i, (kind, level, payload) in enumerate(chunks):
        if kind == ChunkType.SEGMENT:
            if n == seg:
                p = bytearray(payload)
                p[at : at + len(value)] = value
                chunks[i] = (kind, level, bytes(p))
            n += 1
    head = bytearray(stream[:8])
    if minor is not None:
        head[5] = minor
    return _assemble(chunks, bytes(head))


@pytest.mark.parametrize(
    "seg, at, value, minor, match",
    [
        (2, 14, struct.pack("<H", 4), None, "last segment"),
        (0, 14, struct.pack("<H", 32), None, "not below the segment length 32"),
        (1, 14, struct.pack("<H", 40), None, "not below the segment length"),
        (0, 14, struct.pack("<H", 4), 1, "needs format 1.2"),
        (0, 13, b"\x01", None, "reserved"),
    ],
)
def test_bad_overlap_fields(stream, seg, at, value, minor, match):
    data = _with_segment_bytes(stream, seg, at, value, minor)
    info = read_stream_info(stream)
    chunk = info.segments[seg].chunks[0]
    with pytest.raises(FormatError, match=match) as exc:
        segments.decode(data)
    assert exc.value.chunk == f"SEGMENT {seg}"
    want = chunk.offset + CHUNK_HEADER.size + (14 if at == 14 else 12)
    assert exc.value.offset == want, str(exc.value)
    # the same checks on a segment decoded alone from its units
    head = data[: info.head]
    units = [data[u.offset : u.offset + u.length] for u in info.segments[seg].units]
    with pytest.raises(FormatError, match=match) as exc:
        segments.decode_units(head, units)
    assert exc.value.offset is not None and "SEGMENT" in str(exc.value.chunk)


def test_v11_streams_keep_decoding_without_overlap():
    """A 1.1 stream (no overlap field) decodes as before: the golden v1.1 segmented stream
    concatenates its segments' decodes edge to edge."""
    from tests.golden.make_golden import GOLDEN_DIR

    data = (GOLDEN_DIR / "v1.1" / "tube-segments-s16-kg1.mwv").read_bytes()
    info = read_stream_info(data)
    assert info.header.version == "1.1" and all(s.overlap == 0 for s in info.segments)
    head = data[: info.head]
    parts = [segments.decode_units(head, _units(data, s), full_rate=True).positions
             for s in info.segments]
    assert np.array_equal(np.concatenate(parts), segments.decode(data, full_rate=True).positions)


# ------------------------------------------------------------------------------ command line


def test_cli_overlap(tmp_path, capsys, anim):
    from codec.io import read_animation, write_animation

    src = tmp_path / "in.npz"
    write_animation(anim, src)
    out = tmp_path / "o.mwv"
    assert cli_main(["encode", str(src), str(out), "--kg", "0.5", "--levels", "3",
                     "--segment-frames", "32", "--overlap", "4", "-q"]) == 0
    capsys.readouterr()
    assert cli_main(["info", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [s["overlap"] for s in doc["segments"]] == [4, 4, 0]
    data = out.read_bytes()
    whole = segments.decode(data, full_rate=True).positions
    for target in ("part.pc2", "part.npz"):  # segment by segment, and whole
        dst = tmp_path / target
        assert cli_main(["decode", str(out), str(dst), "--frames", "33:40", "--full-rate"]) == 0
        assert "7 frames" in capsys.readouterr().out
        back = read_animation(dst, mesh=src) if target.endswith(".pc2") else read_animation(dst)
        assert np.allclose(back.positions, whole[33:40], atol=1e-5)
    assert cli_main(["encode", str(src), str(tmp_path / "bad.mwv"), "--kg", "0.5",
                     "--levels", "3", "--segment-frames", "32", "--overlap", "32", "-q"]) == 2
    assert "overlap" in capsys.readouterr().err
