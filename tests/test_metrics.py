"""Tests of codec.metrics: analytic cases, invariances and shape checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codec.metrics import bbox_diagonal, bpvf, kg_error, max_error, rmse, sted


def _anim(seed: int = 0, t: int = 5, v: int = 7) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(t, v, 3))


def test_identical_is_zero() -> None:
    a = _anim()
    assert kg_error(a, a.copy()) == 0.0
    assert rmse(a, a.copy()) == 0.0
    assert max_error(a, a.copy()) == 0.0


def test_kg_of_centroid_replacement_is_100() -> None:
    # Decoding every vertex to its frame's centroid is exactly the KG denominator.
    a = _anim(1)
    centroid = np.broadcast_to(a.mean(axis=1, keepdims=True), a.shape)
    assert kg_error(a, centroid) == pytest.approx(100.0, rel=1e-12)


@pytest.mark.parametrize("s", [0.0, 0.01, 0.5, 2.0])
def test_kg_scales_linearly_with_deviation_from_centroid(s: float) -> None:
    a = _anim(2)
    c = a.mean(axis=1, keepdims=True)
    decoded = c + (1.0 - s) * (a - c)  # error = s * (a - c)
    assert kg_error(a, decoded) == pytest.approx(100.0 * s, rel=1e-10, abs=1e-12)


def test_kg_analytic_value() -> None:
    # Two vertices at +-1 on x in one frame: ||A - E(A)||_F = sqrt(2). Error 0.1 on one coord.
    a = np.array([[[1.0, 0, 0], [-1.0, 0, 0]]])
    b = a.copy()
    b[0, 0, 1] += 0.1
    assert kg_error(a, b) == pytest.approx(100 * 0.1 / np.sqrt(2))


@settings(max_examples=25, deadline=None)
@given(
    shift=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    scale=st.floats(0.01, 100.0),
)
def test_kg_invariant_to_translation_and_scale(shift: list[float], scale: float) -> None:
    a = _anim(3)
    b = a + 0.01 * _anim(4)
    base = kg_error(a, b)
    off = np.array(shift)
    assert kg_error(scale * a + off, scale * b + off) == pytest.approx(base, rel=1e-6)


def test_kg_per_frame_translation_of_original_does_not_change_denominator() -> None:
    # Moving whole frames (rigid translation per frame) leaves A - E(A) unchanged.
    a = _anim(5)
    b = a + 0.02 * _anim(6)
    moves = np.random.default_rng(7).normal(size=(a.shape[0], 1, 3)) * 50
    assert kg_error(a + moves, b + moves) == pytest.approx(kg_error(a, b), rel=1e-9)


def test_kg_symmetric_only_in_numerator() -> None:
    a = _anim(8)
    b = 3.0 * _anim(9)
    assert kg_error(a, b) != pytest.approx(kg_error(b, a))


def test_kg_degenerate_original() -> None:
    a = np.zeros((2, 3, 3))
    assert kg_error(a, a) == 0.0
    assert kg_error(a, a + 1.0) == float("inf")


def test_kg_float32_input_computed_in_float64() -> None:
    a = _anim(10).astype(np.float32)
    b = (a + np.float32(1e-4)).astype(np.float32)
    ref = kg_error(a.astype(np.float64), b.astype(np.float64))
    assert kg_error(a, b) == ref


def test_rmse_analytic() -> None:
    a = np.zeros((2, 2, 3))
    a[0, 1] = [3.0, 4.0, 0.0]  # frame-0 bbox diagonal = 5
    b = a.copy()
    b[1, 0] += [0.0, 0.0, 2.0]  # one vertex-frame off by 2 of 4 total
    assert rmse(a, b, relative=False) == pytest.approx(np.sqrt(4.0 / 4))
    assert rmse(a, b) == pytest.approx(1.0 / 5.0)
    assert bbox_diagonal(a) == pytest.approx(5.0)


def test_rmse_relative_scale_invariant() -> None:
    a = _anim(11)
    b = a + 0.01 * _anim(12)
    assert rmse(7.0 * a, 7.0 * b) == pytest.approx(rmse(a, b))
    assert rmse(7.0 * a, 7.0 * b, relative=False) == pytest.approx(7.0 * rmse(a, b, relative=False))


def test_max_error() -> None:
    a = _anim(13)
    b = a.copy()
    b[2, 3, 1] -= 0.25
    b[0, 0, 0] += 0.125
    assert max_error(a, b) == pytest.approx(0.25)


def test_bpvf() -> None:
    assert bpvf(1000, 10, 100) == pytest.approx(8.0)
    assert bpvf(0, 1, 1) == 0.0
    with pytest.raises(ValueError):
        bpvf(10, 0, 5)
    with pytest.raises(ValueError):
        bpvf(-1, 1, 5)


@pytest.mark.parametrize("fn", [kg_error, rmse, max_error])
def test_shape_mismatch_raises(fn) -> None:  # type: ignore[no-untyped-def]
    a = _anim(14)
    with pytest.raises(ValueError, match="do not match"):
        fn(a, a[:, :-1])
    with pytest.raises(ValueError, match="vertices, 3"):
        fn(a[..., :2], a[..., :2])
    with pytest.raises(ValueError):
        fn(a[0], a[0])


def test_sted_zero_for_identical_and_grows_with_noise() -> None:
    a = _anim(15, t=6, v=4)
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    assert sted(a, a, tri) == (0.0, 0.0, 0.0)
    noise = _anim(16, t=6, v=4)
    small = sted(a, a + 1e-3 * noise, tri)[2]
    large = sted(a, a + 1e-2 * noise, tri)[2]
    assert 0.0 < small < large


def test_sted_spatial_part_of_uniform_scale() -> None:
    # Scaling every frame by 1.1 changes every edge length by exactly 10 %.
    a = _anim(17, t=3, v=4)
    tri = np.array([[0, 1, 2], [1, 2, 3]])
    s, _, _ = sted(a, 1.1 * a, tri)
    assert s == pytest.approx(0.1)


def test_sted_rejects_bad_triangles() -> None:
    a = _anim(18, t=2, v=3)
    with pytest.raises(ValueError):
        sted(a, a, np.array([[0, 1, 3]]))
