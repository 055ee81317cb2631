"""Model-based bit allocation: one quantizer step per subband and coordinate.

For every subband, every candidate representation (its frames; LF frames with temporal
prediction; a temporal KLT basis) and every coordinate, operational rate and distortion curves
are measured on a geometric grid of steps: the rate is the order-0 entropy of the rounded
spatial-prediction residuals (the prediction is linear, so residuals of the quantized indices
are close to the rounded float residuals), the distortion the quantization error energy of the
coefficients times the subband's synthesis gain (the lifting synthesis is not orthogonal).
A Lagrange multiplier trades them: each (subband, coordinate) takes the step minimising
D + lambda R, each subband the representation of least total cost. The coder then searches
lambda (and a final common step scale) against the real coded size or the exact error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from codec.basis import symmetric_eigh
from codec.format import BandMode
from codec.jit import kernel
from codec.prediction import float_residuals
from codec.stencils import Stencils

GRID_RATIO = 2.0 ** (1.0 / 3.0)
"""Ratio between neighbouring candidate steps."""

SAMPLES = 8_000
"""Coefficients sampled per (subband, representation, coordinate) for the curves."""


@dataclass(frozen=True)
class Representation:
    """A way to code one subband: the values quantized and what the decoder needs."""

    mode: BandMode
    temporal: int  # LF temporal prediction order: 0 none, 1 previous frame, 2 linear extrapolation
    fields: np.ndarray  # (K, V, 3) float64 values that get quantized
    basis: np.ndarray | None  # (n, K) float32 for BASIS, else None
    peaks: np.ndarray | None = None  # (K, 3) largest |value| of each field (BASIS)


@dataclass(frozen=True)
class BandPlan:
    """The allocation's choice for one subband."""

    representation: Representation
    steps: np.ndarray  # (3,) float64, one per coordinate


def representations(band: np.ndarray, *, is_lf: bool) -> list[Representation]:
    """Candidate representations of a `(n, V, 3)` subband."""
    out = [Representation(BandMode.FRAMES, 0, band, None)]
    n = band.shape[0]
    if is_lf and n >= 2:
        out.append(Representation(BandMode.FRAMES, 1, band, None))
    if is_lf and n >= 3:
        out.append(Representation(BandMode.FRAMES, 2, band, None))
    if n >= 3:
        m = band.reshape(n, -1)
        evals, evecs = symmetric_eigh(m @ m.T)  # temporal KLT via the small Gram matrix
        basis = evecs[:, np.argsort(evals)[::-1]].astype(np.float32)
        fields = (basis.astype(np.float64).T @ m).reshape(band.shape)
        peaks = np.abs(fields).max(axis=1)
        out.append(Representation(BandMode.BASIS, 0, fields, basis, peaks))
    return out


def temporal_residuals(x: np.ndarray, order: int) -> np.ndarray:
    """Temporal prediction residuals along axis 0 (order 0, 1, or 2 = linear extrapolation).

    Frame 0 is kept, frame 1 predicted by frame 0 (order >= 1), frame t >= 2 by
    `x[t-1]` (order 1) or `2 x[t-1] - x[t-2]` (order 2). Exact on integers.
    """
    r = x.copy()
    if order >= 1 and len(x) >= 2:
        r[1:] = x[1:] - x[:-1]
    if order >= 2 and len(x) >= 3:
        r[2:] = x[2:] - 2 * x[1:-1] + x[:-2]
    return r


def temporal_unresiduals(r: np.ndarray, order: int) -> np.ndarray:
    """Inverse of `temporal_residuals`."""
    if order == 0 or len(r) < 2:
        return r
    d = r.copy()
    if order >= 2 and len(r) >= 3:
        d[1:] = np.cumsum(r[1:], axis=0)
    return np.cumsum(d, axis=0)


def basis_fields_kept(rep: Representation, steps: np.ndarray) -> int:
    """K: fields up to the last one with a nonzero quantized value."""
    peak = rep.peaks if rep.peaks is not None else np.abs(rep.fields).max(axis=1)  # (n, 3)
    nonzero = np.any(peak >= 0.5 * steps[None, :], axis=1)
    idx = np.flatnonzero(nonzero)
    return int(idx[-1]) + 1 if len(idx) else 0


HISTOGRAM_CLIP = 2048
"""Rounded values beyond +-HISTOGRAM_CLIP are charged an Elias-gamma-like length instead."""


@kernel
def _grid_kernel(values: np.ndarray, grid: np.ndarray, live: np.ndarray, out: np.ndarray) -> None:
    """out[g] = order-0 entropy (bits) of rint(values / grid[g]) for the live steps."""
    clip = HISTOGRAM_CLIP
    hist = np.zeros(2 * clip + 1, dtype=np.int64)
    n = len(values)
    for g in range(len(grid)):
        if not live[g]:
            continue
        step = grid[g]
        hist[:] = 0
        extra = 0.0
        for i in range(n):
            r = np.rint(values[i] / step)
            if abs(r) > clip:
                extra += 2.0 * np.log2(abs(r)) + 1.0
                r = clip if r > 0 else -clip
            hist[np.int64(r) + clip] += 1
        bits = 0.0
        for c in hist:
            if c > 0:
                bits -= c * np.log2(c / n)
        out[g] = bits + extra


@kernel
def _error_kernel(values: np.ndarray, grid: np.ndarray, out: np.ndarray) -> None:
    for g in range(len(grid)):
        step = grid[g]
        total = 0.0
        for i in range(len(values)):
            d = values[i] - step * np.rint(values[i] / step)
            total += d * d
        out[g] = total


def _entropy_bits_grid(values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Order-0 entropy (bits, summed) of round(values / step) for every step of `grid`.

    Steps above twice the largest |value| give 0 bits; steps below it / 2^16 are charged a
    fixed-length code without being histogrammed.
    """
    peak = float(np.abs(values).max()) if values.size else 0.0
    out = np.zeros(len(grid))
    live = (grid <= 2.0 * peak) & (grid >= peak / 65536.0)
    tiny = grid < peak / 65536.0
    out[tiny] = values.size * (np.log2(peak / grid[tiny]) + 2.0)
    if live.any():
        _grid_kernel(np.ascontiguousarray(values, dtype=np.float64), grid, live, out)
    return out


def _error_energy_grid(values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Sum of squared rounding errors of `values` at every step of `grid`."""
    out = np.zeros(len(grid))
    _error_kernel(np.ascontiguousarray(values, dtype=np.float64), grid, out)
    return out


class RateDistortionModel:
    """Operational R(step), D(step) curves of every subband, representation and coordinate."""

    def __init__(
        self,
        bands: list[np.ndarray],
        gains: list[float],
        st: Stencils,
        *,
        allow_basis: bool = True,
        rng_seed: int = 0,
    ):
        self.bands = bands
        self.gains = gains
        scale = max(float(np.abs(b).max()) for b in bands if b.size)
        scale = scale if scale > 0 else 1.0
        lo = scale * 1e-6
        n_grid = int(np.ceil(np.log(4.0 * scale / lo) / np.log(GRID_RATIO))) + 1
        self.grid = lo * GRID_RATIO ** np.arange(n_grid)
        rng = np.random.default_rng(rng_seed)
        self.reprs: list[list[Representation]] = []
        self.rate: list[np.ndarray] = []  # per band: (n_repr, 3, G) bits
        self.dist: list[np.ndarray] = []  # per band: (n_repr, 3, G) weighted squared error
        for b, (band, gain) in enumerate(zip(bands, gains, strict=True)):
            reps = representations(band, is_lf=(b == 0))
            if not allow_basis:
                reps = [r for r in reps if r.mode != BandMode.BASIS]
            rates = np.zeros((len(reps), 3, n_grid))
            dists = np.zeros((len(reps), 3, n_grid))
            for ri, rep in enumerate(reps):
                vals = temporal_residuals(rep.fields, rep.temporal)
                k, v, _ = vals.shape
                rows = vals.transpose(1, 0, 2).reshape(v, 3 * k)[st.order]
                resid = float_residuals(rows, st)  # (V, 3K)
                del vals, rows  # (the largest subband: three such arrays at once otherwise)
                for c in range(3):
                    e = resid[:, c::3].ravel()
                    x = rep.fields[:, :, c].ravel()
                    n_total = e.size
                    if n_total > SAMPLES:
                        pick = rng.choice(n_total, SAMPLES, replace=False)
                        e_s, x_s = e[pick], x[pick]
                    else:
                        e_s, x_s = e, x
                    factor = n_total / max(len(e_s), 1)
                    rates[ri, c] = _entropy_bits_grid(e_s, self.grid) * factor
                    dists[ri, c] = _error_energy_grid(x_s, self.grid) * factor * gain
                if rep.mode == BandMode.BASIS and rep.basis is not None:
                    assert rep.peaks is not None
                    peak = rep.peaks.max(axis=1)
                    last = np.zeros(n_grid)
                    for f in range(len(peak)):  # K(step) = last field with a nonzero index, + 1
                        last = np.where(peak[f] >= 0.5 * self.grid, f + 1, last)
                    rates[ri, 0] += 32.0 * last * rep.basis.shape[0]
            self.reprs.append(reps)
            self.rate.append(rates)
            self.dist.append(dists)

    def solve(self, lam: float) -> tuple[list[BandPlan], float, float]:
        """Plans minimising D + lam R; returns (plans, model bits, model squared error)."""
        plans: list[BandPlan] = []
        bits = 0.0
        dist = 0.0
        for reps, rates, dists in zip(self.reprs, self.rate, self.dist, strict=True):
            cost = dists + lam * rates  # (R, 3, G)
            g_best = np.argmin(cost, axis=2)  # (R, 3)
            c_best = np.take_along_axis(cost, g_best[..., None], axis=2)[..., 0].sum(axis=1)
            ri = int(np.argmin(c_best))
            g = g_best[ri]
            plans.append(BandPlan(reps[ri], self.grid[g].astype(np.float64)))
            bits += float(rates[ri, np.arange(3), g].sum())
            dist += float(dists[ri, np.arange(3), g].sum())
        return plans, bits, dist

    def lambda_for_bits(self, target_bits: float) -> float:
        """The lambda whose model rate is closest to `target_bits` (bisection in log space)."""
        lo, hi = 1e-30, 1e30
        for _ in range(200):
            mid = float(np.sqrt(lo * hi))
            _, bits, _ = self.solve(mid)
            if bits > target_bits:
                lo = mid
            else:
                hi = mid
            if hi / lo < 1.0001:
                break
        return float(np.sqrt(lo * hi))

    def lambda_for_distortion(self, target_sse: float) -> float:
        """The largest lambda whose model squared error stays below `target_sse`."""
        lo, hi = 1e-30, 1e30
        for _ in range(200):
            mid = float(np.sqrt(lo * hi))
            _, _, dist = self.solve(mid)
            if dist > target_sse:
                hi = mid
            else:
                lo = mid
            if hi / lo < 1.0001:
                break
        return lo
