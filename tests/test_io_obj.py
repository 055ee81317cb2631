"""OBJ parsing, OBJ sequences (folder, zip, uploaded files) and their writers."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codec.errors import InputError
from codec.io import natural_key, read_animation, read_obj_frames, write_animation
from codec.io.obj import _slow_parse, parse_obj
from tests.fixtures_io import SEQUENCES, need_data, obj_text, polygon_animation


def _same(a, b) -> None:
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.faces == b.faces
    if a.uv_indices is None:
        assert b.uv_indices is None
    else:
        np.testing.assert_array_equal(a.uv_indices, b.uv_indices)
        np.testing.assert_array_equal(a.uvs, b.uvs)


def test_natural_key_orders_numbers_by_value() -> None:
    names = ["f10.obj", "f2.obj", "F1.obj", "f1b.obj", "g.obj", "f02.obj"]
    assert sorted(names, key=natural_key) == [
        "F1.obj", "f1b.obj", "f02.obj", "f2.obj", "f10.obj", "g.obj"
    ]


def test_folder_round_trip_keeps_polygons_uvs_and_unreferenced_vertex(tmp_path: Path) -> None:
    anim = polygon_animation(frames=12)
    write_animation(anim, tmp_path / "seq")
    names = sorted(p.name for p in (tmp_path / "seq").iterdir())
    assert len(names) == 12
    back = read_animation(tmp_path / "seq", fps=24)
    _same(anim, back)
    assert back.positions.dtype == np.float32
    assert back.vertices == 9  # vertex 8 is referenced by no face and is kept
    assert back.fps == 24


def test_frames_are_read_in_natural_order(tmp_path: Path) -> None:
    anim = polygon_animation(frames=11, uvs=False)
    for t in range(11):  # names 1.obj ... 11.obj: lexical order would put 10, 11 after 1
        (tmp_path / f"{t + 1}.obj").write_bytes(
            obj_text(anim.positions[t], [[str(i + 1) for i in f] for f in anim.faces.as_lists()])
        )
    back = read_animation(tmp_path)
    np.testing.assert_array_equal(back.positions, anim.positions)
    uploaded = read_obj_frames(sorted(tmp_path.iterdir(), reverse=True))
    np.testing.assert_array_equal(uploaded.positions, anim.positions)


def test_zip_round_trip(tmp_path: Path) -> None:
    anim = polygon_animation(frames=6)
    write_animation(anim, tmp_path / "a.zip")
    _same(anim, read_animation(tmp_path / "a.zip"))


CORNER_FORMS = {
    "v": lambda v, t: f"{v}",
    "v/vt": lambda v, t: f"{v}/{t}",
    "v//vn": lambda v, t: f"{v}//{v}",
    "v/vt/vn": lambda v, t: f"{v}/{t}/{v}",
}


@pytest.mark.parametrize("form", list(CORNER_FORMS))
@pytest.mark.parametrize("newline", ["\n", "\r\n"])
def test_corner_forms_and_line_endings(form: str, newline: str) -> None:
    pos = np.arange(15, dtype=float).reshape(5, 3) / 7
    faces = [[1, 2, 3, 4], [4, 3, 5]]
    corners = [[CORNER_FORMS[form](v, 6 - v) for v in f] for f in faces]
    vts = np.arange(10, dtype=float).reshape(5, 2) / 3
    text = obj_text(pos, corners, "# c\no obj\ng grp\nvn 0 0 1\nusemtl m", vts=vts,
                    newline=newline)
    m = parse_obj(text, "x.obj")
    np.testing.assert_allclose(m.positions, pos)
    assert m.faces.as_lists() == [[0, 1, 2, 3], [3, 2, 4]]
    if "vt" in form:
        assert m.uv_indices is not None and m.uvs is not None
        assert m.uv_indices.tolist() == [5 - v for f in faces for v in f]
        np.testing.assert_allclose(m.uvs, vts)
    else:
        assert m.uv_indices is None
    slow = _slow_parse(text.split(b"\n"), "x.obj", want_uvs=True, face_block=m.face_block)
    assert slow.faces == m.faces


def test_irregular_files_fall_back_to_the_line_parser() -> None:
    text = (b"  v 0 0 0\nv 1 0 0 1.0\nv 0 1 0 0.5 0.5 0.5\nv 0 0 1 # note\n"
            b"f -4 -3 -2\nf 1/1 2/1 4\n")  # relative indices, vertex colour, mixed vt/no-vt
    text = b"vt 0 0\n" + text
    m = parse_obj(text, "x.obj")
    np.testing.assert_array_equal(m.positions, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert m.faces.as_lists() == [[0, 1, 2], [0, 1, 3]]
    assert m.uv_indices is None  # only some corners have a vt: UVs are dropped


@st.composite
def _obj_case(draw):
    nv = draw(st.integers(3, 12))
    pos = draw(st.lists(st.tuples(*[st.floats(-1e6, 1e6, width=32)] * 3), min_size=nv,
                        max_size=nv))
    nf = draw(st.integers(0, 6))
    faces = [draw(st.lists(st.integers(1, nv), min_size=3, max_size=6)) for _ in range(nf)]
    form = draw(st.sampled_from(list(CORNER_FORMS)))
    crlf = draw(st.booleans())
    return pos, faces, form, crlf


@settings(max_examples=60, deadline=None)
@given(_obj_case())
def test_fast_parser_matches_line_parser(case) -> None:
    pos, faces, form, crlf = case
    corners = [[CORNER_FORMS[form](v, 1 + (v % 3)) for v in f] for f in faces]
    text = obj_text(np.array(pos), corners, vts=np.zeros((3, 2)), newline="\r\n" if crlf else "\n")
    fast = parse_obj(text, "h.obj")
    slow = _slow_parse(text.split(b"\n"), "h.obj", want_uvs=True, face_block=fast.face_block)
    np.testing.assert_array_equal(fast.positions, slow.positions)
    assert fast.faces == slow.faces
    assert (fast.uv_indices is None) == (slow.uv_indices is None)
    if fast.uv_indices is not None:
        np.testing.assert_array_equal(fast.uv_indices, slow.uv_indices)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "line 3: non-finite"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "line 4: vertex index 4 out of range"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: face has 2 corners"),
        (b"v 0 0 0\nv 1 0 zz\n", "line 2: bad vertex coordinate"),
        (b"v 0 0\n", "line 1: vertex needs 3 coordinates"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", "line 4: bad vertex index"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4: vertex index 0 out of range"),
        (b"\x00\x01binary", "not a text OBJ"),
        (b"v 0 0 1e39\n", "line 1: vertex coordinate beyond the float32 range"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 1e300 0\nf 1/1 2/1 3/1\n", "line 4: texture"),
    ],
)
def test_bad_obj_names_file_and_line(text: bytes, needle: str) -> None:
    with pytest.raises(InputError, match="bad.obj") as e:
        parse_obj(text, "bad.obj")
    assert needle in str(e.value)


def _write_seq(folder: Path, anim, faces_of=None) -> None:
    folder.mkdir(exist_ok=True)
    for t in range(anim.frames):
        fl = faces_of(t) if faces_of else anim.faces.as_lists()
        (folder / f"{t + 1}.obj").write_bytes(
            obj_text(anim.positions[t], [[str(i + 1) for i in f] for f in fl])
        )


def test_error_names_first_frame_with_different_faces(tmp_path: Path) -> None:
    anim = polygon_animation(frames=5, uvs=False)
    good = anim.faces.as_lists()
    changed = [good[0], good[1], [4, 5, 6, 7, 2], good[3]]
    _write_seq(tmp_path, anim, lambda t: changed if t >= 3 else good)
    with pytest.raises(InputError) as e:
        read_animation(tmp_path)
    msg = str(e.value)
    assert "4.obj" in msg and "frame 3" in msg and "face 2" in msg and "1.obj" in msg


def test_error_names_frame_with_other_vertex_count(tmp_path: Path) -> None:
    anim = polygon_animation(frames=3, uvs=False)
    _write_seq(tmp_path, anim)
    (tmp_path / "2.obj").write_bytes(
        obj_text(anim.positions[1][:8], [[str(i + 1) for i in f] for f in anim.faces.as_lists()])
    )
    with pytest.raises(InputError, match=r"2\.obj: frame 1 has 8 vertices, 9 in the first"):
        read_animation(tmp_path)


def test_nan_in_a_later_frame_names_frame_and_line(tmp_path: Path) -> None:
    anim = polygon_animation(frames=3, uvs=False)
    _write_seq(tmp_path, anim)
    text = (tmp_path / "3.obj").read_bytes().split(b"\n")
    text[4] = b"v 0 nan 0"
    (tmp_path / "3.obj").write_bytes(b"\n".join(text))
    with pytest.raises(InputError, match=r"3\.obj \(frame 2\): line 5: non-finite"):
        read_animation(tmp_path)


def test_empty_folder_and_duplicate_uploads(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no .obj files"):
        read_animation(tmp_path)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "1.obj").write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="same file name"):
        read_obj_frames([tmp_path / "a" / "1.obj", tmp_path / "b" / "1.obj"])


def test_writer_refuses_folder_with_foreign_frames(tmp_path: Path) -> None:
    (tmp_path / "other.obj").write_bytes(b"v 0 0 0\n")
    with pytest.raises(InputError, match="other .obj files"):
        write_animation(polygon_animation(), tmp_path)


def test_zip_entries_in_natural_order_with_subfolder(tmp_path: Path) -> None:
    anim = polygon_animation(frames=10, uvs=False)
    with zipfile.ZipFile(tmp_path / "s.zip", "w") as zf:
        for t in reversed(range(10)):
            zf.writestr(f"seq/f{t}.obj", obj_text(
                anim.positions[t], [[str(i + 1) for i in f] for f in anim.faces.as_lists()]))
        zf.writestr("seq/readme.txt", "ignored")
    np.testing.assert_array_equal(read_animation(tmp_path / "s.zip").positions, anim.positions)


@pytest.mark.parametrize("seq", SEQUENCES)
def test_real_sequence_first_frame_matches_independent_count(seq: str) -> None:
    folder = need_data(seq)
    files = sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))
    anim = read_animation(folder)
    assert anim.frames == len(files)
    lines = files[0].read_bytes().splitlines()
    vlines = [ln.split()[1:4] for ln in lines if ln.startswith(b"v ")]
    flines = [ln.split()[1:] for ln in lines if ln.startswith(b"f ")]
    assert anim.vertices == len(vlines)
    assert anim.faces.sizes.tolist() == [len(f) for f in flines]
    np.testing.assert_array_equal(anim.positions[0], np.array(vlines, dtype=np.float32))
    flat = [int(c.split(b"/")[0]) - 1 for f in flines for c in f]
    assert anim.faces.indices.tolist() == flat
    last = [ln.split()[1:4] for ln in files[-1].read_bytes().splitlines() if ln.startswith(b"v ")]
    np.testing.assert_array_equal(anim.positions[-1], np.array(last, dtype=np.float32))


def test_walking_cat_polygons_and_uvs() -> None:
    folder = need_data("walking-cat")
    anim = read_animation(folder)
    first = sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))[0]
    lines = first.read_bytes().splitlines()
    n_vt = sum(1 for ln in lines if ln.startswith(b"vt "))
    assert set(anim.faces.sizes.tolist()) == {3, 4, 5, 6}
    assert anim.uvs is not None and len(anim.uvs) == n_vt
    corner = next(ln for ln in lines if ln.startswith(b"f ")).split()[1]
    assert anim.uv_indices is not None
    assert anim.uv_indices[0] == int(corner.split(b"/")[1]) - 1


def test_real_sequence_matches_trimesh_on_a_frame() -> None:
    trimesh = pytest.importorskip("trimesh")
    folder = need_data("elastic-cow")
    f = sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))[0]
    mesh = trimesh.load(f, process=False, maintain_order=True)
    ours = read_obj_frames([f])
    np.testing.assert_allclose(ours.positions[0], mesh.vertices, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(ours.faces.triangulate(), mesh.faces)


@pytest.mark.parametrize(
    "text",
    [
        b"v 0 0 0\rv 1 0 0\rv 0 1 0\rf 1 2 3\r",  # classic Mac line endings
        b"v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 0 1 0 0 1 0\nf 1 2 3\n",  # vertex colours
        b"v 0 0 0 1\nv 1 0 0 1\nv 0 1 0 1\nf 1 2 3\n",  # homogeneous w
        b"v 0 0 \\\n 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",  # line continuation
    ],
)
def test_unusual_but_valid_layouts(text: bytes) -> None:
    m = parse_obj(text, "u.obj")
    np.testing.assert_array_equal(m.positions, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert m.faces.as_lists() == [[0, 1, 2]]
