"""Regenerate the golden `.mwv` streams: `python tests/golden/make_golden.py`.

Writes `tests/golden/v<major>.<minor>/<name>.mwv` for every case in CASES, with the format
version the encoder writes today (codec.format; since 1.1 the segmented encoder,
codec.segments.encode). Run it whenever the encoder's output changes
on purpose, and commit the result; tests/test_golden.py then pins these exact bytes. A new
format version gets a new folder: older folders are kept, and the test checks that the
current decoder still reads them.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from codec.animation import Animation, Faces  # noqa: E402
from codec.format import VERSION_MAJOR, VERSION_MINOR  # noqa: E402
from codec.reorder import reorder_animation  # noqa: E402
from codec.sample import sample_animation  # noqa: E402

GOLDEN_DIR = Path(__file__).resolve().parent
VERSION_DIR = GOLDEN_DIR / f"v{VERSION_MAJOR}.{VERSION_MINOR}"


def polygon_patch(frames: int = 6) -> Animation:
    """A 3x3-vertex patch of two quads, a pentagon and two triangles, plus one isolated vertex;
    every vertex moves on its own smooth path (closed form, no random numbers)."""
    base = np.array(
        [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.1],
            [2.0, 0.0, 0.0],
            [0.0, 1.0, 0.2],
            [1.0, 1.0, 0.4],
            [2.0, 1.0, 0.1],
            [0.0, 2.0, 0.0],
            [1.0, 2.0, 0.3],
            [2.0, 2.0, 0.0],
            [3.0, 1.0, 0.5],
            [5.0, 5.0, 5.0],  # isolated
        ]
    )
    faces = Faces.from_lists(
        [[0, 1, 4, 3], [1, 2, 9, 5, 4], [3, 4, 7, 6], [4, 5, 8], [4, 8, 7]]
    )
    t = np.arange(frames, dtype=np.float64)[:, None, None]
    phase = np.arange(base.size, dtype=np.float64).reshape(base.shape)
    pos = base[None] + 0.05 * np.sin(0.5 * t + 0.7 * phase)
    return Animation(pos.astype(np.float32), faces, fps=15.0, name="polygon-patch")


def shuffled_faces(anim: Animation) -> Animation:
    """`anim` with its face list in a fixed pseudo-random order, each face rotated (vertex
    order kept): an input whose face order no traversal reproduces."""
    from dataclasses import replace

    offs = anim.faces.offsets
    lists = [anim.faces.indices[a:b].tolist() for a, b in zip(offs[:-1], offs[1:], strict=True)]
    n = len(lists)
    order = [(7 * i + 3) % n for i in range(n)] if n % 7 else list(range(n))[::-1]
    out = [lists[f][i % 3:] + lists[f][: i % 3] for i, f in enumerate(order)]
    return replace(anim, faces=Faces.from_lists(out))


@dataclass(frozen=True)
class Case:
    """One golden stream: how to build the input, how to encode it, what error to expect."""

    make: Callable[[], Animation]
    options: dict[str, Any] = field(default_factory=dict)

    def animation(self) -> Animation:
        return self.make()


CASES: dict[str, Case] = {
    "tube-kg0.5": Case(
        lambda: sample_animation(frames=12, rings=6, segments=8, fps=24.0), {"kg": 0.5}
    ),
    "polygon-patch-maxerr1e-3": Case(
        polygon_patch, {"max_error": 1e-3, "scheme": "6,2", "levels": 2}
    ),
    "tube-iid-s22-kg1": Case(
        lambda: sample_animation(frames=9, rings=4, segments=6, fps=30.0),
        {"kg": 1.0, "scheme": "2,2", "levels": 2, "spatial": False},
    ),
    # v1.1: three segments of 16, 16 and 28 frames (the last takes the remainder); the first
    # two plain wavelet, the third with a trajectory basis (v1.2: without overlap)
    "tube-segments-s16-kg1": Case(
        lambda: sample_animation(frames=60, rings=6, segments=8, fps=24.0),
        {"kg": 1.0, "segment_frames": 16, "overlap": 0},
    ),
    # v1.2: the same segments overlapping (docs/format.md 10.9): segments 0 and 1 also code
    # the next one's first 4 frames (not a multiple of 2^N = 16: one frame per boundary is
    # cross-faded with 0..2 details, two with 3, four with 4 or at full rate)
    "overlap-tube-s16-o4-kg1": Case(
        lambda: sample_animation(frames=60, rings=6, segments=8, fps=24.0),
        {"kg": 1.0, "segment_frames": 16, "overlap": 4},
    ),
    # v1.2: the tube in canonical order (what --reorder gives), so CONNECTIVITY is TRAVERSAL
    # (docs/format.md 7.6); the input is already reordered, so decoding gives it back
    "conn-traversal-tube-kg1": Case(
        lambda: reorder_animation(sample_animation(frames=12, rings=6, segments=8, fps=24.0)),
        {"kg": 1.0},
    ),
    # v1.3: the tube, faces shuffled and rotated (vertex order kept): by default CONNECTIVITY
    # is LABELLED (docs/format.md 7.7: the vertex order kept, the faces decoded in the
    # traversal's order, the geometry coded against that order); with keep_face_order the
    # exact face list (RAW is the shortest at this size)
    "conn-labelled-tube-kg1": Case(
        lambda: shuffled_faces(sample_animation(frames=12, rings=6, segments=8, fps=24.0)),
        {"kg": 1.0},
    ),
    "conn-keep-face-order-kg1": Case(
        lambda: shuffled_faces(sample_animation(frames=12, rings=6, segments=8, fps=24.0)),
        {"kg": 1.0, "keep_face_order": True},
    ),
}


def encode_case(case: Case) -> bytes:
    from codec.segments import encode

    return encode(case.animation(), **case.options)


def main() -> int:
    VERSION_DIR.mkdir(parents=True, exist_ok=True)
    for name, case in CASES.items():
        data = encode_case(case)
        path = VERSION_DIR / f"{name}.mwv"
        old = path.read_bytes() if path.exists() else None
        path.write_bytes(data)
        state = "unchanged" if old == data else "new" if old is None else "CHANGED"
        print(f"{path.relative_to(ROOT)}: {len(data)} bytes ({state})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
