"""Spatial prediction of quantized coefficients across the mesh, in breadth-first layers.

The stencils (`codec/stencils.py`) say which earlier vertices predict each vertex. Prediction
works on integers, exactly: `pred = floor((2 S + n) / (2 n))` for a weighted term sum `S` over
`n` predictions. Compiled kernels run over the rows in processing order (the
decoder's terms always point to rows it has already rebuilt).

Arrays of coefficients are handled as rows (vertices in processing order) by columns (fields x
coordinates), int64.
"""

from __future__ import annotations

import numpy as np

from codec.format import Predictor
from codec.jit import kernel
from codec.stencils import Stencils

_PARALLELOGRAM = int(Predictor.PARALLELOGRAM)
_BLEND = int(Predictor.BLEND)
_MEAN = int(Predictor.MEAN)


@kernel
def row_sums(
    rows: np.ndarray,
    i: int,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    mean_ptr: np.ndarray,
    mean_row: np.ndarray,
    s_par: np.ndarray,
    s_mean: np.ndarray,
    need_par: bool,
    need_mean: bool,
) -> None:
    """Row i's weighted parallelogram sums into s_par and neighbour sums into s_mean
    `(n_cols,)` (docs/format.md 6.4), each only when needed (else left 0)."""
    s_par[:] = 0
    s_mean[:] = 0
    n_cols = rows.shape[1]
    if need_par:
        for t in range(term_ptr[i], term_ptr[i + 1]):
            r, w = term_row[t], term_weight[t]
            for j in range(n_cols):
                s_par[j] += w * rows[r, j]
    if need_mean:
        for t in range(mean_ptr[i], mean_ptr[i + 1]):
            r = mean_row[t]
            for j in range(n_cols):
                s_mean[j] += rows[r, j]


@kernel
def predicted(p: int, s_par: int, s_mean: int, n_par: int, n_mean: int) -> int:
    """The prediction of `Predictor` p (docs/format.md 6.4, exact integer rounding) from the
    parallelogram sum s_par over divisor n_par and the neighbour sum s_mean of n_mean."""
    if p == _PARALLELOGRAM or (p == _BLEND and n_mean == 0):
        return (2 * s_par + n_par) // (2 * n_par) if n_par > 0 else 0
    if p == _MEAN or n_par == 0:
        return (2 * s_mean + n_mean) // (2 * n_mean) if n_mean > 0 else 0
    ab = n_par * n_mean
    return (2 * (s_par * n_mean + s_mean * n_par) + 2 * ab) // (4 * ab)


@kernel
def _predict_kernel(
    rows: np.ndarray,
    residuals: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    divisor: np.ndarray,
    mean_ptr: np.ndarray,
    mean_row: np.ndarray,
    predictors: np.ndarray,
    inverse: bool,
) -> None:
    """Row by row in processing order, each column j with its `Predictor` predictors[j]:
    `residuals = rows - pred` (forward) or `rows = residuals + pred` (inverse; the terms point
    to earlier rows, already rebuilt)."""
    n, n_cols = rows.shape
    s_par = np.zeros(n_cols, dtype=np.int64)
    s_mean = np.zeros(n_cols, dtype=np.int64)
    need_par = False
    need_mean = False
    for j in range(n_cols):
        need_par |= predictors[j] != _MEAN
        need_mean |= predictors[j] != _PARALLELOGRAM
    for i in range(n):
        n_par = divisor[i]
        n_mean = mean_ptr[i + 1] - mean_ptr[i]
        row_sums(rows, i, term_ptr, term_row, term_weight, mean_ptr, mean_row, s_par, s_mean,
                 need_par, need_mean)  # fmt: skip
        for j in range(n_cols):
            pred = predicted(predictors[j], s_par[j], s_mean[j], n_par, n_mean)
            if inverse:
                rows[i, j] = residuals[i, j] + pred
            else:
                residuals[i, j] = rows[i, j] - pred


def _run(
    rows: np.ndarray,
    residuals: np.ndarray,
    st: Stencils,
    predictor: int | np.ndarray,
    inverse: bool,
) -> None:
    n_cols = rows.shape[1]
    per_column = np.broadcast_to(np.asarray(predictor, dtype=np.int64), (n_cols,))
    if np.any((per_column < 0) | (per_column >= len(Predictor))):
        raise ValueError(f"unknown predictor in {predictor}")
    _predict_kernel(
        rows,
        residuals,
        st.term_ptr,
        st.term_row,
        st.term_weight,
        st.divisor,
        st.mean_ptr,
        st.mean_row,
        np.ascontiguousarray(per_column),
        inverse,
    )


def to_residuals(rows: np.ndarray, st: Stencils, predictor: int | np.ndarray = 0) -> np.ndarray:
    """Prediction residuals of `(V, C)` int64 coefficients given in processing order, with a
    `Predictor` (PARALLELOGRAM, BLEND or MEAN), or one per column (`(C,)` array)."""
    out = np.empty(rows.shape, dtype=np.int64)
    _run(np.ascontiguousarray(rows, dtype=np.int64), out, st, predictor, False)
    return out


def from_residuals(
    residuals: np.ndarray, st: Stencils, predictor: int | np.ndarray = 0
) -> np.ndarray:
    """Inverse of `to_residuals`: rows rebuilt one by one in processing order."""
    rows = np.zeros(residuals.shape, dtype=np.int64)
    _run(rows, np.ascontiguousarray(residuals, dtype=np.int64), st, predictor, True)
    return rows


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


@kernel
def _column_bits_kernel(values: np.ndarray, out: np.ndarray) -> None:
    n, n_cols = values.shape
    hist = np.zeros((n_cols, 131), dtype=np.int64)
    extra = np.zeros(n_cols)
    for i in range(n):
        for j in range(n_cols):
            v = values[i, j]
            if v > 64 or v < -64:
                extra[j] += 2.0 * np.log2(abs(v)) + 1.0
            hist[j, min(max(v, -65), 65) + 65] += 1
    for j in range(n_cols):
        bits = 0.0
        for c in hist[j]:
            if c > 0:
                bits -= c * np.log2(c / n)
        out[j] = bits + extra[j]


def _column_bits(values: np.ndarray) -> np.ndarray:
    """Order-0 entropy (bits) of each integer column, escape-charged beyond +-64."""
    out = np.zeros(values.shape[1])
    if values.shape[0]:
        _column_bits_kernel(np.ascontiguousarray(values, dtype=np.int64), out)
    return out


def column_bits(values: np.ndarray) -> np.ndarray:
    """`(C,)` order-0 entropy (bits) of each column of `(V, C)` integers (escape-charged
    beyond +-64, like `order0_bits`): a cheap per-column rate estimate."""
    return _column_bits(values)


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
    return from_residuals(residuals, st, predictors)


@kernel
def _float_kernel(
    rows: np.ndarray,
    out: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    divisor: np.ndarray,
) -> None:
    n, n_cols = rows.shape
    for i in range(n):
        t0, t1 = term_ptr[i], term_ptr[i + 1]
        d = max(divisor[i], 1)
        for j in range(n_cols):
            total = 0.0
            for t in range(t0, t1):
                total += term_weight[t] * rows[term_row[t], j]
            out[i, j] = rows[i, j] - total / d


def float_residuals(rows: np.ndarray, st: Stencils) -> np.ndarray:
    """Unquantized parallelogram prediction residuals `(V, C)` float64 (for rate estimation)."""
    out = np.empty(rows.shape, dtype=np.float64)
    _float_kernel(
        np.ascontiguousarray(rows, dtype=np.float64),
        out,
        st.term_ptr,
        st.term_row,
        st.term_weight,
        st.divisor,
    )
    return out


@kernel
def _dpcm_kernel(
    x: np.ndarray,
    rows: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    divisor: np.ndarray,
    mean_ptr: np.ndarray,
    mean_row: np.ndarray,
    predictors: np.ndarray,
    deadzone: float,
) -> None:
    n, n_cols = rows.shape
    s_par = np.zeros(n_cols, dtype=np.int64)
    s_mean = np.zeros(n_cols, dtype=np.int64)
    need_par = False
    need_mean = False
    for j in range(n_cols):
        need_par |= predictors[j] != _MEAN
        need_mean |= predictors[j] != _PARALLELOGRAM
    for i in range(n):
        n_par = divisor[i]
        n_mean = mean_ptr[i + 1] - mean_ptr[i]
        row_sums(rows, i, term_ptr, term_row, term_weight, mean_ptr, mean_row, s_par, s_mean,
                 need_par, need_mean)  # fmt: skip
        for j in range(n_cols):
            pred = predicted(predictors[j], s_par[j], s_mean[j], n_par, n_mean)
            e = x[i, j] - pred
            m = np.floor(abs(e) + 0.5 - deadzone)
            if m < 0:
                m = 0.0
            r = int(m)
            rows[i, j] = pred + (r if e >= 0 else -r)


def dpcm_quantize(
    x: np.ndarray, st: Stencils, predictors: np.ndarray, deadzone: float
) -> np.ndarray:
    """Indices `(V, C)` int64 (processing order) of values `x` already divided by their step,
    chosen in prediction order so that each prediction residual is `x - pred` rounded with a
    dead zone `deadzone` (in [0, 1/2); 0: plain rounding of x): residuals shrink toward 0,
    each decoded value within (1/2 + deadzone) of x."""
    rows = np.zeros(x.shape, dtype=np.int64)
    per_column = np.ascontiguousarray(np.broadcast_to(np.asarray(predictors, np.int64),
                                                      (x.shape[1],)))
    _dpcm_kernel(np.ascontiguousarray(x, dtype=np.float64), rows, st.term_ptr, st.term_row,
                 st.term_weight, st.divisor, st.mean_ptr, st.mean_row, per_column,
                 float(deadzone))
    return rows
