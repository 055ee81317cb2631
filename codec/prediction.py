"""Spatial prediction of quantized coefficients across the mesh, in breadth-first layers.

The stencils (`codec/stencils.py`) say which earlier vertices predict each vertex. Prediction
works on integers, exactly: `pred = floor((2 S + n) / (2 n))` for a weighted term sum `S` over
`n` predictions. The encoder computes every residual at once; the decoder runs one vectorised
step per layer.

Arrays of coefficients are handled as rows (vertices in processing order) by columns (fields x
coordinates), int64.
"""

from __future__ import annotations

import numpy as np

from codec.format import Predictor
from codec.stencils import Stencils


def _segment_sums(values: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Sum of `values[ptr[i]:ptr[i+1]]` for each i (empty segments give 0), along axis 0."""
    csum = np.zeros((len(values) + 1,) + values.shape[1:], dtype=values.dtype)
    np.cumsum(values, axis=0, out=csum[1:])
    return csum[ptr[1:]] - csum[ptr[:-1]]


def _rounded_mean(total: np.ndarray, divisor: np.ndarray) -> np.ndarray:
    """`floor((2 total + n) / (2 n))` row-wise; 0 where n == 0."""
    nd = np.maximum(divisor, 1)[:, None]
    pred = (2 * total + nd) // (2 * nd)
    pred[divisor == 0] = 0
    return pred


def _predict(
    rows: np.ndarray, st: Stencils, i0: int, i1: int, predictor: int
) -> np.ndarray:
    """Integer predictions of rows i0..i1 from `rows` (their terms must be filled in)."""
    m0, m1 = int(st.mean_ptr[i0]), int(st.mean_ptr[i1])
    n_mean = st.mean_div[i0:i1]
    if predictor == Predictor.MEAN:
        s_mean = _segment_sums(rows[st.mean_row[m0:m1]], st.mean_ptr[i0 : i1 + 1] - m0)
        return _rounded_mean(s_mean, n_mean)
    t0, t1 = int(st.term_ptr[i0]), int(st.term_ptr[i1])
    gathered = rows[st.term_row[t0:t1]] * st.term_weight[t0:t1, None]
    s_par = _segment_sums(gathered, st.term_ptr[i0 : i1 + 1] - t0)
    n_par = st.divisor[i0:i1]
    if predictor == Predictor.PARALLELOGRAM:
        return _rounded_mean(s_par, n_par)
    s_mean = _segment_sums(rows[st.mean_row[m0:m1]], st.mean_ptr[i0 : i1 + 1] - m0)
    # the mean of the two rounded-free predictions, rounded half up, where both exist
    a = np.maximum(n_par, 1)[:, None]
    b = np.maximum(n_mean, 1)[:, None]
    both = (2 * (s_par * b + s_mean * a) + 2 * a * b) // (4 * a * b)
    only_mean = _rounded_mean(s_mean, n_mean)
    pred = np.where(((n_par > 0) & (n_mean > 0))[:, None], both, _rounded_mean(s_par, n_par))
    return np.where(((n_par == 0) & (n_mean > 0))[:, None], only_mean, pred)


COLUMN_BLOCK = 24
"""Columns predicted together by the whole-array (encoder) paths: bounds their memory."""


def to_residuals(rows: np.ndarray, st: Stencils, predictor: int = 0) -> np.ndarray:
    """Prediction residuals of `(V, C)` int64 coefficients given in processing order, with a
    `Predictor` (PARALLELOGRAM, BLEND or MEAN)."""
    out = np.empty_like(rows)
    for c0 in range(0, rows.shape[1], COLUMN_BLOCK):
        block = rows[:, c0 : c0 + COLUMN_BLOCK]
        out[:, c0 : c0 + COLUMN_BLOCK] = block - _predict(block, st, 0, st.vertices, predictor)
    return out


def order0_bits(values: np.ndarray) -> float:
    """Order-0 entropy (bits) of integer columns grouped by coordinate (column % 3); values
    beyond +-64 are charged an Elias-gamma-like escape. A cheap rate estimate."""
    total = 0.0
    for c in range(min(3, values.shape[1])):
        raw = values[:, c::3].ravel()
        big = np.abs(raw) > 64
        total += float((2.0 * np.log2(np.abs(raw[big])) + 1.0).sum())
        counts = np.bincount(np.clip(raw, -65, 65) + 65, minlength=131)
        counts = counts[counts > 0]
        total -= float((counts * np.log2(counts / counts.sum())).sum())
    return total


def _column_bits(values: np.ndarray) -> np.ndarray:
    """Order-0 entropy (bits) of each integer column, escape-charged beyond +-64."""
    out = np.zeros(values.shape[1])
    for j in range(values.shape[1]):
        out[j] = order0_bits(values[:, j : j + 1])
    return out


def best_residuals(rows: np.ndarray, st: Stencils) -> tuple[np.ndarray, int]:
    """Residuals under whichever `Predictor` has the lowest order-0 entropy over the whole
    block; returns (residuals, predictor)."""
    if not st.mean_row.size or not rows.size:
        return to_residuals(rows, st), Predictor.PARALLELOGRAM
    options = [to_residuals(rows, st, p) for p in Predictor]
    best = int(np.argmin([order0_bits(r) for r in options]))
    return options[best], best


def column_residuals(rows: np.ndarray, st: Stencils) -> tuple[np.ndarray, np.ndarray]:
    """Residuals with the best `Predictor` per column; returns (residuals, predictors)."""
    if not st.mean_row.size or not rows.size:
        return to_residuals(rows, st), np.zeros(rows.shape[1], dtype=np.int64)
    options = np.stack([to_residuals(rows, st, p) for p in Predictor])  # (3, V, C)
    choice = np.argmin(np.stack([_column_bits(r) for r in options]), axis=0)
    return options[choice, :, np.arange(rows.shape[1])].T.copy(), choice.astype(np.int64)


def from_column_residuals(
    residuals: np.ndarray, st: Stencils, predictors: np.ndarray
) -> np.ndarray:
    """Inverse of `column_residuals`."""
    rows = np.zeros_like(residuals)
    for p in Predictor:
        cols = np.flatnonzero(predictors == p)
        if len(cols):
            rows[:, cols] = from_residuals(residuals[:, cols], st, p)
    return rows


def from_residuals(residuals: np.ndarray, st: Stencils, predictor: int = 0) -> np.ndarray:
    """Inverse of `to_residuals`: one vectorised step per layer."""
    rows = np.zeros_like(residuals)
    ls = st.layer_start
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        rows[i0:i1] = residuals[i0:i1] + _predict(rows, st, i0, i1, predictor)
    return rows


def float_residuals(rows: np.ndarray, st: Stencils) -> np.ndarray:
    """Unquantized prediction residuals `(V, C)` float64 (for rate estimation)."""
    out = np.empty(rows.shape, dtype=np.float64)
    for c0 in range(0, rows.shape[1], COLUMN_BLOCK):
        block = rows[:, c0 : c0 + COLUMN_BLOCK]
        gathered = block[st.term_row] * st.term_weight[:, None]
        total = _segment_sums(gathered, st.term_ptr)
        out[:, c0 : c0 + COLUMN_BLOCK] = block - total / np.maximum(st.divisor, 1)[:, None]
    return out
