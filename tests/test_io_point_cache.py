"""PC2 and MDD point caches: known bytes, round trips, connectivity from a mesh, bad files."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from codec.errors import InputError
from codec.io import read_animation, write_animation
from tests.fixtures_io import polygon_animation

POS = np.arange(2 * 9 * 3, dtype=np.float32).reshape(2, 9, 3) / 8


def _mesh(tmp_path: Path) -> Path:
    anim = polygon_animation(frames=1)
    write_animation(anim, tmp_path / "mesh.zip")
    return tmp_path / "mesh.zip"


def test_pc2_known_bytes(tmp_path: Path) -> None:
    p = tmp_path / "a.pc2"
    p.write_bytes(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, 9, 0.0, 1.0, 2)
                  + POS.astype("<f4").tobytes())
    anim = read_animation(p, mesh=_mesh(tmp_path), fps=25)
    np.testing.assert_array_equal(anim.positions, POS)
    assert anim.fps == 25 and anim.faces == polygon_animation().faces
    assert anim.uvs is not None  # UVs come with the connectivity mesh
    write_animation(anim, tmp_path / "b.pc2")
    assert (tmp_path / "b.pc2").read_bytes() == p.read_bytes()


def test_mdd_known_bytes_and_fps_from_times(tmp_path: Path) -> None:
    p = tmp_path / "a.mdd"
    p.write_bytes(struct.pack(">ii", 2, 9) + np.array([0, 0.04], ">f4").tobytes()
                  + POS.astype(">f4").tobytes())
    anim = read_animation(p, mesh=_mesh(tmp_path))
    np.testing.assert_array_equal(anim.positions, POS)
    assert anim.fps == 25
    write_animation(anim, tmp_path / "b.mdd")
    assert (tmp_path / "b.mdd").read_bytes() == p.read_bytes()


def test_mdd_with_leading_rest_frame_skips_it(tmp_path: Path) -> None:
    p = tmp_path / "rest.mdd"
    rest = np.zeros((1, 9, 3), np.float32)
    p.write_bytes(struct.pack(">ii", 2, 9) + np.array([0, 0.5], ">f4").tobytes()
                  + np.concatenate([rest, POS]).astype(">f4").tobytes())
    anim = read_animation(p, mesh=_mesh(tmp_path))
    np.testing.assert_array_equal(anim.positions, POS)
    assert anim.fps == 2


@pytest.mark.parametrize("ext", ["pc2", "mdd"])
def test_round_trip_through_cache(tmp_path: Path, ext: str) -> None:
    anim = polygon_animation(frames=5)
    write_animation(anim, tmp_path / f"c.{ext}")
    write_animation(anim, tmp_path / "m.glb")
    back = read_animation(tmp_path / f"c.{ext}", mesh=tmp_path / "m.glb", fps=anim.fps)
    np.testing.assert_array_equal(back.positions, anim.positions)
    assert back.faces == anim.faces


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"POINTCACHE2\0" + struct.pack("<iiffi", 1, 9, 0, 1, 2) + b"\0" * 100, "file has 132"),
        (b"POINTCACHE2\0" + struct.pack("<iiffi", 1, 9, 0, 1, 10**9), "exceeds the limit"),
        (b"POINTCACHE2\0" + struct.pack("<iiffi", 1, 0, 0, 1, 2), "0 points"),
        (b"POINTCACHE2\0" + struct.pack("<iiffi", 2, 9, 0, 1, 2), "version 2"),
        (b"POINTCACHE3\0" + struct.pack("<iiffi", 1, 9, 0, 1, 2), "bad signature"),
        (b"POINTCACHE2\0\1\0", "truncated PC2 header"),
    ],
)
def test_bad_pc2(tmp_path: Path, data: bytes, needle: str) -> None:
    p = tmp_path / "bad.pc2"
    p.write_bytes(data)
    with pytest.raises(InputError, match="bad.pc2") as e:
        read_animation(p, mesh=_mesh(tmp_path))
    assert needle in str(e.value)


def test_nan_in_cache_names_frame_vertex_and_offset(tmp_path: Path) -> None:
    pos = POS.copy()
    pos[1, 4, 2] = np.nan
    p = tmp_path / "n.mdd"
    p.write_bytes(struct.pack(">ii", 2, 9) + np.zeros(2, ">f4").tobytes()
                  + pos.astype(">f4").tobytes())
    offset = 8 + 8 + 4 * ((9 + 4) * 3 + 2)
    with pytest.raises(InputError, match=f"frame 1, vertex 4 \\(byte offset {offset}\\)"):
        read_animation(p, mesh=_mesh(tmp_path))


def test_vertex_count_must_match_mesh_and_mesh_is_required(tmp_path: Path) -> None:
    p = tmp_path / "a.pc2"
    p.write_bytes(struct.pack("<12siiffi", b"POINTCACHE2\0", 1, 8, 0.0, 1.0, 1)
                  + np.zeros(24, "<f4").tobytes())
    with pytest.raises(InputError, match="8 points but the mesh"):
        read_animation(p, mesh=_mesh(tmp_path))
    with pytest.raises(InputError, match="needs a mesh"):
        read_animation(p)
