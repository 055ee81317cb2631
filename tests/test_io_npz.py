""".npz animations: both face layouts, fps, UVs, and hostile archives."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from codec.errors import InputError
from codec.io import read_animation, write_animation
from tests.fixtures_io import polygon_animation, triangle_animation


def test_polygon_round_trip_with_uvs_and_fps(tmp_path: Path) -> None:
    anim = polygon_animation(frames=4)
    write_animation(anim, tmp_path / "a.npz")
    back = read_animation(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.positions, anim.positions)
    assert back.faces == anim.faces and back.fps == anim.fps
    np.testing.assert_array_equal(back.uv_indices, anim.uv_indices)
    np.testing.assert_array_equal(back.uvs, anim.uvs)
    assert read_animation(tmp_path / "a.npz", fps=12).fps == 12


def test_triangles_as_faces_array_from_other_tools(tmp_path: Path) -> None:
    anim = triangle_animation()
    np.savez(tmp_path / "t.npz", positions=anim.positions.astype(np.float64),
             faces=anim.faces.triangulate().astype(np.int32))
    back = read_animation(tmp_path / "t.npz")
    assert back.positions.dtype == np.float32 and back.fps == 30
    assert back.faces == anim.faces
    write_animation(back, tmp_path / "u.npz")
    with np.load(tmp_path / "u.npz") as z:
        assert z["faces"].shape == (anim.faces.count, 3)


def _npz_with(tmp_path: Path, **arrays) -> Path:
    p = tmp_path / "x.npz"
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize(
    ("arrays", "needle"),
    [
        ({"faces": np.zeros((1, 3), int)}, "no 'positions'"),
        ({"positions": np.zeros((2, 3, 3))}, "no faces"),
        ({"positions": np.zeros((2, 3)), "faces": np.zeros((1, 3), int)}, "(T, V, 3)"),
        ({"positions": np.zeros((2, 3, 3)), "faces": np.array([[0, 1, 5]])}, "outside"),
        ({"positions": np.full((2, 3, 3), np.nan), "faces": np.array([[0, 1, 2]])},
         "non-finite coordinate at frame 0"),
        ({"positions": np.zeros((2, 3, 3)), "faces": np.zeros((1, 3))}, "integer"),
    ],
)
def test_bad_npz_contents(tmp_path: Path, arrays: dict, needle: str) -> None:
    with pytest.raises(InputError, match="x.npz") as e:
        read_animation(_npz_with(tmp_path, **arrays))
    assert needle in str(e.value)


def test_pickled_object_array_is_refused(tmp_path: Path) -> None:
    p = _npz_with(tmp_path, positions=np.array([None, 1], dtype=object),
                  faces=np.zeros((1, 3), int))
    with pytest.raises(InputError, match="object arrays"):
        read_animation(p)


def test_header_claiming_a_huge_array_is_refused_before_allocation(tmp_path: Path) -> None:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": (10**6, 10**6, 3)})
    p = tmp_path / "x.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("positions.npy", buf.getvalue() + b"\0" * 64)
        zf.writestr("faces.npy", b"")
    with pytest.raises(InputError, match="header claims"):
        read_animation(p)


def test_truncated_member_is_reported(tmp_path: Path) -> None:
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 3, 3), np.float32))
    p = tmp_path / "x.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("positions.npy", buf.getvalue()[:-10])
    with pytest.raises(InputError, match="positions.npy"):
        read_animation(p)
