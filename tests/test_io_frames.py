"""Frame sources (`open_frames`), probes and incremental writers on every format."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from codec.errors import InputError
from codec.io import open_frames, open_writer, probe, read_animation, write_animation
from codec.io.frames import NpzSource
from tests.fixtures_io import morph_gltf, need_data, polygon_animation, skinned_gltf

FORMATS = ["seq/", "a.zip", "a.npz", "a.glb", "a.gltf", "a.pc2", "a.mdd"]


def _written(tmp_path: Path, name: str, frames: int = 9):
    anim = polygon_animation(frames=frames)
    write_animation(anim, tmp_path / name)
    mesh = None
    if name.endswith((".pc2", ".mdd")):
        write_animation(anim, tmp_path / "mesh.npz")
        mesh = tmp_path / "mesh.npz"
    return anim, tmp_path / name, mesh


@pytest.mark.parametrize("name", FORMATS)
def test_ranges_equal_the_whole_read(tmp_path: Path, name: str) -> None:
    anim, path, mesh = _written(tmp_path, name)
    whole = read_animation(path, mesh=mesh, fps=anim.fps)
    with open_frames(path, mesh=mesh, fps=anim.fps) as src:
        assert (src.frames, src.vertices) == (anim.frames, anim.vertices)
        assert src.faces == whole.faces and src.fps == whole.fps
        np.testing.assert_array_equal(src.uv_indices, whole.uv_indices)
        for a, b in [(2, 5), (0, 1), (8, 9), (4, 4), (0, 9), (1, 3)]:  # also backwards
            part = src.read(a, b)
            assert part.dtype == np.float32 and part.shape == (b - a, anim.vertices, 3)
            np.testing.assert_array_equal(part, whole.positions[a:b])
        with pytest.raises(InputError, match="frames 7:10 are outside 0:9"):
            src.read(7, 10)
    np.testing.assert_allclose(whole.positions, anim.positions, atol=1e-6)
    pr = probe(path, mesh=mesh)
    assert (pr.frames, pr.vertices, pr.faces, pr.corners) == (
        9, anim.vertices, anim.faces.count, len(anim.faces.indices))
    assert pr.position_bytes == 9 * anim.vertices * 12


def test_obj_folder_reads_only_the_files_of_the_range(tmp_path: Path) -> None:
    anim, path, _ = _written(tmp_path, "seq/")
    with open_frames(path) as src:
        for f in sorted(path.iterdir())[5:]:
            f.unlink()  # frames 5.. are gone: a range before them still reads
        np.testing.assert_array_equal(src.read(1, 5), anim.positions[1:5])
        with pytest.raises(InputError, match="frame_0006.obj"):
            src.read(4, 6)


def test_obj_zip_range_errors_name_the_member(tmp_path: Path) -> None:
    anim = polygon_animation(frames=4)
    p = tmp_path / "a.zip"
    write_animation(anim, p)
    with zipfile.ZipFile(p, "a") as zf:
        zf.writestr("frame_0005.obj", b"v 0 0 0\nf 1 1 1\n")
    with open_frames(p) as src:
        assert src.frames == 5
        np.testing.assert_array_equal(src.read(0, 4), anim.positions)
        with pytest.raises(InputError, match=r"a.zip:frame_0005.obj: frame 4 has 1 vertices"):
            src.read(3, 5)


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_maps_stored_positions_and_streams_compressed_ones(tmp_path: Path,
                                                               compressed: bool) -> None:
    anim = polygon_animation(frames=40)
    p = tmp_path / "a.npz"
    save = np.savez_compressed if compressed else np.savez
    save(p, positions=anim.positions, face_indices=anim.faces.indices,
         face_sizes=anim.faces.sizes, fps=np.array(12.0))
    with NpzSource(p) as src:
        assert src.memory_mapped is not compressed
        assert src.fps == 12.0
        for a, b in [(0, 3), (3, 20), (25, 40), (10, 12)]:
            np.testing.assert_array_equal(src.read(a, b), anim.positions[a:b])


def test_npz_float64_positions_come_back_float32(tmp_path: Path) -> None:
    anim = polygon_animation(frames=5)
    p = tmp_path / "a.npz"
    np.savez(p, positions=anim.positions.astype(np.float64), face_indices=anim.faces.indices,
             face_sizes=anim.faces.sizes)
    with open_frames(p) as src:
        out = src.read(1, 4)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, anim.positions[1:4])


@pytest.mark.parametrize("kind", ["morph", "skinned"])
def test_gltf_bakes_frame_ranges_like_the_whole_scene(tmp_path: Path, kind: str) -> None:
    path = morph_gltf(tmp_path, "LINEAR") if kind == "morph" else skinned_gltf(tmp_path)[0]
    whole = read_animation(path, fps=40)
    with open_frames(path, fps=40) as src:
        assert src.frames == whole.frames > 3
        assert src.faces == whole.faces
        np.testing.assert_allclose(src.read(1, 3), whole.positions[1:3], atol=1e-6)
        np.testing.assert_allclose(src.read(0, src.frames), whole.positions, atol=1e-6)


@pytest.mark.parametrize("name", ["out/", "out.zip", "out.pc2", "out.mdd", "out.npz"])
def test_incremental_writer_equals_write_animation(tmp_path: Path, name: str) -> None:
    anim = polygon_animation(frames=11)
    with open_writer(tmp_path / name, anim.faces, anim.vertices, anim.fps, uvs=anim.uvs,
                     uv_indices=anim.uv_indices, total=anim.frames) as w:
        for a, b in [(0, 4), (4, 5), (5, 11)]:
            w.write(anim.positions[a:b])
    write_animation(anim, tmp_path / ("ref" + name[3:]))
    mesh = tmp_path / "m.npz" if name.endswith((".pc2", ".mdd")) else None
    if mesh:
        write_animation(anim, mesh)
    got = read_animation(tmp_path / name, mesh=mesh, fps=anim.fps)
    ref = read_animation(tmp_path / ("ref" + name[3:]), mesh=mesh, fps=anim.fps)
    np.testing.assert_array_equal(got.positions, ref.positions)
    assert got.faces == ref.faces and got.fps == ref.fps
    np.testing.assert_array_equal(got.uv_indices, ref.uv_indices)
    if name.endswith("/"):
        assert sorted(p.name for p in (tmp_path / name).iterdir()) == sorted(
            p.name for p in (tmp_path / "ref").iterdir())
    with pytest.raises(InputError, match="cannot be written frame range by frame range"):
        open_writer(tmp_path / "x.glb", anim.faces, anim.vertices, anim.fps)


def test_header_first_writers_need_the_frame_count(tmp_path: Path) -> None:
    anim = polygon_animation(frames=4)
    for ext in ("npz", "mdd"):
        with pytest.raises(InputError, match="only when the frame count"):
            open_writer(tmp_path / f"o.{ext}", anim.faces, anim.vertices, 30)
        w = open_writer(tmp_path / f"o.{ext}", anim.faces, anim.vertices, 30, total=4)
        w.write(anim.positions[:3])
        with pytest.raises(InputError, match="3 frames written, 4 announced"):
            w.close()
        # an error inside `with` is the one raised, not the short count it leaves behind
        with pytest.raises(ValueError, match="stopped"):
            with open_writer(tmp_path / f"p.{ext}", anim.faces, anim.vertices, 30, total=4) as w:
                w.write(anim.positions[:1])
                raise ValueError("stopped")


def test_writer_refuses_the_wrong_shape_and_too_many_frames(tmp_path: Path) -> None:
    anim = polygon_animation(frames=3)
    with open_writer(tmp_path / "o.pc2", anim.faces, anim.vertices, 30, total=3) as w:
        with pytest.raises(InputError, match=r"frames must be \(n, 9, 3\)"):
            w.write(anim.positions[:, :5])
        w.write(anim.positions)
        with pytest.raises(InputError, match="more than the 3 frames"):
            w.write(anim.positions[:1])


def test_probe_refuses_a_bomb_without_reading_it_all(tmp_path: Path) -> None:
    p = tmp_path / "b.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as zf, \
            zf.open("f.obj", "w", force_zip64=True) as f:
        for _ in range(20):  # 20 MiB: the ratio is checked past 16 MiB
            f.write(b"v 0 0 0\n" * (1 << 17))
    with pytest.raises(InputError, match="'f.obj': compression ratio above 200:1"):
        probe(p)


@pytest.mark.parametrize("seq", ["chicken-crossing", "samba"])
def test_real_sequence_ranges(seq: str) -> None:
    folder = need_data(seq)
    whole = read_animation(folder)
    with open_frames(folder) as src:
        assert (src.frames, src.vertices) == whole.positions.shape[:2]
        assert src.faces == whole.faces
        np.testing.assert_array_equal(src.read(3, 7), whole.positions[3:7])
    pr = probe(folder)
    assert (pr.frames, pr.vertices, pr.faces) == (whole.frames, whole.vertices,
                                                  whole.faces.count)
