"""Round trips of the real public sequences (../shared/data) through every writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from codec.io import read_animation, write_animation
from tests.fixtures_io import need_data


@pytest.mark.parametrize("ext", ["glb", "gltf", "npz", "zip", "pc2", "mdd", "folder"])
def test_walking_cat_round_trips_with_polygons_and_uvs(tmp_path: Path, ext: str) -> None:
    src = read_animation(need_data("walking-cat"), fps=25)
    out = tmp_path / ("frames" if ext == "folder" else f"cat.{ext}")
    write_animation(src, out)
    mesh = need_data("walking-cat") if ext in ("pc2", "mdd") else None
    back = read_animation(out, mesh=mesh, fps=25)
    assert back.frames == src.frames and back.faces == src.faces
    assert back.positions.dtype == np.float32
    tol = 1e-5 * float(np.abs(src.positions).max())  # GLB stores frames as float32 deltas
    np.testing.assert_allclose(back.positions, src.positions, atol=tol, rtol=0)
    if ext != "glb" and ext != "gltf":
        np.testing.assert_array_equal(back.positions, src.positions)
    np.testing.assert_array_equal(back.uv_indices, src.uv_indices)
    used = np.unique(src.uv_indices)
    np.testing.assert_allclose(back.uvs[used], src.uvs[used], atol=1e-6)


def test_triangle_sequence_glb_round_trip(tmp_path: Path) -> None:
    src = read_animation(need_data("elastic-cow"))
    write_animation(src, tmp_path / "cow.glb")
    back = read_animation(tmp_path / "cow.glb")
    assert back.faces == src.faces and back.fps == src.fps and back.uvs is None
    extent = float(np.ptp(src.positions))
    np.testing.assert_allclose(back.positions, src.positions, atol=1e-6 * extent, rtol=0)
