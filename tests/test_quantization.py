"""Dead-zone uniform scalar quantization."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from codec.quantization import MAX_INDEX, dequantize, quantize

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
steps = st.floats(1e-4, 1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=100, deadline=None)
@given(x=hnp.arrays(np.float64, st.integers(0, 50), elements=finite), step=steps)
def test_error_at_most_half_a_step(x, step):
    q = quantize(x, step)
    assert q.dtype == np.int64 and q.shape == x.shape
    err = np.abs(dequantize(q, step) - x)
    assert np.all(err <= step / 2 * (1 + 1e-9) + 1e-12 * np.abs(x))


@settings(max_examples=100, deadline=None)
@given(
    x=hnp.arrays(np.float64, st.integers(1, 30), elements=finite),
    step=steps,
    deadzone=st.floats(0.0, 0.49),
)
def test_deadzone_error_bound_and_zero_bin(x, step, deadzone):
    q = quantize(x, step, deadzone)
    err = np.abs(dequantize(q, step) - x)
    # |x|/s - q lies in (dz - 1/2, dz + 1/2]: the error grows by at most dz steps
    assert np.all(err <= (0.5 + deadzone) * step * (1 + 1e-9) + 1e-12 * np.abs(x))
    # exactly the values inside the widened zero bin map to 0
    inside = np.abs(x) / step < 0.5 + deadzone
    np.testing.assert_array_equal(q == 0, inside)
    # a wider dead zone never gives a larger index magnitude
    assert np.all(np.abs(q) <= np.abs(quantize(x, step)))


def test_rounding_and_symmetry():
    x = np.array([0.0, 0.49, 0.5, 0.51, 1.49, 1.5, 2.5, -0.49, -0.5, -0.51, -2.5, 7.0])
    np.testing.assert_array_equal(quantize(x, 1.0), [0, 0, 1, 1, 1, 2, 3, 0, -1, -1, -3, 7])
    np.testing.assert_array_equal(quantize(-x, 1.0), -quantize(x, 1.0))
    np.testing.assert_array_equal(quantize(x * 0.25, 0.25), quantize(x, 1.0))


def test_deadzone_widens_only_the_zero_bin():
    x = np.array([0.5, 0.6, 0.79, 0.8, 1.3, 1.5, -0.79, -0.8])
    # floor(|x| + 0.5 - 0.3): zero bin is |x| < 0.8, then bins of width 1
    np.testing.assert_array_equal(quantize(x, 1.0, 0.3), [0, 0, 0, 1, 1, 1, 0, -1])
    assert quantize(np.array([0.5]), 1.0, 0.0)[0] == 1


def test_per_coordinate_steps_broadcast():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 10, 3)) * [1.0, 10.0, 100.0]
    step = np.array([0.1, 1.0, 10.0])
    q = quantize(x, step)
    np.testing.assert_array_equal(q, quantize(x / step, 1.0))
    assert np.all(np.abs(dequantize(q, step) - x) <= step / 2 + 1e-12)


@pytest.mark.parametrize("deadzone", [-0.1, 0.5, 0.7, float("nan")])
def test_bad_deadzone_rejected(deadzone):
    with pytest.raises(ValueError):
        quantize(np.ones(3), 1.0, deadzone)


def test_index_limit():
    assert quantize(np.array([float(MAX_INDEX)]), 1.0)[0] == MAX_INDEX
    for x in (2.0 * MAX_INDEX, 2.0**62):
        with pytest.raises(ValueError, match="step too small"):
            quantize(np.array([1.0, x]), 1.0)


@pytest.mark.parametrize("x", [2.0**63, 1e30, -1e30])
def test_index_limit_beyond_int64(x):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(ValueError):
            quantize(np.array([1.0, x]), 1.0)


def test_empty_input():
    q = quantize(np.zeros((0, 5, 3)), 0.1)
    assert q.shape == (0, 5, 3) and q.dtype == np.int64
    assert dequantize(q, 0.1).shape == (0, 5, 3)
