"""Format v1.1 segments (codec/segments.py, docs/format.md 10): segments decode alone and
together, every unit prefix decodes, seeking, rate targets over segments, parallel encoding,
malformed segment structure, and the encoder's memory on a long generated sequence."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest

from codec import segments
from codec.animation import Animation
from codec.cli import main as cli_main
from codec.container import (
    CHUNK_HEADER,
    STREAM_HEADER_V11,
    plan_segments,
    read_stream_info,
)
from codec.errors import FormatError
from codec.format import ChunkType
from codec.metrics import kg_error, max_error
from tests.conftest import lowrank_animation, run_isolated, tube

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def long_anim() -> Animation:
    return tube(45, rings=4, segments=6)  # 26 vertices; S = 8 at 3 levels: 8, 8, 8, 8, 13


@pytest.fixture(scope="module")
def stream(long_anim) -> bytes:
    # the v1.1 layout (LF and DETAIL chunks); format 1.2's layers: tests/test_layers.py
    return segments.encode(long_anim, kg=0.5, levels=3, segment_frames=8, layers=False)


def _chunks(data: bytes) -> list[tuple[int, int, bytes]]:
    return [(int(c.type), c.level, c.payload) for c in read_stream_info(data).chunks]


def _assemble(chunks: list[tuple[int, int, bytes]], head: bytes) -> bytes:
    out = [head]
    for kind, level, payload in chunks:
        h = CHUNK_HEADER.pack(kind, level, 0, len(payload))
        out.append(h + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(h))))
    return b"".join(out)


# ------------------------------------------------------------------------------ structure


def test_segmentation_rule():
    assert plan_segments(10, 16) == [(0, 10)]
    assert plan_segments(16, 16) == [(0, 16)]
    assert plan_segments(31, 16) == [(0, 31)]  # the last segment takes the remainder
    assert plan_segments(32, 16) == [(0, 16), (16, 16)]
    assert plan_segments(50, 16) == [(0, 16), (16, 16), (32, 18)]
    assert segments.segment_length(1000, 4) == 256
    assert segments.segment_length(1000, 9) == 512  # rounded up to a multiple of 2^N
    assert segments.segment_length(10, 4, 12) == 12  # one segment: any length >= T
    with pytest.raises(ValueError, match="multiple of 2\\^4"):
        segments.segment_length(100, 4, 24)
    with pytest.raises(ValueError):
        segments.segment_length(100, 4, 0)


def test_stream_lists_segments_and_units(long_anim, stream):
    info = read_stream_info(stream)
    h = info.header
    assert (h.version, h.frames, h.segment_frames, h.levels) == ("1.1", 45, 8, 3)
    assert [(s.first, s.frames) for s in info.segments] == plan_segments(45, 8)
    assert [s.details for s in info.segments] == [3] * 5
    pos = info.head
    assert info.chunks[1].offset + info.chunks[1].length == pos
    for seg in info.segments:  # units tile the stream in file order
        for u in seg.units:
            assert u.offset == pos
            pos += u.length
            assert u.frames == -(-seg.frames // (1 << (3 - u.level)))
    assert pos == len(stream)
    doc = info.to_dict()
    assert doc["segment_frames"] == 8 and doc["head"] == {"offset": 0, "length": info.head}
    seg1 = doc["segments"][1]
    assert (seg1["first_frame"], seg1["frames"]) == (8, 8)
    assert seg1["start_time"] == pytest.approx(8 / long_anim.fps)
    assert [u["level"] for u in seg1["units"]] == [0, 1, 2, 3]
    assert json.loads(json.dumps(doc)) == doc


def test_one_segment_keeps_v10_levels(long_anim):
    data = segments.encode(long_anim, kg=0.5, levels=3, layers=False)  # T = 45 <= 256
    info = read_stream_info(data)
    assert len(info.segments) == 1
    lf = next(c for c in info.chunks if c.type == ChunkType.LF)
    assert info.levels[0].offset == 0 and info.levels[0].length == lf.offset + lf.length
    for lv in info.levels:
        assert segments.decode(data[: lv.offset + lv.length]).frames == lv.frames


# ------------------------------------------------------------------------------ decoding


def test_segments_decode_alone_and_concatenate_to_the_whole(long_anim, stream):
    info = read_stream_info(stream)
    head = stream[: info.head]
    for full_rate in (True, False):
        whole = segments.decode(stream, full_rate=full_rate)
        parts = []
        for seg in info.segments:
            units = [stream[u.offset : u.offset + u.length] for u in seg.units]
            alone = segments.decode_units(head, units, full_rate=full_rate)
            parts.append(alone.positions)
            seek = segments.decode(stream, frames=(seg.first, seg.stop), full_rate=full_rate)
            assert np.array_equal(seek.positions, alone.positions)
        assert np.array_equal(np.concatenate(parts), whole.positions)
        streamed = list(segments.iter_decode(stream, full_rate=full_rate))
        assert np.array_equal(np.concatenate(streamed), whole.positions)
    assert whole.fps == long_anim.fps and whole.frames == 45  # all details: full rate


def test_every_unit_prefix_decodes(stream):
    info = read_stream_info(stream)
    seen = 0
    for seg in info.segments:
        for u in seg.units:
            prefix = stream[: u.offset + u.length]
            step = 1 << (3 - u.level)
            frames = sum(-(-s.frames // step) for s in info.segments[: seg.index + 1])
            out = segments.decode(prefix)
            assert out.frames == frames and out.fps == pytest.approx(24.0 / step)
            full = segments.decode(prefix, full_rate=True)
            assert full.frames == seg.stop
            # at full rate, every segment of the prefix applies the common level's details
            ref = segments.decode(stream, full_rate=True, levels=u.level, frames=(0, seg.stop))
            assert np.array_equal(full.positions[: seg.first], ref.positions[: seg.first])
            seen += 1
    assert seen == 5 * 4
    # a prefix ending between a SEGMENT chunk and its LF is not a unit boundary
    seg2 = info.segments[2]
    cut = seg2.chunks[0].offset + seg2.chunks[0].length
    with pytest.raises(FormatError, match="segment 2"):
        segments.decode(stream[:cut])


def test_seeking_at_lower_levels(long_anim, stream):
    lv1 = segments.decode(stream, levels=1)  # 1 detail level: every 4th original frame
    part = segments.decode(stream, levels=1, frames=(10, 30))
    # frames standing at original frames 12, 16, 20, 24, 28
    assert np.array_equal(part.positions, lv1.positions[3:8])
    full = segments.decode(stream, full_rate=True)
    part = segments.decode(stream, full_rate=True, frames=(7, 9))
    assert np.array_equal(part.positions, full.positions[7:9])


@pytest.mark.parametrize("frames", [(0, 46), (-1, 5), (5, 5), (30, 10)])
def test_frames_outside_the_animation(stream, frames):
    with pytest.raises(ValueError, match="outside the animation"):
        segments.decode(stream, frames=frames)


def test_frames_beyond_a_prefix(stream):
    info = read_stream_info(stream)
    prefix = stream[: info.segments[1].units[-1].offset + info.segments[1].units[-1].length]
    assert segments.decode(prefix, frames=(0, 16), full_rate=True).frames == 16
    with pytest.raises(FormatError, match="holds frames 0:16"):
        segments.decode(prefix, frames=(10, 20))


def test_v10_streams_decode_with_the_segment_api(long_anim):
    from codec.coder import decode, encode

    data = encode(long_anim, kg=0.5, levels=3)
    info = read_stream_info(data)
    assert info.header.version == "1.0" and len(info.segments) == 1
    assert np.array_equal(segments.decode(data).positions, decode(data).positions)
    part = segments.decode(data, full_rate=True, frames=(5, 9))
    assert np.array_equal(part.positions, decode(data, full_rate=True).positions[5:9])


# ------------------------------------------------------------------------------ rate targets


def test_kg_target_holds_for_the_whole_stream(long_anim, stream):
    out = segments.decode(stream, full_rate=True)
    err = kg_error(long_anim.positions, out.positions)
    assert 0.35 <= err <= 0.5
    for first, count in plan_segments(45, 8):  # and per segment
        sl = slice(first, first + count)
        assert kg_error(long_anim.positions[sl], out.positions[sl]) <= 0.5


def test_max_error_and_bpvf_targets(long_anim):
    data = segments.encode(long_anim, max_error=2e-3, levels=3, segment_frames=8)
    out = segments.decode(data, full_rate=True)
    assert max_error(long_anim.positions, out.positions) <= 2e-3
    data = segments.encode(long_anim, bpvf=8.0, levels=3, segment_frames=16)
    assert len(read_stream_info(data).segments) == 2
    rate = 8.0 * len(data) / (45 * 26)
    assert rate == pytest.approx(8.0, rel=0.05)

def test_an_unreachable_bpvf_is_stated_for_the_whole_stream(long_anim):
    from codec.coder import RateUnreachable

    # the message quotes the target asked for, not a segment's adjusted share of it, and
    # the smallest stream of the whole animation; the same from worker processes
    for jobs in (1, 2):
        with pytest.raises(RateUnreachable) as info:
            segments.encode(long_anim, bpvf=0.1, levels=3, segment_frames=16, jobs=jobs,
                            keep_face_order=True)  # the margins below: ADJACENCY's head
        exc = info.value
        assert str(exc).startswith("bpvf 0.1 is below the smallest stream of this animation")
        assert exc.bpvf == 0.1 and exc.estimated
        assert exc.smallest_bpvf > 0.1
        # a little above the stated smallest size is reachable
        data = segments.encode(
            long_anim, bpvf=1.3 * exc.smallest_bpvf, levels=3, segment_frames=16,
            keep_face_order=True,
        )
        assert 8.0 * len(data) / (45 * 26) <= 1.3 * exc.smallest_bpvf * 1.01
    # one segment: exact (the v1.0 encoder's own smallest stream plus the SEGMENT chunk)
    with pytest.raises(RateUnreachable) as info:
        segments.encode(long_anim, bpvf=0.1, levels=3)
    assert not info.value.estimated and "about" not in str(info.value)


def test_bpvf_segments_search_from_the_first_segments_result(long_anim):
    from codec import coder

    # a search started where the same frames' search ended lands at once
    anim = lowrank_animation(40, 1)
    calls: list[float] = []
    measured = coder._KgSearch.measured

    def counting(self, kg, *args, **kwargs):  # counts the kg-mode encodes of real searches
        calls.append(kg)
        return measured(self, kg, *args, **kwargs)

    coder._KgSearch.measured = counting
    try:
        data, hint = coder.encode_searched(anim, bpvf=3.0)
        first = len(calls)
        calls.clear()
        again, _ = coder.encode_searched(anim, bpvf=3.0, search_hint=hint)
    finally:
        coder._KgSearch.measured = measured
    assert hint is not None and not hint.short and hint.basis
    assert first >= 3 and len(calls) == 1 and again == data
    # the segments: the same bytes whatever the number of jobs (every segment after the
    # first starts from segment 0's result, not from whichever finished last)
    # (v1.1: these 26-vertex segments are near their smallest stream, where 1.2's layer
    # heads, 12 bytes a layer, are 10 % of the size; 1.2's bpvf: tests/test_layers.py)
    opts = {"levels": 3, "segment_frames": 8, "layers": False}
    one = segments.encode(long_anim, bpvf=12.0, **opts)
    assert segments.encode(long_anim, bpvf=12.0, jobs=2, **opts) == one
    assert 8.0 * len(one) / (45 * 26) == pytest.approx(12.0, rel=0.05)


def test_bpvf_above_the_finest_stream_is_reported(tmp_path, capsys, long_anim):
    from codec.io import write_animation

    ended: list = []
    data = segments.encode(long_anim, bpvf=200.0, levels=3, segment_frames=16, searched=ended)
    assert 8.0 * len(data) / (45 * 26) < 100.0  # float32 precision costs less than asked
    assert len(ended) == 2 and all(h.short for h in ended)
    fine: list = []
    # overlap 0: with the default (1 frame at S = 16) segment 0's 17 frames of 26 vertices
    # have no stream within 2 % under their share (332 bytes; 344 without overlap)
    # (keep_face_order: these byte margins are those of ADJACENCY's 143-byte connectivity)
    segments.encode(long_anim, bpvf=8.0, levels=3, segment_frames=16, searched=fine, overlap=0,
                    keep_face_order=True)
    assert not any(h.short for h in fine)
    src = tmp_path / "in.npz"
    write_animation(long_anim, src)
    args = ["encode", str(src), str(tmp_path / "o.mwv"), "--levels", "3", "-q"]
    assert cli_main([*args, "--bpvf", "200", "--segment-frames", "16"]) == 0
    assert "note: smaller than the --bpvf 200 asked (2 of 2 segments)" in capsys.readouterr().out
    assert cli_main([*args, "--bpvf", "8"]) == 0
    assert "note:" not in capsys.readouterr().out


@pytest.mark.parametrize("levels", [-1, 25, 99])
def test_levels_outside_the_format_are_refused(long_anim, levels):
    with pytest.raises(ValueError, match=f"levels must lie in 0..24 .*got {levels}"):
        segments.encode(long_anim, kg=0.5, levels=levels)


def test_basis_segments(long_anim):
    anim = lowrank_animation(40, 1)
    data = segments.encode(anim, kg=0.5, levels=3, segment_frames=16)
    info = read_stream_info(data)
    assert all(s.basis for s in info.segments)
    assert kg_error(anim.positions, segments.decode(data, full_rate=True).positions) <= 0.5


def test_parallel_encoding_gives_the_same_bytes(long_anim, stream):
    done: list[float] = []
    data = segments.encode(
        long_anim, kg=0.5, levels=3, segment_frames=8, jobs=2, progress=done.append,
        layers=False,
    )
    assert data == stream
    assert done[-1] == 1.0 and len(done) == 5


def test_encode_to_streams_to_a_file(tmp_path, long_anim, stream):
    path = tmp_path / "out.mwv"
    done: list[float] = []
    with open(path, "wb") as f:
        size = segments.encode_to(
            segments.AnimationSource(long_anim), f, kg=0.5, levels=3, segment_frames=8,
            progress=done.append, layers=False,
        )
    assert size == path.stat().st_size == len(stream)
    # in one process the coder's progress within each segment comes through, in order
    assert len(done) > 5 and done == sorted(done) and done[-1] == 1.0
    assert path.read_bytes() == stream


# ------------------------------------------------------------------------------ malformed


def _orders(stream: bytes) -> dict[str, list[tuple[int, int, bytes]]]:
    ch = _chunks(stream)
    head, body = ch[:2], ch[2:]
    per = [body[i : i + 4] for i in range(0, len(body), 4)]  # SEGMENT, LF, DETAIL 1..3

    def seg(i: int, index: int | None = None, first: int | None = None, count: int | None = None,
            flags: int | None = None) -> tuple[int, int, bytes]:
        p = bytearray(per[i][0][2])
        for at, val in ((0, index), (4, first), (8, count)):
            if val is not None:
                p[at : at + 4] = struct.pack("<I", val)
        if flags is not None:
            p[12] = flags
        return (int(ChunkType.SEGMENT), 0, bytes(p))

    flat = [c for group in per for c in group]
    return {
        "segment 1 missing": head + per[0] + per[2] + per[3] + per[4],
        "segments swapped": head + per[0] + per[2] + per[1] + per[3] + per[4],
        "segment duplicated": head + per[0] + per[0] + per[1] + per[2] + per[3] + per[4],
        "segment index repeated": head + per[0] + [seg(1, index=0)] + per[1][1:] + per[2],
        "segment index beyond": head + flat + [seg(4, index=5)] + per[4][1:],
        "first frame overlaps": head + per[0] + [seg(1, first=7)] + per[1][1:],
        "first frame leaves a hole": head + per[0] + [seg(1, first=9)] + per[1][1:],
        "count too long": head + per[0] + [seg(1, count=9)] + per[1][1:],
        "last count short": head + [c for g in per[:4] for c in g] + [seg(4, count=12)]
        + per[4][1:],
        "unknown segment flags": head + per[0] + [seg(1, flags=2)] + per[1][1:],
        "lf without segment": head + per[0] + per[1][1:],
        "lf first": head + [per[0][1], per[0][0]] + per[0][2:],
        "segment chunk missing at start": head + per[0][1:] + per[1],
        "detail before lf": head + [per[0][0], per[0][2], per[0][1], per[0][3]],
        "detail skipped": head + [per[0][0], per[0][1], per[0][3]] + per[1],
        "segment before the details": head + per[0][:2] + per[1],
        "extra detail": head + per[0] + [(int(ChunkType.DETAIL), 4, per[0][3][2])],
        "connectivity repeated": head + per[0] + [head[1]] + per[1],
        "header repeated": head + per[0] + [head[0]] + per[1],
        "segment with a level": head + per[0] + [(per[1][0][0], 1, per[1][0][2])] + per[1][1:],
        "segment payload short": head + per[0] + [(per[1][0][0], 0, per[1][0][2][:15])]
        + per[1][1:],
        "trailing chunk": head + flat + [per[0][3]],
    }


def test_malformed_segment_structure_is_a_format_error(stream):
    file_head = stream[:8]
    for name, chunks in _orders(stream).items():
        data = _assemble(chunks, file_head)
        with pytest.raises(FormatError, match="chunk .*byte offset") as exc:
            segments.decode(data)
        assert exc.value.offset is not None, name


def test_v11_header_checks(stream):
    ch = _chunks(stream)
    values = list(STREAM_HEADER_V11.unpack(ch[0][2]))
    for field, value, match in (
        (8, 1, "header flags"),  # basis flag set in a v1.1 HEADER
        (9, 12, "segment length"),  # not a multiple of 2^3
        (9, 0, "segment length"),
    ):
        bad = list(values)
        bad[field] = value
        data = _assemble([(1, 0, STREAM_HEADER_V11.pack(*bad)), *ch[1:]], stream[:8])
        with pytest.raises(FormatError, match=match):
            segments.decode(data)
    # a 28-byte (v1.0) HEADER in a v1.1 stream
    data = _assemble([(1, 0, ch[0][2][:28]), *ch[1:]], stream[:8])
    with pytest.raises(FormatError, match="header payload"):
        segments.decode(data)
    # S that differs from the segments' actual length
    bad = list(values)
    bad[9] = 16
    data = _assemble([(1, 0, STREAM_HEADER_V11.pack(*bad)), *ch[1:]], stream[:8])
    with pytest.raises(FormatError, match="segmentation"):
        segments.decode(data)


def test_decode_units_checks_its_segment(stream):
    info = read_stream_info(stream)
    head = stream[: info.head]
    seg = info.segments[3]
    units = [stream[u.offset : u.offset + u.length] for u in seg.units]
    assert segments.decode_units(head, units, levels=1).frames == 2
    with pytest.raises(FormatError):
        segments.decode_units(head, units[1:])  # no SEGMENT chunk
    with pytest.raises(FormatError):
        segments.decode_units(stream[: info.head - 1], units)
    wrong = bytearray(units[0])
    wrong[12:16] = struct.pack("<I", 25)  # first frame of segment 3 is 24
    wrong[24:28] = struct.pack("<I", zlib.crc32(bytes(wrong[:24])))
    with pytest.raises(FormatError, match="segment 3"):
        segments.decode_units(head, [bytes(wrong), *units[1:]])


def test_a_head_claiming_millions_of_segments_fails_fast(stream):
    """2^24 frames in segments of 1 (0 levels): decode_units must not list the segments."""
    info = read_stream_info(stream)
    ch = _chunks(stream)
    values = list(STREAM_HEADER_V11.unpack(ch[0][2]))
    values[0], values[6], values[9] = 1 << 24, 0, 1  # frames, levels, S
    head = _assemble([(1, 0, STREAM_HEADER_V11.pack(*values)), ch[1]], stream[:8])
    seg = info.segments[3]
    units = [stream[u.offset : u.offset + u.length] for u in seg.units]
    res = run_isolated(lambda: _outcome(lambda: segments.decode_units(head, units)), timeout=5)
    assert res.kind == "returned", res.message
    assert res.value[0] == "FormatError", res.value


def test_many_tiny_segments_cannot_claim_a_huge_output():
    """100 segments of 1024 frames x 4096 vertices, each a zero band (a few dozen bytes): every
    segment passes its own size bound, the frames present do not (docs/format.md 10.1)."""
    from codec.animation import Faces
    from codec.coder import BAND_HEADER
    from codec.connectivity import encode_connectivity
    from codec.container import StreamHeader, write_file_header, write_header, write_segment
    from codec.format import Scheme, SpatialMode

    n, t_s, v = 100, 1024, 4096
    h = StreamHeader(n * t_s, v, 0, 0, 30.0, Scheme.S42, 0, SpatialMode.NONE, version="1.1",
                     segment_frames=t_s)
    lf = BAND_HEADER.pack(1, 0, 0, 0, 1.0, 1.0, 1.0) + struct.pack("<II", 0, 0)  # BASIS, K = 0
    chunks = [(1, 0, write_header(h)), (2, 0, encode_connectivity(Faces.from_lists([]), 1))]
    for i in range(n):
        chunks += [(5, 0, write_segment(i, i * t_s, t_s, False)), (3, 0, lf)]
    data = _assemble(chunks, write_file_header(1))
    assert len(data) < 10_000
    one = _assemble(chunks[:4], write_file_header(1))  # the prefix holding segment 0
    assert segments.decode(one).frames == t_s  # a single such segment is fine
    res = run_isolated(lambda: _outcome(lambda: segments.decode(data)), timeout=5)
    assert res.kind == "returned", res.message
    assert res.value[0] == "FormatError" and "vertex-frames" in res.value[1], res.value


def _outcome(fn):
    try:
        fn()
    except FormatError as exc:
        return "FormatError", str(exc)
    except Exception as exc:
        return type(exc).__name__, str(exc)
    return "ok", ""


# ------------------------------------------------------------------------------ command line


def test_cli_segments_and_frames(tmp_path, capsys, long_anim):
    from codec.io import read_animation, write_animation

    src = tmp_path / "in.npz"
    write_animation(long_anim, src)
    out = tmp_path / "out.mwv"
    args = ["encode", str(src), str(out), "--kg", "0.5", "--levels", "3", "-q"]
    assert cli_main([*args, "--segment-frames", "8", "--jobs", "1"]) == 0
    assert "5 segment(s) of 8" in capsys.readouterr().out
    assert cli_main(["info", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [s["first_frame"] for s in doc["segments"]] == [0, 8, 16, 24, 32]
    for target in ("part.pc2", "part", "part.npz"):
        dst = tmp_path / target
        assert cli_main(["decode", str(out), str(dst), "--frames", "10:20", "--full-rate"]) == 0
        assert "10 frames" in capsys.readouterr().out
        back = read_animation(dst, mesh=src) if target.endswith(".pc2") else read_animation(dst)
        ref = segments.decode(out.read_bytes(), full_rate=True).positions[10:20]
        assert np.allclose(back.positions, ref, atol=1e-5)
    assert cli_main(["decode", str(out), str(tmp_path / "x.npz"), "--frames", "40:50"]) == 2
    assert "outside the animation" in capsys.readouterr().err
    assert cli_main(["decode", str(out), str(tmp_path / "x.npz"), "--frames", "abc"]) == 2
    assert "A:B" in capsys.readouterr().err
    assert cli_main([*args, "--segment-frames", "12"]) == 2
    assert "multiple of 2^3" in capsys.readouterr().err
    assert cli_main(["encode", str(src), str(out), "--levels", "99", "-q"]) == 2
    assert "levels must lie in 0..24" in capsys.readouterr().err
    low = ["encode", str(src), str(out), "--bpvf", "0.01", "--levels", "3", "-q"]
    assert cli_main([*low, "--segment-frames", "8"]) == 2
    err = capsys.readouterr().err
    assert "error: bpvf 0.01 is below the smallest stream of this animation, about" in err


# ------------------------------------------------------------------------------ memory

_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from codec.sample import sample_animation
    from codec import segments

    frames, seg = int(sys.argv[1]), int(sys.argv[2])
    base = sample_animation(frames=64, rings=8, segments=12)
    period = base.positions.shape[0]

    class Generated:
        # a long sequence made on demand: the sample played forward and back, drifting
        frames = frames
        vertices = base.vertices
        faces = base.faces
        fps = 30.0

        def read(self, start, stop):
            t = np.arange(start, stop)
            k = t % (2 * period - 2)
            k = np.where(k < period, k, 2 * period - 2 - k)
            drift = (0.001 * t)[:, None, None].astype(np.float32)
            return base.positions[k] + drift

    with open(sys.argv[3], "wb") as f:
        size = segments.encode_to(Generated(), f, kg=0.3, segment_frames=seg)
    # VmHWM: this process's own peak (ru_maxrss would include the forking parent's peak)
    status = open("/proc/self/status").read()
    peak = int(status.split("VmHWM:")[1].split()[0]) * 1024
    print(size, peak)
    """
)


def test_long_generated_sequence_encodes_within_the_memory_bound(tmp_path):
    """5120 frames of a 98-vertex mesh, encoded in a fresh process segment by segment: its
    peak RSS (VmHWM) stays under 4x the float32 size of one segment + 250 MB."""
    frames, seg = 5120, 256
    out = tmp_path / "long.mwv"
    res = subprocess.run(
        [sys.executable, "-c", _CHILD, str(frames), str(seg), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    size, peak = (int(x) for x in res.stdout.split())
    info = read_stream_info(out.read_bytes())
    assert size == out.stat().st_size and len(info.segments) == frames // seg
    bound = 4 * seg * info.header.vertices * 3 * 4 + 250 * 2**20
    assert peak <= bound, f"peak RSS {peak / 2**20:.0f} MB > bound {bound / 2**20:.0f} MB"


def test_layered_bpvf_stops_when_a_round_repeats_its_stream(monkeypatch, long_anim):
    """Above the finest stream (short of the share on every search), a layered segment's
    bpvf rounds (the layers' bytes taken off the share) give the same v1.0 stream again:
    one repeat ends them (was LAYERED_BPVF_ROUNDS encodes per segment), same bytes."""
    from codec import coder

    real = coder.encode_searched
    calls: list[tuple[int, bytes]] = []

    def counted(anim, **kw):
        data, ended = real(anim, **kw)
        calls.append((anim.frames, data))
        return data, ended

    monkeypatch.setattr(coder, "encode_searched", counted)
    data = segments.encode(long_anim, bpvf=200.0, levels=3, segment_frames=16)
    per_segment = [n for n, _ in calls]
    assert per_segment == [17, 17, 29, 29]  # the search, then one round that repeats it
    assert calls[0][1] == calls[1][1] and calls[2][1] == calls[3][1]
    assert segments.decode(data).frames == 45
