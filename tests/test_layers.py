"""Format 1.2 quality layers (docs/format.md 11, codec/layers.py): every layer prefix decodes
to every frame with the KG the stream records, the last one to the v1.1 stream's result; cut
prefixes, layer selection, units, the order and error rules."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from codec import segments
from codec.animation import Animation
from codec.container import CHUNK_HEADER, LAYER_HEAD, read_stream_info, write_chunk
from codec.errors import FormatError
from codec.format import VERSION_MAJOR, VERSION_MINOR, ChunkType, LayerKind
from codec.layers import LAYER_STEP
from codec.metrics import kg_error
from tests.conftest import lowrank_animation, need_data, tube

CURRENT = f"{VERSION_MAJOR}.{VERSION_MINOR}"
"""The format version the encoder writes (1.2 and later have quality layers)."""

GOLDEN = Path(__file__).resolve().parent / "golden"


@pytest.fixture(scope="module")
def basis_anim() -> Animation:
    return lowrank_animation(40, 3)


@pytest.fixture(scope="module")
def basis_stream(basis_anim) -> bytes:
    data = segments.encode(basis_anim, kg=0.2, levels=3)
    assert read_stream_info(data).segments[0].basis
    return data


@pytest.fixture(scope="module")
def multi_anim() -> Animation:
    return tube(45, rings=4, segments=6)


@pytest.fixture(scope="module")
def multi_stream(multi_anim) -> bytes:
    # no overlap (docs/format.md 10.9): each segment's layers decode to its own frames alone
    # (tests/test_segments_overlap.py covers overlapping layered segments)
    return segments.encode(multi_anim, kg=0.5, levels=3, segment_frames=16, overlap=0)


def _reframe(chunks: list[tuple[int, int, bytes]], head: bytes) -> bytes:
    out = [head]
    for kind, level, payload in chunks:
        h = CHUNK_HEADER.pack(kind, level, 0, len(payload))
        out.append(h + payload + struct.pack("<I", zlib.crc32(payload, zlib.crc32(h))))
    return b"".join(out)


def _check_layers(anim: Animation, data: bytes) -> int:
    """Every layer prefix of every segment decodes to all its frames with the recorded KG,
    non-increasing; returns the number of prefixes checked."""
    info = read_stream_info(data)
    assert info.header.version == CURRENT
    checked = 0
    for seg in info.segments:
        assert seg.layered and len(seg.units) == seg.layers >= 2
        ref = anim.positions[seg.first : seg.stop]
        kgs = []
        for j, u in enumerate(seg.units):
            assert u.level == j and u.frames == seg.frames
            assert u.bytes == info.head + sum(x.length for x in seg.units[: j + 1])
            head = data[: info.head]
            units = [data[x.offset : x.offset + x.length] for x in seg.units[: j + 1]]
            out = segments.decode_units(head, units)
            assert out.positions.shape == ref.shape and out.fps == anim.fps
            measured = kg_error(ref, out.positions)
            assert u.kg is not None and measured == pytest.approx(u.kg, rel=1e-6, abs=1e-9)
            same = segments.decode(data, layers=j + 1, frames=(seg.first, seg.stop))
            assert np.array_equal(same.positions, out.positions)
            kgs.append(u.kg)
            checked += 1
        assert all(a >= b for a, b in zip(kgs, kgs[1:], strict=False)), kgs
    return checked


def test_every_basis_layer_prefix_decodes_with_its_kg(basis_anim, basis_stream):
    info = read_stream_info(basis_stream)
    seg = info.segments[0]
    kinds = {u.kind for u in seg.units}
    assert kinds == {"BASIS"} and len(seg.units) >= 3
    assert _check_layers(basis_anim, basis_stream) == len(seg.units)
    # the first layer is a real, coarser animation; the last the target
    assert seg.units[0].kg > 2 * seg.units[-1].kg
    assert seg.units[-1].kg <= 0.2


def test_last_layer_is_the_v11_stream(basis_anim, basis_stream, multi_anim, multi_stream):
    for anim, data, opts in (
        (basis_anim, basis_stream, {"kg": 0.2, "levels": 3}),
        (multi_anim, multi_stream, {"kg": 0.5, "levels": 3, "segment_frames": 16, "overlap": 0}),
    ):
        old = segments.encode(anim, layers=False, **opts)
        assert read_stream_info(old).header.version == "1.1"
        want = segments.decode(old, full_rate=True).positions
        assert np.array_equal(segments.decode(data).positions, want)


def test_plain_and_basis_segments(multi_anim, multi_stream):
    info = read_stream_info(multi_stream)
    assert len(info.segments) == 2
    _check_layers(multi_anim, multi_stream)
    for seg in info.segments:
        kinds = [u.kind for u in seg.units]
        if seg.basis:
            assert kinds[0] == "BASIS"
        else:  # temporal levels as quality layers
            assert kinds == ["BAND"] * 4
            # and a plain prefix still decodes at its lower frame rate
            k = 1
            rng = (seg.first, seg.stop)
            sub = segments.decode(multi_stream, layers=k + 1, levels=k, frames=rng)
            assert sub.frames == -(-seg.frames // 4)


def test_real_sequence_layers(real_data):
    from benchmarks.objload import load_sequence

    anim = load_sequence(need_data("walking-cat"))
    data = segments.encode(anim)
    assert _check_layers(anim, data) >= 3
    final = segments.decode(data).positions
    assert kg_error(anim.positions, final) <= 0.1


def test_info_lists_layers(basis_stream):
    doc = read_stream_info(basis_stream).to_dict()
    assert doc["version"] == CURRENT
    seg = doc["segments"][0]
    assert seg["layers"] == len(seg["units"])
    for u in seg["units"]:
        assert set(u) >= {"level", "offset", "length", "kind", "kg", "bytes", "frames", "fps"}
    assert seg["units"][-1]["bytes"] == len(basis_stream)


def test_cut_inside_a_layer_decodes_to_the_last_complete_layer(basis_stream):
    info = read_stream_info(basis_stream)
    units = info.segments[0].units
    for j in range(1, len(units)):
        for cut in (units[j].offset + 1, units[j].offset + units[j].length - 1):
            with pytest.raises(FormatError):
                segments.decode(basis_stream[:cut])
            got = segments.decode(basis_stream[:cut], partial=True)
            want = segments.decode(basis_stream, layers=j)
            assert np.array_equal(got.positions, want.positions)
    # inside layer 0 (or right after the SEGMENT chunk): nothing to decode yet
    with pytest.raises(FormatError, match="segment 0"):
        segments.decode(basis_stream[: units[0].offset + 30], partial=True)


def test_layers_argument(basis_stream):
    n = len(read_stream_info(basis_stream).segments[0].units)
    assert np.array_equal(
        segments.decode(basis_stream, layers=n + 5).positions,
        segments.decode(basis_stream).positions,
    )
    with pytest.raises(ValueError, match="layers must be >= 1"):
        segments.decode(basis_stream, layers=0)


# ------------------------------------------------------------------------------ bad input


def _layer_chunks(data: bytes) -> tuple[bytes, list[tuple[int, int, bytes]]]:
    info = read_stream_info(data)
    head = data[: info.chunks[0].offset]
    return head, [(int(c.type), c.level, c.payload) for c in info.chunks]


def test_layers_out_of_order_duplicated_missing(basis_stream, multi_stream):
    head, chunks = _layer_chunks(basis_stream)
    first = 3  # HEADER, CONNECTIVITY, SEGMENT, then LAYER 0 at index 3
    assert chunks[first][0] == ChunkType.LAYER and chunks[first][1] == 0
    swapped = chunks[: first + 1] + [chunks[first + 2], chunks[first + 1]] + chunks[first + 3 :]
    with pytest.raises(FormatError, match=r"LAYER 2 out of order.*byte offset \d+"):
        read_stream_info(_reframe(swapped, head))
    dup = chunks[: first + 2] + [chunks[first + 1]] + chunks[first + 2 :]
    with pytest.raises(FormatError, match="LAYER 1 duplicated"):
        read_stream_info(_reframe(dup, head))
    # a layer missing before the next segment
    head2, chunks2 = _layer_chunks(multi_stream)
    seg1 = next(i for i, c in enumerate(chunks2) if c[0] == ChunkType.SEGMENT and i > 2)
    missing = chunks2[: seg1 - 1] + chunks2[seg1:]
    with pytest.raises(FormatError, match=r"before segment 0's LAYER"):
        read_stream_info(_reframe(missing, head2))
    # a layer count that differs between layers
    kind, n, flags, kg = LAYER_HEAD.unpack_from(chunks[first + 1][2])
    bad = chunks[first + 1][2][:1] + bytes([n + 1]) + chunks[first + 1][2][2:]
    changed = chunks[: first + 1] + [(ChunkType.LAYER, 1, bad)] + chunks[first + 2 :]
    with pytest.raises(FormatError, match="layer count"):
        read_stream_info(_reframe(changed, head))


def test_chunk_kinds_per_version(basis_stream, basis_anim):
    head, chunks = _layer_chunks(basis_stream)
    # an LF chunk in a v1.2 (or later) stream
    lf = chunks[:3] + [(ChunkType.LF, 0, chunks[3][2])] + chunks[4:]
    with pytest.raises(FormatError, match=f"LF chunk in a v{CURRENT} stream"):
        read_stream_info(_reframe(lf, head))
    # a LAYER chunk in a v1.1 stream
    old = segments.encode(basis_anim, kg=0.2, levels=3, layers=False)
    head1, chunks1 = _layer_chunks(old)
    bad = chunks1[:3] + [(ChunkType.LAYER, 0, chunks[3][2])] + chunks1[4:]
    with pytest.raises(FormatError, match="LAYER chunk in a v1.1 stream"):
        read_stream_info(_reframe(bad, head1))
    # a BAND layer where the basis segment's layer 0 must be BASIS
    body = chunks[3][2]
    band0 = bytes([int(LayerKind.BAND)]) + body[1:]
    with pytest.raises(FormatError, match="must be a BASIS layer"):
        read_stream_info(_reframe(chunks[:3] + [(ChunkType.LAYER, 0, band0)] + chunks[4:], head))


def test_corrupt_basis_layers_are_format_errors(basis_stream):
    head, chunks = _layer_chunks(basis_stream)
    step_at = LAYER_HEAD.size  # layer 1's step (no basis header)
    payload = chunks[4][2]
    b, k, r0, r1 = LAYER_STEP.unpack_from(payload, step_at)
    cases = {
        "shift": LAYER_STEP.pack(31, k, r0, r1),
        "components": LAYER_STEP.pack(b, 10_000, r0, r1),
        "refined columns": LAYER_STEP.pack(b, k, 0, 10_000),
    }
    for what, step in cases.items():
        bad = payload[:step_at] + step + payload[step_at + LAYER_STEP.size :]
        data = _reframe(chunks[:4] + [(ChunkType.LAYER, 1, bad)] + chunks[5:], head)
        with pytest.raises(FormatError, match="LAYER 1 of segment 0") as exc:
            segments.decode(data)
        assert "byte offset" in str(exc.value), what
    # trailing bytes in a layer body, a truncated one
    for bad in (payload + b"\x00", payload[:-3]):
        data = _reframe(chunks[:4] + [(ChunkType.LAYER, 1, bad)] + chunks[5:], head)
        with pytest.raises(FormatError, match="LAYER 1 of segment 0"):
            segments.decode(data)


def test_every_byte_flip_of_a_layer_is_caught_or_decodes(basis_stream):
    """CRCs recomputed: a corrupted layer body decodes to something or is a FormatError."""
    head, chunks = _layer_chunks(basis_stream)
    payload = chunks[4][2]
    rng = np.random.default_rng(7)
    for pos in rng.choice(len(payload), size=min(60, len(payload)), replace=False):
        bad = bytearray(payload)
        bad[pos] ^= 0x5A
        data = _reframe(chunks[:4] + [(ChunkType.LAYER, 1, bytes(bad))] + chunks[5:], head)
        try:
            out = segments.decode(data)
        except FormatError:
            continue
        assert np.all(np.isfinite(out.positions))


# ------------------------------------------------------------------------------ old versions


@pytest.mark.parametrize("version", ["v1.0", "v1.1"])
def test_old_goldens_still_decode(version):
    for path in sorted((GOLDEN / version).glob("*.mwv")):
        data = path.read_bytes()
        info = read_stream_info(data)
        assert info.header.version == version[1:]
        assert segments.decode(data, full_rate=True).frames == info.header.frames


def test_write_chunk_layer_level_is_the_index(basis_stream):
    info = read_stream_info(basis_stream)
    layers = [c for c in info.chunks if c.type == ChunkType.LAYER]
    assert [c.level for c in layers] == list(range(len(layers)))
    c = layers[0]
    framed = basis_stream[c.offset : c.offset + c.length]
    assert write_chunk(ChunkType.LAYER, 0, c.payload) == framed


def test_bpvf_holds_for_the_layered_stream(basis_anim):
    data = segments.encode(basis_anim, bpvf=3.0, levels=3)
    assert read_stream_info(data).header.version == CURRENT
    rate = 8.0 * len(data) / (basis_anim.frames * basis_anim.vertices)
    # never above the size asked (+0.4 %), a little below where the size jumps
    assert 0.95 * 3.0 <= rate <= 3.0 * 1.004


def test_cli_layers_bytes_and_info(tmp_path, capsys, basis_stream):
    import json

    from codec.cli import main as cli_main
    from codec.io import read_animation

    src = tmp_path / "s.mwv"
    src.write_bytes(basis_stream)
    info = read_stream_info(basis_stream)
    units = info.segments[0].units
    assert cli_main(["info", str(src), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    listed = doc["segments"][0]["units"]
    assert [(u["kind"], u["bytes"]) for u in listed] == [(u.kind, u.bytes) for u in units]
    assert [u["kg"] for u in listed] == [u.kg for u in units]
    assert cli_main(["info", str(src)]) == 0
    assert f"{len(units)} layers" in capsys.readouterr().out
    out = tmp_path / "o.npz"
    assert cli_main(["decode", str(src), str(out), "--layers", "2"]) == 0
    want = segments.decode(basis_stream, layers=2).positions
    assert np.array_equal(read_animation(out).positions, want)
    cut = units[2].bytes - 5  # inside layer 2: layers 0 and 1 decode
    assert cli_main(["decode", str(src), str(out), "--bytes", str(cut)]) == 0
    assert np.array_equal(read_animation(out).positions, want)
    capsys.readouterr()
    cut = units[0].offset + 30  # inside layer 0: nothing to show yet, a clean error
    assert cli_main(["decode", str(src), str(tmp_path / "x.npz"), "--bytes", str(cut)]) != 0
    err = capsys.readouterr().err
    assert "segment 0" in err and "LAYER 0" in err and "Traceback" not in err


def test_claimed_components_allocate_nothing_until_sent(basis_stream):
    """A layer 0 claiming 1024 components on a mesh the header says is huge: the decoder
    allocates by the columns and coefficients actually sent (FormatError or a decode, never
    a (V, 1027) index array)."""
    import tracemalloc

    from codec.layers import BASIS_LAYER_HEADER

    head, chunks = _layer_chunks(basis_stream)
    header = bytearray(chunks[0][2])
    big_v = 64 * len(basis_stream) + 8192  # above the stream's own V but within 64 / byte
    layer0 = chunks[3][2]
    body = layer0[LAYER_HEAD.size :]
    k = struct.unpack_from("<I", body, 0)[0]
    scales_end = BASIS_LAYER_HEADER.size + 4 * k
    extra = np.ones(1024 - k, dtype="<f4").tobytes()
    body = struct.pack("<I", 1024) + body[4:scales_end] + extra + body[scales_end:]
    chunks2 = list(chunks)
    chunks2[3] = (ChunkType.LAYER, 0, layer0[: LAYER_HEAD.size] + body)
    data = _reframe(chunks2, head)
    big_v = min(big_v, 64 * len(data) + 4096)
    struct.pack_into("<I", header, 4, big_v)
    chunks2[0] = (ChunkType.HEADER, 0, bytes(header))
    data = _reframe(chunks2, head)
    tracemalloc.start()
    try:
        segments.decode(data)
    except FormatError:
        pass
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < 8 * big_v * 1027 / 4, peak  # far below the claimed (V, 1027) int64 array
