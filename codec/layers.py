"""Quality layers (docs/format.md 11): what the encoder (codec.layers_encoder) and the
decoder (codec.layers_decoder) share. The BASIS layers' header structs and bounds; the
indices at a shift and their values (`at_shift`, `index_values`); the refinement's rank code
(docs/format.md 11.5 (a)) both ways, `refinement_residuals` (encoder) and the in-place
`_refine_kernel` (decoder) over the same interval and clamped prediction; and the
reconstruction of a prefix (`reconstruct`) from a `BasisState`, which the decoder runs on
what it decoded and the encoder on its own indices (so each prefix's recorded KG is what a
decoder reproduces).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from codec.container import (
    StreamHeader,
    subband_frame_counts,
)
from codec.entropy import parent_activity
from codec.format import Predictor
from codec.jit import kernel
from codec.prediction import (
    order0_bits,
    predicted,
    row_sums,
)
from codec.stencils import Stencils

BASIS_LAYER_HEADER = struct.Struct("<IBBH3d")
"""Layer 0 of a basis segment: K, L (BASIS layers), flags (0), 0, mean / field / coef steps."""

LAYER_STEP = struct.Struct("<B3xIII")
"""Every BASIS layer: shift b_j, 3 zero bytes, components K_j present after it, refined
columns [R0, R1)."""

MAX_SHIFT = 30
"""Largest shift of a BASIS layer (docs/format.md 11.5)."""

INDEX_LIMIT = 1 << 52
"""Indices beyond this magnitude are rejected (docs/format.md 6.5)."""


def at_shift(q: np.ndarray, b: int) -> np.ndarray:
    """Index at shift b of final indices q: `sign(q) * floor(|q| / 2^b)` (bit planes)."""
    return np.sign(q) * (np.abs(q) >> b)


def index_values(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float64 values of `(V, w)` indices `a` at the columns' shifts `b` `(w,)`: 0, or
    sign(a) ((|a| + 1/2) 2^b - 1/2) (exactly `a` at shift 0)."""
    b = np.asarray(b, dtype=np.int64)
    if not np.any(b):
        return a.astype(np.float64)
    scale = np.ldexp(1.0, b)[None, :]
    mag = (np.abs(a).astype(np.float64) + 0.5) * scale - 0.5
    out = np.where(a == 0, 0.0, np.sign(a) * mag)
    exact = b == 0
    out[:, exact] = a[:, exact]
    return out


def refinement_interval(old: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The interval [lo, hi] of the indices at shift b - d that index `old` (shift b) stands
    for: `[a 2^d, a 2^d + 2^d - 1]` for a > 0, its mirror for a < 0, `[1 - 2^d, 2^d - 1]` for
    0. `d`: `(w,)` bits per column of the `(V, w)` indices."""
    d = np.asarray(d, dtype=np.int64)[None, :]
    span = np.left_shift(1, d) - 1
    base = np.left_shift(old, d)
    lo = np.where(old > 0, base, np.where(old < 0, base - span, -span))
    hi = np.where(old > 0, base + span, np.where(old < 0, base, span))
    return lo, hi


@kernel
def unranked(r: int, pred: int, lo: int, hi: int) -> int:
    """The index of rank `r` (0 <= r <= hi - lo) in [lo, hi] by its distance to `pred`
    (docs/format.md 11.5: 0 for pred, then pred + 1, pred - 1, pred + 2, ... skipping values
    outside), the inverse of the rank `_clamped_kernel` codes."""
    up = hi - pred
    down = pred - lo
    if r <= 2 * min(up, down):
        return pred + ((r + 1) // 2 if r % 2 == 1 else -(r // 2))
    if up > down:
        return pred + r - down
    return pred + up - r


@kernel
def _clamped_kernel(
    rows: np.ndarray,
    residuals: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    divisor: np.ndarray,
    mean_ptr: np.ndarray,
    mean_row: np.ndarray,
    predictors: np.ndarray,
    inverse: bool,
) -> int:
    """codec.prediction's spatial prediction (docs/format.md 6.4) `p`, clamped to [lo, hi] of
    each entry, and the *rank* of the index x in [lo, hi] by its distance to p (docs/format.md
    11.5: 0 for p, then p + 1, p - 1, p + 2, ... skipping values outside): `residuals =
    rank(rows)` or `rows = unrank(residuals)`. Inverse: returns 1 + the first row whose rank
    is outside the interval (0 if none)."""
    n, n_cols = rows.shape
    s_par = np.zeros(n_cols, dtype=np.int64)
    s_mean = np.zeros(n_cols, dtype=np.int64)
    for i in range(n):
        n_par = divisor[i]
        n_mean = mean_ptr[i + 1] - mean_ptr[i]
        row_sums(rows, i, term_ptr, term_row, term_weight, mean_ptr, mean_row, s_par, s_mean,
                 True, True)  # fmt: skip
        for j in range(n_cols):
            pred = predicted(predictors[j], s_par[j], s_mean[j], n_par, n_mean)
            pred = min(max(pred, lo[i, j]), hi[i, j])
            up = hi[i, j] - pred
            down = pred - lo[i, j]
            if inverse:
                r = residuals[i, j]
                if r < 0 or r > up + down:
                    return i + 1
                rows[i, j] = unranked(r, pred, lo[i, j], hi[i, j])
            else:
                delta = rows[i, j] - pred
                if delta > 0:
                    residuals[i, j] = 2 * delta - 1 if delta <= down else down + delta
                else:
                    residuals[i, j] = -2 * delta if -delta <= up else up - delta
    return 0


def _clamped(
    rows: np.ndarray,
    residuals: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    st: Stencils,
    predictors: np.ndarray,
    inverse: bool,
) -> int:
    return int(
        _clamped_kernel(
            rows,
            residuals,
            np.ascontiguousarray(lo, dtype=np.int64),
            np.ascontiguousarray(hi, dtype=np.int64),
            st.term_ptr,
            st.term_row,
            st.term_weight,
            st.divisor,
            st.mean_ptr,
            st.mean_row,
            np.ascontiguousarray(predictors, dtype=np.int64),
            inverse,
        )
    )


@kernel
def _group_prepare_kernel(rows: np.ndarray, d: np.ndarray, act: np.ndarray) -> int:
    """Before the refinement of a group's `(V, w)` indices `rows` (processing order) by `d`
    `(w,)` bits: its parent activity `act` `(V, 3)` (docs/format.md 11.5 (a), 0 past w);
    returns 1 + the first row whose index would leave the 2^52 bound (0 if none)."""
    n, w = rows.shape
    for i in range(n):
        for j in range(3):
            act[i, j] = 0
        for j in range(w):
            a = abs(rows[i, j])
            if a > (INDEX_LIMIT >> d[j]):
                return i + 1
            level = 16 * a
            c = 0
            for t in (2, 6, 16, 40, 96):
                if t <= level:
                    c += 1
            act[i, j] = c
    return 0


@kernel
def _refine_kernel(
    rows: np.ndarray,
    d: np.ndarray,
    residuals: np.ndarray,
    term_ptr: np.ndarray,
    term_row: np.ndarray,
    term_weight: np.ndarray,
    divisor: np.ndarray,
    mean_ptr: np.ndarray,
    mean_row: np.ndarray,
    predictors: np.ndarray,
) -> int:
    """The refinement of a group in place (docs/format.md 11.5 (a)): `rows` `(V, w)` the
    indices before (a view of the decoder's processing-order indices), each taken by `d[j]`
    bits to the index of rank `residuals[i, j]` in its interval around the clamped spatial
    prediction (the `_clamped_kernel` inverse with the interval of `refinement_interval`,
    computed row by row; the term rows are earlier rows, refined already). Returns 1 + the
    first row with a rank outside its interval (0 if none)."""
    n, w = rows.shape
    s_par = np.zeros(w, dtype=np.int64)
    s_mean = np.zeros(w, dtype=np.int64)
    for i in range(n):
        n_par = divisor[i]
        n_mean = mean_ptr[i + 1] - mean_ptr[i]
        row_sums(rows, i, term_ptr, term_row, term_weight, mean_ptr, mean_row, s_par, s_mean,
                 True, True)  # fmt: skip
        for j in range(w):
            old = rows[i, j]
            span = (np.int64(1) << d[j]) - 1
            base = old << d[j]
            if old > 0:
                lo, hi = base, base + span
            elif old < 0:
                lo, hi = base - span, base
            else:
                lo, hi = -span, span
            pred = predicted(predictors[j], s_par[j], s_mean[j], n_par, n_mean)
            pred = min(max(pred, lo), hi)
            r = residuals[i, j]
            if r < 0 or r > hi - lo:
                return i + 1
            rows[i, j] = unranked(r, pred, lo, hi)
    return 0


def refinement_residuals(
    new: np.ndarray, old: np.ndarray, d: np.ndarray, st: Stencils
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals of refined indices `new` `(V, w)` (processing order) against the clamped
    spatial prediction, with the predictor per column whose residuals have the lowest
    order-0 entropy; returns (residuals, predictors)."""
    lo, hi = refinement_interval(old, d)
    rows = np.ascontiguousarray(new, dtype=np.int64)
    w = rows.shape[1]
    options = list(Predictor) if st.mean_row.size else [Predictor.PARALLELOGRAM]
    best: list[tuple[float, np.ndarray]] = [(np.inf, np.zeros(0))] * w
    choice = np.zeros(w, dtype=np.int64)
    out = np.empty_like(rows)
    for p in options:
        res = np.empty_like(rows)
        _clamped(rows, res, lo, hi, st, np.full(w, int(p)), False)
        for c in range(w):
            bits = order0_bits(res[:, c : c + 1])
            if bits < best[c][0]:
                best[c] = (bits, res[:, c])
                choice[c] = int(p)
    for c in range(w):
        out[:, c] = best[c][1]
    return out, choice


def _group_activity(old: np.ndarray) -> np.ndarray:
    """`(V, 3)` parent activity of a refinement group from its `(V, w)` indices before it."""
    pad = np.zeros((old.shape[0], 3), dtype=np.int64)
    pad[:, : old.shape[1]] = np.abs(old)
    return parent_activity(pad, old.shape[0])


def _u32_block(payload: bytes) -> bytes:
    return struct.pack("<I", len(payload)) + payload



@dataclass
class BasisState:
    components: int
    basis_layers: int
    steps: tuple[float, float, float]  # mean, field, coefficient
    scales: np.ndarray  # (K + 1,) float64, the translation's sqrt(V) last
    index: np.ndarray  # (V, 3 + K_j) int64 of the present columns (grows): rows in the
    # decoder's processing order, in vertex order for `reconstruct`
    coefs: list[np.ndarray]  # per subband (n_b, 3, K_j) float64 coefficients (grows)
    translation: list[np.ndarray]  # per subband (n_b, 3, 1), from layer 0
    shifts: np.ndarray | None = None  # (3 + K,) each column's shift
    present: int = 0  # K_j
    layers: int = 0  # BASIS layers added



def reconstruct(
    h: StreamHeader,
    v: int,
    lens: list[int],
    bands: list[np.ndarray],
    bs: BasisState | None,
    k: int,
    full_rate: bool,
) -> np.ndarray:
    """float32 positions of a segment's prefix (docs/format.md 11.5): the decoded residual
    subbands `bands` (`(n_b, V, 3)` float64, the first few; the rest zero) plus the basis of
    `bs` (its present columns at their shifts), `k` detail levels, full rate or not. May be
    non-finite for a corrupt stream (no warning)."""
    from codec.decoder import basis_part, synthesize

    _, detail_lens = subband_frame_counts(h)
    have = bands[: k + 1]
    while len(have) < k + 1:
        have.append(np.zeros((lens[len(have)], v, 3)))
    # a corrupt stream may overflow float32: no warning, the caller refuses it
    with np.errstate(over="ignore", invalid="ignore"):
        positions = synthesize(have, detail_lens, k, full_rate, h, skip_zero=bs is not None)
        if bs is None:
            assert positions is not None
            return positions.astype(np.float32)
        kc = bs.present
        assert bs.shifts is not None
        mean = index_values(bs.index[:, :3], bs.shifts[:3]) * bs.steps[0]
        fields = index_values(bs.index[:, 3 : 3 + kc], bs.shifts[3 : 3 + kc]).T * bs.steps[1]
        coefs = [  # the details applied, the translation last
            np.concatenate([c, t], axis=2)
            for c, t in zip(bs.coefs[: k + 1], bs.translation, strict=False)
        ]
        if positions is None:
            return basis_part(mean, fields, coefs, h, k, full_rate, np.float32)
        positions += basis_part(mean, fields, coefs, h, k, full_rate)
        return positions.astype(np.float32)



__all__ = [
    "BASIS_LAYER_HEADER",
    "INDEX_LIMIT",
    "LAYER_STEP",
    "MAX_SHIFT",
    "BasisState",
    "at_shift",
    "index_values",
    "reconstruct",
    "refinement_interval",
    "refinement_residuals",
]
