"""Rate searches for the plain wavelet stream: steps for a KG target or a maximum error,
from the allocation model's plans (codec/allocation.py) and exact measures. (A size target is
searched through the KG target, codec/coder.py.)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from codec.allocation import (
    BandPlan,
    RateDistortionModel,
    Representation,
)
from codec.assembly import Prepared, assemble, decoded_positions, plans_error, scaled
from codec.band import quantized_fields, reconstruct
from codec.format import BandMode
from codec.lifting import (
    Decomposition,
    unlift,
)


def largest_passing(ok: Callable[[float], bool], lo: float, hi: float, steps: int) -> float:
    """Bisection for the largest x in [lo, hi] with ok(x), given ok(lo) and not ok(hi)."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def weighted_sse(prep: Prepared, plans: list[BandPlan]) -> float:
    """Quantization error energy weighted by synthesis gains (the model of the output SSE)."""
    total = 0.0
    for plan, band, gain in zip(plans, prep.bands, prep.gains, strict=True):
        q, basis = quantized_fields(plan)
        err = reconstruct(q, plan.steps, basis, band.shape[0]) - band
        total += gain * float(np.einsum("ijk,ijk->", err, err))
    return total


def fit_kg(prep: Prepared, plans: list[BandPlan], kg: float) -> list[BandPlan]:
    """Scale all steps so the exact KG error is just below `kg`.

    A secant search on log(error) against log(step factor) using the gain-weighted model of
    the error, then the exact error, shrinking when the model was optimistic.
    """
    return fit_kg_measured(prep, plans, kg)[0]


def fit_kg_measured(
    prep: Prepared, plans: list[BandPlan], kg: float
) -> tuple[list[BandPlan], float]:
    """`fit_kg`'s plans and their exact KG error (percent; 0.0 when the steps are finer than
    the index range allows, which assembling them will report)."""
    norm = prep.extent
    target = np.log((kg / 100.0 * norm) ** 2)

    def log_sse(x: float) -> float:
        try:
            return float(np.log(max(weighted_sse(prep, scaled(plans, 2.0**x)), 1e-300)))
        except ValueError:  # steps too fine for the index range
            return -np.inf

    def exact(factor: float) -> float:
        try:
            return plans_error(prep, scaled(plans, factor))
        except ValueError:
            return 0.0  # finer than the index range allows: the final encode will say so

    x0, y0 = 0.0, log_sse(0.0)
    if not np.isfinite(y0):
        raise ValueError("quantization steps too fine for the coefficient range")
    x1 = float(np.clip(0.5 * (target - y0) / np.log(2.0), -8.0, 8.0))  # error ~ step^2
    for _ in range(8):
        y1 = log_sse(x1)
        if not np.isfinite(y1):
            x1 = 0.5 * (x0 + x1)
            continue
        if abs(y1 - target) < 0.002:
            break
        slope = (y1 - y0) / (x1 - x0) if x1 != x0 else 2.0 * np.log(2.0)
        if not slope > 0.1:
            slope = 2.0 * np.log(2.0)
        step = float(np.clip((target - y1) / slope, -8.0, 8.0))
        x0, y0, x1 = x1, y1, x1 + step
    factor = 2.0**x1
    for _ in range(4):
        err = exact(factor)
        if err <= kg:
            return scaled(plans, factor), err
        factor *= 0.999 * kg / err

    # the model was far off (e.g. subbands that barely code): bisect on the exact error
    errors: dict[float, float] = {}

    def ok(x: float) -> bool:
        errors[x] = exact(2.0**x)
        return errors[x] <= kg

    hi = float(np.log2(factor))
    if not ok(hi - 30.0):
        raise ValueError(f"KG target {kg} % is not reachable")
    x = largest_passing(ok, hi - 30.0, hi, 12)
    return scaled(plans, 2.0**x), errors[x]


def encode_kg(
    prep: Prepared, model: RateDistortionModel | None, target_sse: float, kg: float
) -> bytes:
    """The stream of `prep` whose KG error is just below `kg`."""
    return encode_kg_measured(prep, model, target_sse, kg)[0]


def encode_kg_measured(
    prep: Prepared, model: RateDistortionModel | None, target_sse: float, kg: float
) -> tuple[bytes, float]:
    """`encode_kg`'s stream and its exact KG error (percent): what decoding it gives,
    measured on the plans (no decode)."""
    if model is None:
        model = RateDistortionModel(prep.bands, prep.gains, prep.stencils)
    plans, _, _ = model.solve(model.lambda_for_distortion(target_sse))
    fitted, err = fit_kg_measured(prep, plans, kg)
    return assemble(prep, fitted, None), err


def max_error_plans(prep: Prepared, bound: float) -> list[BandPlan]:
    """Steps whose worst-case synthesis error stays within `bound` per coordinate."""
    l1 = synthesis_l1(prep)
    counts = np.array([b.shape[0] for b in prep.bands], dtype=np.float64)
    # output error <= sum_b l1_b * step_b / 2; rate ~ -sum_b n_b log(step_b): step_b ~ n_b / l1_b
    shape = counts / l1
    margin = 1.0 - 1e-6
    eps32 = float(np.finfo(np.float32).eps)
    float_slack: float = 4.0 * eps32 * float(np.abs(prep.positions).max())
    budget: float = max(float(bound) - float_slack, 0.0) * margin
    if budget <= 0:
        raise ValueError(f"max error {bound} is below float32 precision of the positions")
    factor = 2.0 * budget / float((l1 * shape).sum())
    return [
        BandPlan(Representation(BandMode.FRAMES, 0, band, None), np.full(3, s * factor))
        for band, s in zip(prep.bands, shape, strict=True)
    ]


def plans_max_error(prep: Prepared, plans: list[BandPlan]) -> float:
    """Largest per-coordinate error of the float32 positions decode() would return."""
    out = decoded_positions(prep, plans).astype(np.float64)
    return float(np.abs(out - prep.positions).max())


def loosen_to_max_error(prep: Prepared, plans: list[BandPlan], bound: float) -> list[BandPlan]:
    """Scale up the worst-case-safe steps while the measured error of the actual output stays
    within `bound` (the decoder computes the same numbers), keeping a float32 margin."""
    eps = 2.0 * float(np.finfo(np.float32).eps) * float(np.abs(prep.positions).max())
    limit = bound - eps
    if plans_max_error(prep, plans) > limit:
        return plans

    def ok(x: float) -> bool:  # x: log2 of the step factor
        return plans_max_error(prep, scaled(plans, 2.0**x)) <= limit

    if ok(6.0):
        return scaled(plans, 2.0**6.0)
    return scaled(plans, 2.0 ** largest_passing(ok, 0.0, 6.0, 10))


def synthesis_l1(prep: Prepared) -> np.ndarray:
    """Per subband, the largest l1 norm of a coefficient's synthesis response (impulses)."""
    dec = prep.dec
    shapes = [b.shape[0] for b in prep.bands]
    out = np.zeros(len(shapes))
    for b, n in enumerate(shapes):
        idx = np.unique(np.concatenate([np.arange(min(n, 40)), np.arange(max(0, n - 40), n)]))
        idx = np.unique(np.concatenate([idx, np.linspace(0, n - 1, min(n, 16)).astype(int)]))
        subbands = [np.zeros((m, len(idx))) for m in shapes]
        subbands[b][idx, np.arange(len(idx))] = 1.0
        imp = Decomposition(subbands[0], subbands[1:], dec.frames, dec.scheme, dec.levels)
        out[b] = float(np.abs(unlift(imp)).sum(axis=0).max())
    return out
