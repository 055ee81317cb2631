"""End-to-end tests of `codec.coder.encode` / `decode` on small generated animations.

The codec is lossy, so round trips are checked against the declared error (max error, KG
error) or rate (bpvf), and the progressive structure against read_stream_info's level table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from codec.animation import Animation, Faces
from codec.coder import decode, encode
from codec.container import read_stream_info
from codec.errors import FormatError, InputError
from codec.format import SCHEME_NAMES, SpatialMode
from codec.metrics import bpvf, kg_error, max_error
from tests.conftest import (
    SCHEMES,
    disconnected_animation,
    grid_animation,
    lowrank_animation,
    permuted,
    polygon_animation,
    tube,
)

_CACHE: dict[tuple, bytes] = {}


def _encode_cached(key: str, anim: Animation, **kw) -> bytes:
    """Encode once per (key, options) for the whole session (the allocation is slow)."""
    k = (key, tuple(sorted(kw.items())))
    if k not in _CACHE:
        _CACHE[k] = encode(anim, **kw)
    return _CACHE[k]


ANIMATIONS = {
    "tube16": lambda: tube(16),
    "tube17": lambda: tube(17, rings=6, segments=10),
    "tube1": lambda: tube(1),
    "tube2": lambda: tube(2),
    "polygons": lambda: polygon_animation(),
    "grid-isolated": lambda: grid_animation(9, 11, frames=15, isolated=3),
    "two-components": lambda: disconnected_animation(),
    "tube-permuted": lambda: permuted(tube(9)),
    "rank2": lambda: lowrank_animation(24, 2),
}


@pytest.fixture(scope="module", params=sorted(ANIMATIONS))
def named_anim(request) -> tuple[str, Animation]:
    return request.param, ANIMATIONS[request.param]()


def _check_same_structure(src: Animation, out: Animation) -> None:
    assert out.positions.shape == src.positions.shape
    assert out.positions.dtype == np.float32
    assert out.faces == src.faces
    assert out.faces.as_lists() == src.faces.as_lists()
    assert out.fps == pytest.approx(src.fps, rel=1e-12)


# ------------------------------------------------------------------------------ error targets


@pytest.mark.parametrize("bound", [1e-2, 1e-3])
def test_max_error_bound_holds(named_anim, bound):
    name, anim = named_anim
    out = decode(_encode_cached(name, anim, max_error=bound))
    _check_same_structure(anim, out)
    err = max_error(anim.positions, out.positions)
    assert err <= bound, f"{name}: max error {err} > bound {bound}"


def test_max_error_keeps_input_vertex_order():
    """Vertices come back in input order even when ids are scattered over the surface."""
    src = permuted(tube(9, rings=6, segments=10), seed=5)
    bound = 1e-3
    out = decode(encode(src, max_error=bound))
    per_vertex = np.abs(out.positions - src.positions).max(axis=(0, 2))
    # the bound is far below the spacing of neighbouring vertices: a misplaced vertex shows
    spacing = np.linalg.norm(src.positions[0, 0] - src.positions[0, 1])
    assert bound < spacing / 10
    assert per_vertex.max() <= bound


def test_smaller_max_error_costs_more_bits(tube16):
    sizes = [len(_encode_cached("tube16", tube16, max_error=e)) for e in (1e-2, 1e-3)]
    assert sizes[1] > sizes[0]


def test_max_error_below_float_precision_is_refused():
    far = tube(4)
    far.positions += np.float32(1000.0)  # float32 spacing near 1000 is 6e-5
    with pytest.raises(ValueError, match="precision"):
        encode(far, max_error=1e-5)


KG_CASES = [
    ("tube16", 1.0),
    ("tube16", 0.2),
    ("tube1", 1.0),
    ("tube2", 0.5),
    ("polygons", 1.0),
    ("grid-isolated", 0.5),
    ("two-components", 1.0),
    ("rank2", 0.5),
]


@pytest.mark.parametrize(("name", "target"), KG_CASES)
def test_kg_target_met_and_not_wasted(name, target):
    anim = ANIMATIONS[name]()
    out = decode(_encode_cached(name, anim, kg=target))
    _check_same_structure(anim, out)
    err = kg_error(anim.positions, out.positions)
    assert err <= target, f"{name}: KG {err} > target {target}"
    assert err >= 0.5 * target, f"{name}: KG {err} wastes bits for target {target}"


@pytest.mark.parametrize("name", ["tube16", "rank2", "polygons"])
def test_effort_levels(name, monkeypatch):
    """Every effort meets the target; "medium" codes the same basis as "fast" and keeps the
    plain stream only if smaller, so it is never larger. The "fast" search is forced on these
    small inputs (it runs like "medium" below FAST_SMALL_INPUT vertex-frames)."""
    import codec.coder

    monkeypatch.setattr(codec.coder, "FAST_SMALL_INPUT", 0)
    anim = ANIMATIONS[name]()
    sizes = {}
    for effort in codec.coder.EFFORTS:
        data = encode(anim, kg=0.5, effort=effort)
        assert kg_error(anim.positions, decode(data).positions) <= 0.5, effort
        sizes[effort] = len(data)
    assert sizes["medium"] <= sizes["fast"]
    with pytest.raises(ValueError, match="effort"):
        encode(anim, kg=0.5, effort="ultra")


@pytest.mark.parametrize("target", [45.0, 100.0, 1e4])
def test_coarse_kg_targets_give_a_valid_stream(target):
    """Targets above ~40 % leave no basis component: the stream codes the mean shape and the
    translation alone (this used to fail with an IndexError), at an error within the target."""
    anim = tube(16)
    data = encode(anim, kg=target, effort="slow")
    out = decode(data)
    _check_same_structure(anim, out)
    assert kg_error(anim.positions, out.positions) <= target
    assert len(data) <= len(_encode_cached("tube16", anim, kg=1.0))


def test_cli_knows_the_encoder_efforts():
    import codec.cli
    import codec.coder

    assert codec.cli.ENCODER_EFFORTS == codec.coder.EFFORTS
    assert codec.cli.ENCODER_EFFORTS[0] == codec.coder.DEFAULT_EFFORT


def test_lower_kg_costs_more_bits(tube16):
    assert len(_encode_cached("tube16", tube16, kg=0.2)) > len(
        _encode_cached("tube16", tube16, kg=1.0)
    )


def test_kg_target_met_at_float32_precision(tube16):
    """KG targets of 1e-5 and 1.5e-5 % are reachable on this tube (1e-6 % is met), so they must
    be met by what decode() returns, not only by the encoder's float64 model of it."""
    for target in (1e-5, 1.5e-5):
        out = decode(_encode_cached("tube16", tube16, kg=target))
        err = kg_error(tube16.positions, out.positions)
        assert err <= target, f"kg={target}: decoded KG {err}"


def test_default_target_is_a_kg_target(tube_t2):
    from codec.coder import DEFAULT_KG

    data = encode(tube_t2)
    assert data == encode(tube_t2, kg=DEFAULT_KG)
    assert kg_error(tube_t2.positions, decode(data).positions) <= DEFAULT_KG


# ------------------------------------------------------------------------------ rate target


def _reachable(anim: Animation, target: float) -> bool:
    """True when `target` bpvf leaves well over the fixed overhead (headers, connectivity,
    chunk framing and band headers) for the coefficients."""
    info = read_stream_info(encode(anim, max_error=float(np.ptp(anim.positions))))
    overhead = info.chunks[2].offset + len(info.levels) * 64  # framing + band header + counts
    return target * anim.frames * anim.vertices / 8 > 2 * overhead


BPVF_CASES = [
    ("tube40", lambda: tube(40), 3.0),
    ("tube40", lambda: tube(40), 7.0),
    ("rank2", lambda: lowrank_animation(24, 2), 6.0),
    ("grid-isolated", lambda: grid_animation(9, 11, frames=15, isolated=3), 6.0),
]


@pytest.mark.parametrize(
    ("name", "make", "target"), BPVF_CASES, ids=[f"{c[0]}-{c[2]}" for c in BPVF_CASES]
)
def test_bpvf_target_within_two_percent(name, make, target):
    anim = make()
    assert _reachable(anim, target)
    data = _encode_cached(name, anim, bpvf=target)
    rate = bpvf(len(data), anim.frames, anim.vertices)
    assert abs(rate - target) <= 0.02 * target, f"{name}: {rate:.4f} bpvf for target {target}"
    _check_same_structure(anim, decode(data))


def test_bpvf_target_on_real_sequence(real_sequence):
    cat = Animation(real_sequence.positions[:20], real_sequence.faces, fps=real_sequence.fps)
    target = 2.5
    data = encode(cat, bpvf=target)
    rate = bpvf(len(data), cat.frames, cat.vertices)
    assert abs(rate - target) <= 0.02 * target, f"walking-cat: {rate:.4f} bpvf"
    out = decode(data)
    _check_same_structure(cat, out)
    assert kg_error(cat.positions, out.positions) < 5.0


@pytest.mark.parametrize("kg", [0.3, 1.0])
def test_bpvf_reaches_the_kg_modes_error_at_its_size(real_sequence, kg):
    """At the size the kg mode reaches for a target, the bpvf mode must reach its error
    (within 1 %) and that size (within 0.4 % above): it searches what the kg mode searches.
    The former bpvf search (model allocation, then the basis at the size) was 6-8 % worse
    here, 54 % on the whole walking-cat at KG 0.3 %."""
    cat = Animation(real_sequence.positions[:20], real_sequence.faces, fps=real_sequence.fps)
    by_kg = encode(cat, kg=kg)
    kg_mode = kg_error(cat.positions, decode(by_kg).positions)
    rate = bpvf(len(by_kg), cat.frames, cat.vertices)
    by_rate = encode(cat, bpvf=rate)
    assert len(by_rate) <= 1.004 * len(by_kg)
    bpvf_mode = kg_error(cat.positions, decode(by_rate).positions)
    assert bpvf_mode <= 1.01 * kg_mode, f"bpvf mode KG {bpvf_mode:.4f} vs kg mode {kg_mode:.4f}"


def test_unreachable_bpvf_is_refused_with_the_smallest_size(tube16):
    """Below the coarsest stream (headers, connectivity, mean shape) the target cannot be
    met: a clear error naming the smallest size, not a silent 30x larger stream."""
    from codec.coder import RateUnreachable

    with pytest.raises(ValueError, match=r"below the smallest stream .* bpvf \(\d+ bytes") as err:
        encode(tube16, bpvf=0.01)
    assert isinstance(err.value, RateUnreachable)
    smallest = err.value.smallest_bpvf
    assert smallest > 0.01
    data = encode(tube16, bpvf=1.01 * smallest)  # just above it: reachable
    assert len(data) <= 1.004 * 1.01 * err.value.smallest_bytes


def test_levels_beyond_the_format_are_refused_fewer_are_applied_on_short_input(tube16):
    with pytest.raises(ValueError, match=r"levels must lie in 0\.\.24.*got 99"):
        encode(tube16, kg=1.0, levels=99)
    data = encode(tube16, kg=1.0, levels=24)  # 16 frames: 4 halvings, said by the header
    assert read_stream_info(data).header.levels == 4
    assert data == _encode_cached("tube16", tube16, kg=1.0)


def test_higher_bpvf_gives_lower_error():
    anim = tube(40)
    errs = [
        kg_error(anim.positions, decode(_encode_cached("tube40", anim, bpvf=b)).positions)
        for b in (3.0, 7.0)
    ]
    assert errs[1] < errs[0]


# ------------------------------------------------------------------------------ schemes x levels


@pytest.mark.parametrize("frames", [1, 2, 3, 15, 16, 17])
@pytest.mark.parametrize("scheme", SCHEMES)
def test_every_scheme_level_and_length(scheme, frames):
    anim = tube(frames, rings=3, segments=4)
    bound = 1e-2
    for levels in range(6):
        data = encode(anim, max_error=bound, scheme=scheme, levels=levels)
        info = read_stream_info(data)
        n = min(levels, math.ceil(math.log2(frames))) if frames > 1 else 0
        assert info.header.scheme == scheme
        assert info.header.levels == n
        assert info.header.frames == frames
        assert [lv.index for lv in info.levels] == list(range(n + 1))
        assert [lv.frames for lv in info.levels] == [
            -(-frames // 2 ** (n - k)) for k in range(n + 1)
        ]
        out = decode(data)
        assert out.positions.shape == anim.positions.shape, (scheme, levels, frames)
        assert max_error(anim.positions, out.positions) <= bound, (scheme, levels, frames)
        coarse = decode(data, levels=0)
        assert coarse.frames == -(-frames // 2**n)
        assert coarse.fps == pytest.approx(anim.fps / 2**n)


@pytest.mark.parametrize("spelling", ["[4,2]", "(2, 2)", (6, 2)])
def test_scheme_spellings(spelling, tube_t2):
    data = encode(tube_t2, max_error=1e-2, scheme=spelling)
    name = str(spelling).strip("[]()").replace(" ", "") if isinstance(spelling, str) else "6,2"
    assert read_stream_info(data).header.scheme == name
    assert name in SCHEME_NAMES.values()


# ------------------------------------------------------------------------------ i.i.d. mode


def test_iid_mode_round_trip(poly_anim):
    data = _encode_cached("polygons", poly_anim, kg=1.0, spatial=False)
    assert read_stream_info(data).header.spatial == SpatialMode.NONE
    out = decode(data)
    _check_same_structure(poly_anim, out)
    err = kg_error(poly_anim.positions, out.positions)
    assert 0.5 <= err <= 1.0


def test_iid_max_error_round_trip(isolated_anim):
    out = decode(encode(isolated_anim, max_error=1e-3, spatial=False))
    _check_same_structure(isolated_anim, out)
    assert max_error(isolated_anim.positions, out.positions) <= 1e-3


def test_spatial_prediction_beats_iid_on_a_smooth_mesh():
    anim = tube(16, rings=16, segments=16)
    spatial = encode(anim, kg=0.2, spatial=True)
    iid = encode(anim, kg=0.2, spatial=False)
    assert read_stream_info(spatial).header.spatial == SpatialMode.PARALLELOGRAM
    assert len(iid) > len(spatial)
    for data in (spatial, iid):
        assert kg_error(anim.positions, decode(data).positions) <= 0.2


# ------------------------------------------------------------------------------ progressive


PROGRESSIVE = [
    ("tube17", "4,2", 4, lambda: tube(17, rings=6, segments=10)),
    ("tube16", "2,2", 3, lambda: tube(16)),
    ("polygons", "6,2", 2, lambda: polygon_animation()),
    ("grid-isolated", "2,0", 5, lambda: grid_animation(9, 11, frames=15, isolated=3)),
    ("rank2", "4,2", 3, lambda: lowrank_animation(24, 2)),
]


@pytest.fixture(scope="module", params=PROGRESSIVE, ids=lambda p: f"{p[0]}-{p[1]}-L{p[2]}")
def progressive(request):
    name, scheme, levels, make = request.param
    anim = make()
    data = _encode_cached(name, anim, kg=0.5, scheme=scheme, levels=levels)
    return anim, data


def test_level_table_tiles_the_stream(progressive):
    _, data = progressive
    info = read_stream_info(data)
    lv = info.levels
    assert lv[0].offset == 0
    for a, b in zip(lv, lv[1:], strict=False):
        assert b.offset == a.offset + a.length
    assert lv[-1].offset + lv[-1].length == len(data) == info.size
    assert lv[0].length == info.chunks[2].offset + info.chunks[2].length


def test_every_chunk_aligned_prefix_decodes(progressive):
    anim, data = progressive
    info = read_stream_info(data)
    n, t = info.header.levels, anim.frames
    full = decode(data)
    for lv in info.levels:
        k = lv.index
        prefix = data[: lv.offset + lv.length]
        part = decode(prefix)
        assert part.frames == lv.frames == -(-t // 2 ** (n - k))
        assert part.vertices == anim.vertices
        assert part.fps == pytest.approx(anim.fps / 2 ** (n - k), rel=1e-12)
        assert part.faces == anim.faces
        # the same levels taken from the full stream give the very same frames
        same = decode(data, levels=k)
        np.testing.assert_array_equal(same.positions, part.positions)
        assert same.fps == part.fps
        # full rate: all T frames at the original rate, missing details as zero
        up = decode(prefix, full_rate=True)
        assert up.positions.shape == anim.positions.shape
        assert up.fps == pytest.approx(anim.fps, rel=1e-12)
        again = decode(data, levels=k, full_rate=True)
        np.testing.assert_array_equal(again.positions, up.positions)
    np.testing.assert_array_equal(decode(data, full_rate=True).positions, full.positions)
    np.testing.assert_array_equal(
        decode(data[: info.levels[-1].offset + info.levels[-1].length]).positions, full.positions
    )


def test_prefix_error_shrinks_with_levels(progressive):
    """Each added level brings the full-rate reconstruction closer to the input."""
    anim, data = progressive
    info = read_stream_info(data)
    errs = [
        kg_error(anim.positions, decode(data, levels=lv.index, full_rate=True).positions)
        for lv in info.levels
    ]
    assert errs[-1] <= 0.5
    assert all(b <= a * 1.05 for a, b in zip(errs, errs[1:], strict=False)), errs


def test_no_update_scheme_prefix_is_subsampled_full_decode():
    """With [2,0] (no update step) the LF of level k is exactly the input's even samples, so a
    prefix decodes to every 2^(N-k)-th frame of the full decode and meets the max-error bound."""
    anim = tube(17, rings=6, segments=10)
    bound = 2e-3
    data = encode(anim, max_error=bound, scheme="2,0", levels=4)
    info = read_stream_info(data)
    full = decode(data).positions
    n = info.header.levels
    for lv in info.levels:
        step = 2 ** (n - lv.index)
        part = decode(data[: lv.offset + lv.length]).positions
        np.testing.assert_allclose(part, full[::step], atol=1e-6)
        assert max_error(anim.positions[::step], part) <= bound


def test_trajectory_basis_streams():
    """Motion of rank 2 is coded with the trajectory basis; its streams meet the target and
    stay progressive (the basis coefficients travel with their levels)."""
    anim = lowrank_animation(24, 2)
    data = _encode_cached("rank2", anim, kg=0.5, scheme="4,2", levels=3)
    info = read_stream_info(data)
    assert info.header.basis, "a rank-2 motion should be coded with the trajectory basis"
    assert kg_error(anim.positions, decode(data).positions) <= 0.5
    plain = encode(anim, kg=0.5, levels=3, spatial=False)  # i.i.d. mode has no basis
    assert not read_stream_info(plain).header.basis
    assert len(data) < len(plain)


def test_prefix_before_lf_is_rejected(tube16):
    data = _encode_cached("tube16", tube16, kg=1.0)
    info = read_stream_info(data)
    for end in (info.chunks[0].offset + info.chunks[0].length, info.chunks[2].offset):
        with pytest.raises(FormatError):
            decode(data[:end])


def test_levels_argument_checked(tube16):
    data = _encode_cached("tube16", tube16, kg=1.0)
    info = read_stream_info(data)
    n = info.header.levels
    for bad in (-1, n + 1):
        with pytest.raises(ValueError):
            decode(data, levels=bad)
    prefix = data[: info.levels[1].offset + info.levels[1].length]
    with pytest.raises(FormatError):
        decode(prefix, levels=2)  # the prefix holds only one detail level


# ------------------------------------------------------------------------------ inputs


def test_faces_kept_exactly(poly_anim):
    """Face order, corner order (winding) and polygon sizes come back as given."""
    src = Animation(
        poly_anim.positions,
        Faces.from_lists([f[::-1] if i % 2 else f[1:] + f[:1] for i, f in
                          enumerate(poly_anim.faces.as_lists())][::-1]),
        fps=poly_anim.fps,
    )
    out = decode(encode(src, max_error=1e-2))
    assert out.faces.as_lists() == src.faces.as_lists()


def test_point_cloud_and_single_vertex():
    rng = np.random.default_rng(4)
    cloud = Animation(rng.normal(size=(5, 20, 3)).astype(np.float32), Faces.from_lists([]), 10.0)
    out = decode(encode(cloud, max_error=1e-2))
    assert out.faces.count == 0
    assert max_error(cloud.positions, out.positions) <= 1e-2
    one = Animation(rng.normal(size=(6, 1, 3)).astype(np.float32), Faces.from_lists([]), 10.0)
    assert max_error(one.positions, decode(encode(one, max_error=1e-2)).positions) <= 1e-2


def test_static_animation(tube16):
    still = Animation(np.repeat(tube16.positions[:1], 12, axis=0), tube16.faces, fps=30.0)
    data = encode(still, kg=0.5)
    out = decode(data)
    assert kg_error(still.positions, out.positions) <= 0.5
    # nothing moves: every frame decodes identically
    np.testing.assert_allclose(out.positions, np.repeat(out.positions[:1], 12, axis=0), atol=1e-6)


def test_float64_input_and_odd_fps():
    src = tube(9)
    src = Animation(src.positions.astype(np.float64), src.faces, fps=29.97)
    out = decode(encode(src, max_error=1e-3))
    assert out.fps == 29.97
    assert max_error(src.positions, out.positions) <= 1e-3


def test_encoding_is_deterministic(poly_anim):
    for kw in ({"kg": 1.0}, {"max_error": 1e-3}, {"kg": 1.0, "spatial": False}):
        assert encode(polygon_animation(), **kw) == _encode_cached("polygons", poly_anim, **kw)


_ENCODE_SAMPLE = """
import hashlib, sys
from codec.coder import encode
from codec.sample import sample_animation
from codec.segments import encode as encode_stream
data = encode(sample_animation(), kg=0.1)
sys.stdout.write(f"{len(data)} {hashlib.sha256(data).hexdigest()}")
for kw in ({"kg": 0.1}, {"bpvf": 4.0}):  # the layered stream (the CLI's and service's default)
    data = encode_stream(sample_animation(), **kw)
    sys.stdout.write(f" {kw} {len(data)} {hashlib.sha256(data).hexdigest()}")
"""


def test_stream_bytes_do_not_depend_on_blas_threads():
    """The same input gave different bytes with one and two BLAS threads (service workers vs
    the CLI): encode in fresh processes with each setting and compare (on this sample the
    bytes differed before BLAS was held to one thread inside encode, and the layered streams'
    before the layering ran under the same limit)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
        run = subprocess.run(
            [sys.executable, "-c", _ENCODE_SAMPLE], cwd=root, env=env, capture_output=True,
            text=True, timeout=300,
        )
        assert run.returncode == 0, run.stderr[-2000:]
        out.append(run.stdout)
    assert out[0] == out[1], f"1 thread: {out[0]}; 2 threads: {out[1]}"


def test_single_threaded_blas_covers_numpy_and_scipy():
    """Inside the encoder's limit every BLAS of the process runs one thread, scipy's own
    OpenBLAS too (loaded lazily by the basis code), and the limits come back afterwards."""
    from threadpoolctl import threadpool_info

    from codec.blas import single_threaded_blas

    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    with single_threaded_blas(), single_threaded_blas():  # re-entrant
        import scipy.linalg  # noqa: F401

        inside = {i["filepath"]: i["num_threads"] for i in threadpool_info()
                  if i["user_api"] == "blas"}  # fmt: skip
    after = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    assert len(inside) >= 2, inside  # numpy's and scipy's
    assert set(inside.values()) == {1}, inside
    assert {k: after[k] for k in before} == before


@pytest.mark.parametrize("target", [{"kg": 1.0}, {"bpvf": 32.0}, {"max_error": 1e-2}])
def test_progress_reports_climb_to_one(tube_t2, target):
    seen: list[float] = []
    encode(tube_t2, progress=seen.append, **target)
    assert seen, "no progress reported"
    assert all(0.0 <= f <= 1.0 for f in seen)
    assert seen == sorted(seen)
    assert seen[-1] == 1.0


def test_bad_arguments_raise_value_error(tube_t2):
    for kw in (
        {"kg": 1.0, "bpvf": 2.0},
        {"kg": 1.0, "max_error": 0.1},
        {"kg": 0.0},
        {"kg": -1.0},
        {"bpvf": float("nan")},
        {"max_error": float("inf")},
        {"scheme": "3,1"},
        {"levels": -1},
    ):
        with pytest.raises(ValueError):
            encode(tube_t2, **kw)


def test_bad_animations_raise_input_error(tube_t2):
    nan = tube_t2.positions.copy()
    nan[1, 5, 2] = np.nan
    with pytest.raises(InputError, match="frame 1, vertex 5"):
        encode(Animation(nan, tube_t2.faces), kg=1.0)
    with pytest.raises(InputError, match="empty mesh"):
        encode(Animation(np.zeros((3, 0, 3), np.float32), Faces.from_lists([])), kg=1.0)
    with pytest.raises(InputError):
        encode(Animation(tube_t2.positions[:, :10], tube_t2.faces), kg=1.0)  # index >= V
    flat = Animation(np.ones((4, 6, 3), np.float32), Faces.from_lists([[0, 1, 2]]))
    with pytest.raises(InputError, match="extent"):
        encode(flat, kg=1.0)
