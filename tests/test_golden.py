"""Golden streams: the encoder's exact output on fixed inputs, by format version.

`tests/golden/v<major>.<minor>/<name>.mwv` holds the stream of each case of
`tests/golden/make_golden.py` (small deterministic inputs from codec.sample.sample_animation and
a tiny polygon patch, at a fixed KG or max error). The test re-encodes every case and demands
the very same bytes, and decodes the stored files against the inputs.

When the encoder's output changes on purpose, regenerate with ONE command and commit:

    python tests/golden/make_golden.py

Older version folders stay: the current decoder must still read every stream of the same
major version.
"""

from __future__ import annotations

import importlib.util
import sys
from collections import Counter
from pathlib import Path

import pytest

from codec.container import read_stream_info
from codec.format import VERSION_MAJOR, VERSION_MINOR
from codec.metrics import kg_error, max_error
from codec.segments import decode

GOLDEN = Path(__file__).resolve().parent / "golden"
CURRENT = GOLDEN / f"v{VERSION_MAJOR}.{VERSION_MINOR}"
REGENERATE = "python tests/golden/make_golden.py"


def _load_cases():
    spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


MAKE = _load_cases()
CASES = MAKE.CASES


def oriented_faces(f) -> Counter:  # type: ignore[no-untyped-def]
    """Faces as a multiset of corner cycles: triangles from their smallest corner, polygons
    as they are (what LABELLED keeps: winding, and polygons' first corner)."""
    out: Counter = Counter()
    for a, b in zip(f.offsets[:-1], f.offsets[1:], strict=True):
        c = f.indices[a:b].tolist()
        if len(c) == 3:
            r = c.index(min(c))
            c = c[r:] + c[:r]
        out[tuple(c)] += 1
    return out


def _stored(name: str) -> bytes:
    path = CURRENT / f"{name}.mwv"
    if not path.exists():
        pytest.fail(f"{path} is missing: run `{REGENERATE}` and commit the result")
    return path.read_bytes()


def test_there_are_golden_cases():
    assert 2 <= len(CASES) <= 8
    assert any("segment_frames" in c.options for c in CASES.values()), "no multi-segment case"
    assert CURRENT.is_dir(), f"no golden folder {CURRENT.name}: run `{REGENERATE}`"
    assert sorted(p.stem for p in CURRENT.glob("*.mwv")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_encoder_reproduces_golden_bytes(name):
    stored = _stored(name)
    fresh = MAKE.encode_case(CASES[name])
    if fresh != stored:
        first = next(
            (i for i, (a, b) in enumerate(zip(fresh, stored, strict=False)) if a != b),
            min(len(fresh), len(stored)),
        )
        pytest.fail(
            f"{name}: the encoder now writes {len(fresh)} bytes, the golden stream has "
            f"{len(stored)} (first difference at byte {first}). If the change is intended, "
            f"run `{REGENERATE}` and commit the new streams."
        )


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_stream_decodes_within_its_target(name):
    case = CASES[name]
    src = case.animation()
    data = _stored(name)
    info = read_stream_info(data)
    assert info.header.version == f"{VERSION_MAJOR}.{VERSION_MINOR}"
    assert (info.header.frames, info.header.vertices) == (src.frames, src.vertices)
    out = decode(data)
    assert out.positions.shape == src.positions.shape
    if case.options.get("keep_face_order", False):
        assert out.faces == src.faces
    else:  # LABELLED (the 1.3 default, docs/format.md 7.7): the same oriented faces
        assert oriented_faces(out.faces) == oriented_faces(src.faces)
    assert out.fps == src.fps
    opts = case.options
    if "max_error" in opts:
        assert max_error(src.positions, out.positions) <= opts["max_error"]
    if "kg" in opts:
        err = kg_error(src.positions, out.positions)
        assert 0.5 * opts["kg"] <= err <= opts["kg"]
    if "scheme" in opts:
        assert info.header.scheme == opts["scheme"]
    for lv in info.levels:  # every streaming level of the stored file decodes
        assert decode(data[: lv.offset + lv.length]).frames == lv.frames
    n = info.header.levels
    for seg in info.segments:  # every unit-aligned prefix decodes to its segments' frames
        for u in seg.units:
            prefix = data[: u.offset + u.length]
            step = 1 << (n - u.level)  # the common level is that of the last segment
            want = sum(-(-s.frames // step) for s in info.segments[: seg.index + 1])
            if seg.layered:  # v1.2: every layer prefix decodes to every frame (11.6)
                want = seg.stop
            assert decode(prefix).frames == want
            assert decode(prefix, full_rate=True).frames == seg.stop


def test_multi_segment_golden_has_plain_and_basis_segments():
    info = read_stream_info(_stored("tube-segments-s16-kg1"))
    assert info.header.segment_frames == 16
    assert [(s.first, s.frames) for s in info.segments] == [(0, 16), (16, 16), (32, 28)]
    flags = [s.basis for s in info.segments]
    assert any(flags) and not all(flags)


def _all_golden_files() -> list[Path]:
    return sorted(GOLDEN.glob("v*/*.mwv"))


@pytest.mark.parametrize("path", _all_golden_files(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_stored_version_still_decodes(path):
    major, minor = (int(x) for x in path.parent.name[1:].split("."))
    data = path.read_bytes()
    if major != VERSION_MAJOR:
        pytest.skip(f"{path.parent.name} is another major version")
    assert minor <= VERSION_MINOR
    assert read_stream_info(data).header.version == f"{major}.{minor}"
    assert decode(data).frames == read_stream_info(data).header.frames
