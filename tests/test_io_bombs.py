"""Zip bombs, lying zip headers and huge OBJ text: refused with a clear error, memory bounded.

Each hostile read runs in a child process that reports its own peak RSS, so the bound is
measured on the real reader, not on this test process.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

import codec.io.obj as obj_module
from codec.errors import InputError
from codec.io import Limits, read_animation, write_animation
from codec.io.obj import parse_obj, parse_obj_stream
from codec.io.zip_archive import Inflation, open_zip, stream_entry
from tests.fixtures_io import polygon_animation

LINE = b"v 0 0 0\n"
_CHILD = """
import json, sys
from codec.errors import InputError
from codec.io import Limits, read_animation
kw = json.loads(sys.argv[2])
try:
    read_animation(sys.argv[1], limits=Limits(**kw))
    err = None
except InputError as e:
    err = str(e)
# VmHWM, this process's own peak: ru_maxrss would carry the pytest parent's peak over exec
rss = int([l for l in open("/proc/self/status") if l.startswith("VmHWM")][0].split()[1]) / 1024
print(json.dumps({"error": err, "rss_mb": rss}))
"""


def _read_in_child(path: Path, **limits: float) -> tuple[str | None, float]:
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _CHILD, str(path), json.dumps(limits)],
                         capture_output=True, text=True, cwd=root, timeout=120, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    return res["error"], res["rss_mb"]


def _bomb(path: Path, mib: int, method: int = zipfile.ZIP_DEFLATED) -> None:
    block = LINE * (1 << 17)  # 1 MiB of `v 0 0 0` lines
    with zipfile.ZipFile(path, "w", method) as zf, \
            zf.open("f.obj", "w", force_zip64=True) as f:
        for _ in range(mib):
            f.write(block)


def test_deflate_bomb_is_refused_by_its_ratio_with_bounded_memory(tmp_path: Path) -> None:
    p = tmp_path / "b.zip"
    _bomb(p, 96)  # 96 MiB of text in ~100 kB: the old reader peaked at over 1 GB RSS
    assert p.stat().st_size < 1_000_000
    err, rss = _read_in_child(p)
    assert err is not None and "'f.obj'" in err and "compression ratio above 200:1" in err
    assert rss < 400, f"peak RSS {rss:.0f} MB"


def test_bzip2_bomb_past_the_ratio_check_stops_at_the_vertex_limit(tmp_path: Path) -> None:
    p = tmp_path / "b.zip"
    _bomb(p, 5, zipfile.ZIP_BZIP2)  # 655 360 vertices of text in a few kB
    err, rss = _read_in_child(p, max_compression_ratio=1e12, max_vertices=200_000)
    assert err is not None and "f.obj" in err and "more than 200000 vertices" in err
    assert rss < 400, f"peak RSS {rss:.0f} MB"


def test_real_inflated_bytes_are_capped_whatever_the_headers_say(tmp_path: Path) -> None:
    p = tmp_path / "b.zip"
    _bomb(p, 24)
    with open_zip(p) as zf:
        info = zf.infolist()[0]
    budget = Inflation(p, Limits(max_uncompressed_bytes=8 * 1024**2))
    with pytest.raises(InputError, match=r"'f.obj' inflates the archive past 8388608 bytes"):
        for _ in stream_entry(p, info, budget, Limits(max_compression_ratio=1e12)):
            pass
    assert budget.used <= 8 * 1024**2 + (1 << 20)


def _patch_declared_size(path: Path, size: int) -> None:
    data = bytearray(path.read_bytes())
    cd = data.rfind(b"PK\x01\x02")
    struct.pack_into("<L", data, cd + 24, size)
    path.write_bytes(bytes(data))


def test_entry_declaring_less_than_it_holds_stops_at_the_declared_size(tmp_path: Path) -> None:
    p = tmp_path / "lie.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("f1.obj", LINE * 200_000)
    _patch_declared_size(p, 1000)
    with pytest.raises(InputError, match=r"'f1.obj': inflates to more than the 1000 bytes"):
        read_animation(p)


def test_entry_declaring_more_than_it_holds_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "lie.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("f1.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    _patch_declared_size(p, 1 << 30)
    with pytest.raises(InputError, match=r"'f1.obj': inflates to 32 bytes, its header declares"):
        read_animation(p)


def test_corrupt_member_data_names_the_member(tmp_path: Path) -> None:
    p = tmp_path / "c.zip"
    write_animation(polygon_animation(frames=3), p)
    data = bytearray(p.read_bytes())
    at = data.find(b"frame_0002.obj") + len(b"frame_0002.obj") + 8
    data[at : at + 16] = b"\xff" * 16
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match="frame_0002.obj"):
        read_animation(p)


@pytest.mark.parametrize("method", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED,
                                    zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA])
def test_every_zip_method_streams_the_same_bytes(tmp_path: Path, method: int) -> None:
    body = np.random.default_rng(0).integers(0, 256, 300_000, dtype=np.uint8).tobytes()
    body += LINE * 100_000
    p = tmp_path / "m.zip"
    with zipfile.ZipFile(p, "w", method) as zf:
        zf.writestr("x.bin", body)
    with open_zip(p) as zf:
        info = zf.infolist()[0]
    pieces = list(stream_entry(p, info, chunk=1 << 16))
    assert max(len(x) for x in pieces) <= 1 << 16
    assert b"".join(pieces) == body


def test_obj_frame_without_newlines_is_refused(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(obj_module, "MAX_LINE_BYTES", 1 << 20)
    monkeypatch.setattr(obj_module, "PIECE_BYTES", 1 << 16)
    with pytest.raises(InputError, match="x.obj: a line longer than 1048576 bytes"):
        parse_obj_stream(lambda: iter([b" " * (1 << 16)] * 40), "x.obj")


# ------------------------------------------------------- piecewise parsing = whole-file parsing


def _obj_with_everything(rng: np.random.Generator, nv: int = 3000) -> bytes:
    pos = rng.normal(size=(nv, 3))
    lines = ["# header", "o thing", "mtllib x.mtl"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in pos]
    lines += [f"vt {u:.4f} {v:.4f}" for u, v in rng.random((nv, 2))]
    lines += ["usemtl a", "s 1"]
    for i in range(nv - 3):
        if i % 3:
            lines.append(f"f {i + 1}/{i + 1} {i + 2}/{i + 2} {i + 3}/{i + 3}")
        else:
            lines.append(f"f {i + 1}/{i + 1} {i + 2}/{i + 2} {i + 3}/{i + 3} {i + 4}/{i + 4}")
        if i % 500 == 0:
            lines.append("g part")
    return ("\n".join(lines) + "\n").encode()


def _chunks(data: bytes, size: int = 7777):
    return lambda: (data[k : k + size] for k in range(0, len(data), size))


@pytest.mark.parametrize("piece", [1 << 12, 1 << 14, 1 << 30])
def test_piecewise_parse_equals_whole_parse(monkeypatch, piece: int) -> None:
    monkeypatch.setattr(obj_module, "PIECE_BYTES", piece)
    data = _obj_with_everything(np.random.default_rng(1))
    whole = parse_obj(data, "a.obj")
    part = parse_obj_stream(_chunks(data), "a.obj")
    np.testing.assert_array_equal(part.positions.astype(np.float32),
                                  whole.positions.astype(np.float32))
    assert part.faces == whole.faces and part.face_block == whole.face_block
    np.testing.assert_array_equal(part.uv_indices, whole.uv_indices)
    np.testing.assert_array_equal(part.uvs.astype(np.float32), whole.uvs.astype(np.float32))
    same = parse_obj_stream(_chunks(data, 5000), "b.obj", want_uvs=False,
                            same_faces_as=whole.face_block)
    assert same.faces.count == 0  # equal face text: not parsed again
    np.testing.assert_array_equal(same.positions, part.positions)


def test_piecewise_parse_falls_back_for_irregular_files(monkeypatch) -> None:
    monkeypatch.setattr(obj_module, "PIECE_BYTES", 1 << 12)
    data = _obj_with_everything(np.random.default_rng(2), nv=800)
    relative = data + b"f -1 -2 -3\n"
    whole = parse_obj(relative, "r.obj")
    part = parse_obj_stream(_chunks(relative), "r.obj")
    assert part.faces == whole.faces
    bad = data + b"f 1 2 99999\n"
    with pytest.raises(InputError, match=r"r.obj: line \d+: vertex index 99999 out of range"):
        parse_obj_stream(_chunks(bad), "r.obj")
    # a later frame whose faces are written differently but are the same faces
    spaced = data.replace(b"f ", b"f  ")
    other = parse_obj_stream(_chunks(spaced), "s.obj", same_faces_as=whole.face_block)
    assert other.faces == parse_obj(data, "x").faces


def test_vertex_and_face_limits_name_the_file(monkeypatch) -> None:
    monkeypatch.setattr(obj_module, "PIECE_BYTES", 1 << 12)
    data = _obj_with_everything(np.random.default_rng(3), nv=1000)
    with pytest.raises(InputError, match="a.obj: more than 500 vertices"):
        parse_obj_stream(_chunks(data), "a.obj", limits=Limits(max_vertices=500))
    with pytest.raises(InputError, match="a.obj: more than 100 faces"):
        parse_obj_stream(_chunks(data), "a.obj", limits=Limits(max_faces=100))
    with pytest.raises(InputError, match="a.obj: more than 2000 face corners"):
        parse_obj_stream(_chunks(data), "a.obj", limits=Limits(max_corners=2000))
    small = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    with pytest.raises(InputError, match="s.obj: more than 2 vertices"):
        parse_obj_stream(_chunks(small), "s.obj", limits=Limits(max_vertices=2))


@pytest.mark.parametrize("variant", ["crlf", "mac", "continuation", "leading-blanks", "tabs"])
def test_piecewise_parse_handles_line_ending_variants(monkeypatch, variant: str) -> None:
    monkeypatch.setattr(obj_module, "PIECE_BYTES", 1 << 11)
    data = _obj_with_everything(np.random.default_rng(4), nv=600)
    if variant == "crlf":
        data = data.replace(b"\n", b"\r\n")
    elif variant == "mac":
        data = data.replace(b"\n", b"\r")
    elif variant == "continuation":  # every face split over two lines with a backslash
        data = data.replace(b"\nf ", b"\nf \\\n")
    elif variant == "leading-blanks":
        data = data.replace(b"\nv ", b"\n  v ")
    else:
        data = data.replace(b"v ", b"v\t")
    whole = parse_obj(data, "a.obj")
    for size in (333, 2048, 5000):
        part = parse_obj_stream(_chunks(data, size), "a.obj")
        np.testing.assert_array_equal(part.positions.astype(np.float32),
                                      whole.positions.astype(np.float32))
        assert part.faces == whole.faces and len(part.faces.indices) > 1000
        np.testing.assert_array_equal(part.uv_indices, whole.uv_indices)
