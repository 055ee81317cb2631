"""Trajectory-basis stream policy: when to fit a basis, which component counts to try and
the field step that meets a KG target (the basis alone, docs/format.md 6.6).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from codec.assembly import Prepared, assemble, basis_error, basis_only, empty_plans
from codec.basis import (
    MAX_COMPONENTS,
    RATE_TOOLS,
    ArrayMemo,
    BasisFit,
    QuantizedBasis,
    basis_bits,
    coefs_bits,
    estimated_sse,
    fit_basis,
    quantize_basis,
    rd_fit,
    truncate_fit,
)
from codec.lifting import Decomposition

BASIS_K_FACTORS = (1.1, 1.25, 1.4)
"""Component counts tried (effort "slow"; the others try the middle one first), relative to
the fewest whose truncation alone stays within 90 % of the error target (more components than
needed cost field and coefficient bits)."""


_FITS: ArrayMemo[BasisFit | None] = ArrayMemo()
"""fit_of's last fit (its `positions` left out: the float64 copy of the input is the caller's)."""


def fit_of(prep: Prepared, keep: bool = False) -> BasisFit | None:
    """The trajectory basis fit of `prep` (None: no basis). keep: remember it for the same
    input array fitted again (a bpvf search, whose segment may be searched again: the fit's
    fields stay in memory while the array lives), and reuse the one remembered."""
    if not keep:
        return _fit_of(prep)
    source = prep.anim.positions
    h = prep.header
    key = (h.frames, h.vertices, h.scheme_id, h.levels)
    if isinstance(source, np.ndarray):
        found = _FITS.get(source, key)
        if found is not None:
            return replace(found, positions=prep.positions)
    fit = _fit_of(prep)
    if isinstance(source, np.ndarray) and fit is not None:
        _FITS.put(source, key, replace(fit, positions=np.zeros((0, 0, 3))))
    return fit


def _fit_of(prep: Prepared) -> BasisFit | None:
    t, v = prep.header.frames, prep.header.vertices
    if t < 4 or 3 * t > 4096 and v > 4096:
        return None
    h = prep.header
    like = Decomposition(np.zeros(0), [], t, h.scheme_id, h.levels)  # no arrays used
    fit = fit_basis(prep.positions, like, min(3 * t, v, MAX_COMPONENTS))
    extent = prep.extent
    if not len(fit.scales) or float(fit.scales[0]) <= 1e-9 * max(extent, 1e-300):
        return None  # no motion worth a basis
    return fit


def component_counts(
    prep: Prepared, fit: BasisFit, kg: float, factors: tuple[float, ...] = BASIS_K_FACTORS
) -> list[int]:
    """Candidate component counts for a KG target (all of them first)."""
    norm = prep.extent
    energy = fit.scales.astype(np.float64) ** 2
    tail = np.concatenate([np.cumsum(energy[::-1])[::-1], [0.0]])  # tail[k] = sum_{j>=k}
    allowed = (0.9 * kg / 100.0 * norm) ** 2
    kmin = int(np.argmax(tail <= allowed))
    counts = [min(len(fit.scales), int(round(kmin * f))) for f in factors]
    if len(factors) > 1 and len(fit.scales) <= 1.6 * kmin:  # rarely pays beyond that
        counts.append(len(fit.scales))
    return sorted(set(counts), reverse=True)


def basis_step(prep: Prepared, fit: BasisFit, goal: float) -> float | None:
    """The largest field step whose basis alone has KG <= goal: bisection in log2 on the
    error model, then the exact error, shrinking while the model was optimistic."""
    found = basis_step_measured(prep, fit, goal)
    return None if found is None else found[0]


def basis_step_measured(
    prep: Prepared, fit: BasisFit, goal: float
) -> tuple[float, float] | None:
    """`basis_step`'s step and the exact KG error (percent) of the basis alone at it."""
    lo = model_step(prep, fit, goal)
    if lo is None:
        return None
    return _exact_step(prep, fit, goal, lo)


def model_step(prep: Prepared, fit: BasisFit, goal: float) -> float | None:
    """log2 of the largest field step whose error model (`estimated_sse`) meets `goal`."""
    norm = prep.extent
    target = (goal / 100.0 * norm) ** 2
    # the largest component's scale (without components: the mean shape's, ~ the extent)
    top = np.log2(float(fit.scales[0]) if len(fit.scales) else max(norm, 1e-300))
    lo, hi = top - 20.0, top + 2.0

    def model(log_step: float) -> float:
        try:
            return estimated_sse(fit, prep.gains, 2.0**log_step)
        except ValueError:  # a step too fine for the index range
            return float("inf")

    if model(lo) > target:
        return None
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if model(mid) <= target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 0.01:
            break
    return lo


def _exact_step(
    prep: Prepared, fit: BasisFit, goal: float, lo: float
) -> tuple[float, float] | None:
    def exact(log_step: float) -> float:
        try:
            qb = quantize_basis(fit, prep.gains, 2.0**log_step, stencils=prep.stencils)
            return basis_error(prep, qb)
        except ValueError:
            return float("inf")

    # the model neglects the closed-loop gain: search on the exact error (KG ~ step)
    good: float | None = None
    bad: float | None = None
    good_err = float("inf")
    x = lo
    for _ in range(6):
        err = exact(x)
        if err <= goal:
            if good is None or x > good:
                good, good_err = x, err
            if err > 0.99 * goal:
                break
        else:
            bad = x if bad is None else min(bad, x)
        if good is not None and bad is not None:
            x = 0.5 * (good + bad)
        elif np.isfinite(err) and err > 0:
            x = x + float(np.log2(0.995 * goal / err))
        else:
            break
    return None if good is None else (float(2.0**good), good_err)


def pure_basis(
    prep: Prepared, fit: BasisFit | None, kg: float, factors: tuple[float, ...] = BASIS_K_FACTORS
) -> bytes | None:
    """The trajectory basis alone, at the component count (of `factors`, else of all the
    BASIS_K_FACTORS if none of those meets `kg`) and coarsest field step meeting `kg` that
    codes smallest (None: no basis)."""
    found = pure_basis_measured(prep, fit, kg, factors)
    return None if found is None else found[0]


_Found = dict[tuple[float, tuple[float, ...]], tuple[bytes, float] | None]
_PURE: ArrayMemo[tuple[np.ndarray, _Found]] = ArrayMemo()
"""pure_basis_measured's results on the last input array and fit, per (kg, factors): the bpvf
searches of a layered segment (codec/segments.py) try the same KG targets again. (The fit's
fields are kept with them, so that the id in the key names them.)"""


def pure_basis_measured(
    prep: Prepared,
    fit: BasisFit | None,
    kg: float,
    factors: tuple[float, ...] = BASIS_K_FACTORS,
    keep: bool = False,
    found: _Found | None = None,
) -> tuple[bytes, float] | None:
    """`pure_basis`'s stream and its exact KG error (percent), measured while searching the
    step (no decode). keep: remember the results for the same input array (unchanged, the
    same faces and settings) searched again with the same fit (fit_of's, kept, reuses its
    fields), and reuse those remembered. found: `pure_basis_found(prep, fit)`, looked up
    once by a caller trying several targets on one input (each look-up checks a digest of
    the whole input)."""
    if fit is None:
        return None
    if found is None:
        if not keep or not isinstance(prep.anim.positions, np.ndarray):
            return _pure_basis_measured(prep, fit, kg, factors)
        found = pure_basis_found(prep, fit)
    if (kg, factors) not in found:
        found[(kg, factors)] = _pure_basis_measured(prep, fit, kg, factors)
    return found[(kg, factors)]


def pure_basis_found(prep: Prepared, fit: BasisFit) -> _Found:
    """The results remembered for `prep`'s input array and `fit` (pure_basis_measured with
    keep=True), per (kg, factors): a new empty record when there are none; only an input
    array (not a view of something else) is remembered."""
    source = prep.anim.positions
    if not isinstance(source, np.ndarray):
        return {}
    key = (prep.header, prep.connectivity, prep.extent, id(fit.fields))
    kept = _PURE.get(source, key)
    if kept is None:
        kept = (fit.fields, {})
        _PURE.put(source, key, kept)
    return kept[1]


def _pure_basis_measured(
    prep: Prepared, fit: BasisFit, kg: float, factors: tuple[float, ...]
) -> tuple[bytes, float] | None:
    counts = component_counts(prep, fit, kg, factors)
    counts += [k for k in component_counts(prep, fit, kg) if k not in counts]
    found: list[QuantizedBasis] = []
    errors: list[float] = []
    for i, k in enumerate(counts):
        if found and i >= len(factors):
            break
        part = truncate_fit(fit, k)
        guess = model_step(prep, part, kg) if RATE_TOOLS.rd_steps else None
        if guess is not None:
            part = rd_fit(part, 2.0**guess, prep.stencils)
        measured = basis_step_measured(prep, part, kg)
        if measured is not None:
            found.append(quantize_basis(part, prep.gains, measured[0], stencils=prep.stencils))
            errors.append(measured[1])
    if not found:
        return None
    # the candidates differ only in their basis sections: compare those sizes (ideal code
    # lengths, within a few bytes of the coder's) and entropy-code the winner alone
    pick = 0
    if len(found) > 1:
        sizes = [
            basis_bits(qb, prep.stencils)
            + sum(coefs_bits(qb, b) for b in range(1, len(prep.gains)))
            for qb in found
        ]
        pick = int(np.argmin(sizes))
    pure = basis_only(prep, found[pick])
    return assemble(pure, empty_plans(pure), None), errors[pick]
