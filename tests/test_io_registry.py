"""Format choice (extension, sniffing), convert between every format, hostile zip archives."""

from __future__ import annotations

import struct
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from codec.errors import InputError
from codec.io import Limits, convert, output_format, read_animation, sniff_format, write_animation
from tests.fixtures_io import polygon_animation, triangle_animation


def test_output_format_by_extension(tmp_path: Path) -> None:
    assert output_format(tmp_path / "frames") == "obj-folder"
    assert output_format(str(tmp_path / "x.d") + "/") == "obj-folder"
    for ext, fmt in [("zip", "obj-zip"), ("npz", "npz"), ("GLB", "glb"), ("gltf", "gltf"),
                     ("pc2", "pc2"), ("mdd", "mdd")]:
        assert output_format(tmp_path / f"a.{ext}") == fmt
    with pytest.raises(InputError, match="cannot write '.fbx'"):
        output_format(tmp_path / "a.fbx")


@pytest.mark.parametrize("ext", ["zip", "npz", "glb", "gltf", "pc2", "mdd"])
def test_content_sniffing_without_extension(tmp_path: Path, ext: str) -> None:
    anim = polygon_animation(frames=3)
    write_animation(anim, tmp_path / f"a.{ext}")
    bare = tmp_path / "upload"
    (tmp_path / f"a.{ext}").rename(bare)
    expected = {"zip": "obj-zip"}.get(ext, ext)
    assert sniff_format(bare) == expected
    mesh = None
    if ext in ("pc2", "mdd"):
        write_animation(anim, tmp_path / "m.npz")
        mesh = tmp_path / "m.npz"
    back = read_animation(bare, mesh=mesh, fps=anim.fps)
    np.testing.assert_allclose(back.positions, anim.positions, atol=1e-6)


def test_single_obj_file_is_one_frame_and_sniffed(tmp_path: Path) -> None:
    (tmp_path / "mesh").write_bytes(b"# a mesh\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert sniff_format(tmp_path / "mesh") == "obj"
    assert read_animation(tmp_path / "mesh").frames == 1
    (tmp_path / "junk").write_bytes(b"\x01\x02\x03 nothing")
    with pytest.raises(InputError, match="unknown animation format"):
        read_animation(tmp_path / "junk")
    with pytest.raises(InputError, match="no such file"):
        read_animation(tmp_path / "missing.obj")


def test_convert_chain_through_every_format(tmp_path: Path) -> None:
    anim = polygon_animation(frames=6)
    write_animation(anim, tmp_path / "src")
    convert(tmp_path / "src", tmp_path / "a.glb", fps=anim.fps)
    convert(tmp_path / "a.glb", tmp_path / "b.pc2")
    convert(tmp_path / "b.pc2", tmp_path / "c.mdd", mesh=tmp_path / "a.glb", fps=anim.fps)
    convert(tmp_path / "c.mdd", tmp_path / "d.npz", mesh=tmp_path / "src")
    convert(tmp_path / "d.npz", tmp_path / "e.zip")
    convert(tmp_path / "e.zip", tmp_path / "f.gltf", fps=anim.fps)
    last = convert(tmp_path / "f.gltf", str(tmp_path / "out") + "/")
    assert last.faces == anim.faces and last.fps == anim.fps
    np.testing.assert_array_equal(last.uv_indices, anim.uv_indices)
    np.testing.assert_allclose(read_animation(tmp_path / "out").positions, anim.positions,
                               atol=1e-6)


def test_mesh_only_for_point_caches(tmp_path: Path) -> None:
    write_animation(triangle_animation(), tmp_path / "a.npz")
    with pytest.raises(InputError, match="only used with PC2/MDD"):
        read_animation(tmp_path / "a.npz", mesh=tmp_path / "a.npz")
    with pytest.raises(InputError, match="fps must be positive"):
        read_animation(tmp_path / "a.npz", fps=-1)


# ---------------------------------------------------------------- hostile zip archives


def _many_entry_zip(path: Path, n: int) -> None:
    """A genuine zip64 archive of `n` empty stored entries, packed directly (fast)."""
    local, central = bytearray(), bytearray()
    for i in range(n):
        name = f"f{i}.obj".encode()
        off = len(local)
        local += struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 0, 0, 33, 0, 0, 0, len(name), 0)
        local += name
        central += struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 0, 0, 33, 0, 0, 0,
                               len(name), 0, 0, 0, 0, 0, off) + name
    cd_off, cd_size = len(local), len(central)
    z64 = cd_off + cd_size
    tail = struct.pack("<4sQ2H2L4Q", b"PK\x06\x06", 44, 45, 45, 0, 0, n, n, cd_size, cd_off)
    tail += struct.pack("<4sLQL", b"PK\x06\x07", 0, z64, 1)
    tail += struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 0xFFFF, 0xFFFF, cd_size, cd_off, 0)
    path.write_bytes(bytes(local) + bytes(central) + tail)


def test_zip_with_100000_entries_is_rejected_quickly(tmp_path: Path) -> None:
    p = tmp_path / "many.zip"
    _many_entry_zip(p, 100_000)
    with zipfile.ZipFile(p) as zf:  # it is a real archive
        assert len(zf.infolist()) == 100_000
    start = time.perf_counter()
    with pytest.raises(InputError, match="100000 entries, more than the limit"):
        read_animation(p)
    assert time.perf_counter() - start < 0.5


def test_zip_entry_count_limit_is_overridable(tmp_path: Path) -> None:
    anim = triangle_animation(frames=5)
    write_animation(anim, tmp_path / "a.zip")
    with pytest.raises(InputError, match="5 entries"):
        read_animation(tmp_path / "a.zip", limits=Limits(max_zip_entries=4))
    assert read_animation(tmp_path / "a.zip", limits=Limits(max_zip_entries=5)).frames == 5


@pytest.mark.parametrize("name", ["../evil.obj", "/abs/frame.obj", "a/../../b.obj",
                                  "C:/x.obj", "..\\win.obj"])
def test_zip_path_traversal_is_rejected(tmp_path: Path, name: str) -> None:
    p = tmp_path / "t.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("ok.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
        zf.writestr(name, b"v 0 0 0\n")
    with pytest.raises(InputError, match="unsafe path"):
        read_animation(p)


def test_zip_bomb_is_rejected_by_declared_size(tmp_path: Path) -> None:
    p = tmp_path / "bomb.zip"
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("f1.obj", b"\n" * (20 * 1024**2))  # 20 MB of newlines, ~20 kB compressed
    assert p.stat().st_size < 100_000
    with pytest.raises(InputError, match="uncompressed bytes, more than the limit"):
        read_animation(p, limits=Limits(max_uncompressed_bytes=10 * 1024**2))


def test_zip_entry_lying_about_its_size_cannot_expand(tmp_path: Path) -> None:
    p = tmp_path / "lie.zip"
    body = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * 1000
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("f1.obj", body)
    data = bytearray(p.read_bytes())
    comp = zlib.compress(body)  # sanity: the archive really is compressed
    assert len(data) < len(body) and len(comp) < len(body)
    cd = data.rfind(b"PK\x01\x02")
    struct.pack_into("<L", data, cd + 24, 10)  # central directory: uncompressed size 10
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match="f1.obj"):
        read_animation(p)


def test_corrupt_zip(tmp_path: Path) -> None:
    p = tmp_path / "c.zip"
    p.write_bytes(b"PK\x03\x04" + b"\0" * 100)
    with pytest.raises(InputError, match="c.zip"):
        read_animation(p)
