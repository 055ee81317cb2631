"""Encode an animation to a `.mwv` stream (and, re-exported, decode one).

Pipeline: temporal lifting (codec/lifting.py) -> per-subband representation and quantizer steps
(codec/allocation.py) -> quantization -> spatial prediction of the indices
(codec/prediction.py) -> context-adaptive range coding (codec/entropy.py) -> chunks
(codec/container.py). Connectivity is coded once (codec/connectivity.py).

Modules: codec/assembly.py (prepared input, stream assembly), codec/band.py (band payloads),
codec/rate.py (the plain stream's rate searches), codec/basis_policy.py (the trajectory basis
stream), codec/decoder.py (decode). This module holds the policy choosing between them.
"""

from __future__ import annotations

import numpy as np

from codec.allocation import RateDistortionModel
from codec.animation import Animation
from codec.assembly import Prepared, Progress, assemble, plans_error, prepare, stream_kg
from codec.band import BAND_HEADER, BAND_PREDICTOR_MASK, band_rows
from codec.basis_policy import BASIS_K_FACTORS, fit_of, pure_basis, pure_basis_bytes
from codec.blas import single_threaded_blas
from codec.decoder import decode, mesh_of
from codec.errors import InputError
from codec.rate import encode_bpvf, encode_kg, fit_kg, loosen_to_max_error, max_error_plans

__all__ = [
    "BAND_HEADER",
    "BAND_PREDICTOR_MASK",
    "DEFAULT_EFFORT",
    "DEFAULT_KG",
    "EFFORTS",
    "Progress",
    "decode",
    "encode",
]

# the names earlier versions of this module defined, for the benchmarks and other callers
_Prepared = Prepared
_prepare = prepare
_assemble = assemble
_band_rows = band_rows
_fit_kg = fit_kg
_plans_error = plans_error
_mesh_of = mesh_of

DEFAULT_KG = 0.1
"""KG error (percent) aimed at when no target is given."""

EFFORTS = ("fast", "medium", "slow")
"""Encoder search levels (see `encode`)."""

DEFAULT_EFFORT = "fast"
"""The `effort` used when none is given."""

PLAIN_MODEL_RATIO = {"medium": 1.0, "slow": 1.25}
"""The plain wavelet stream is coded when its model size is at most this times the basis
stream's size."""


FAST_SMALL_INPUT = 1 << 17
"""Effort "fast" searches like "medium" on inputs of at most this many vertex-frames (where
the search costs little time and the plain stream wins more often: small meshes)."""


def encode(
    anim: Animation,
    *,
    bpvf: float | None = None,
    kg: float | None = None,
    max_error: float | None = None,
    scheme: str = "4,2",
    levels: int = 4,
    spatial: bool = True,
    effort: str = DEFAULT_EFFORT,
    progress: Progress | None = None,
) -> bytes:
    """Compress `anim` (positions `(T, V, 3)`) to a `.mwv` stream.

    bpvf: target size in bits per vertex per frame, everything counted (within 2 % when
    reachable). kg: the fewest bits whose KG error (percent) is <= kg. max_error: an absolute
    bound on every coordinate's reconstruction error (in position units). At most one; none
    means kg = DEFAULT_KG. spatial=False is the seed paper's i.i.d. subband coding.
    effort (`EFFORTS`, for kg): how much of the encoder's search to run. "fast" codes the
    trajectory basis at one component count (the plain wavelet stream only when there is no
    basis, or for small inputs, `FAST_SMALL_INPUT`); "medium" also codes the plain stream
    when the rate model says it may be smaller; "slow" tries three component counts and the
    plain stream more often. Measured on the six real sequences at KG 0.1 / 0.3 %: "medium"
    is 0-0.6 % smaller than "fast" (one sequence of six) for 1.7-2.8x the time, "slow" within
    0.1 % of "medium" for 1.4-2.3x more.

    The bytes depend only on the input and the arguments: BLAS runs on one thread meanwhile
    (codec/blas.py), whatever the process's thread settings.
    """
    with single_threaded_blas():
        return _encode(anim, bpvf, kg, max_error, scheme, levels, spatial, effort, progress)


def _encode(
    anim: Animation,
    bpvf: float | None,
    kg: float | None,
    max_error: float | None,
    scheme: str,
    levels: int,
    spatial: bool,
    effort: str,
    progress: Progress | None,
) -> bytes:
    if effort not in EFFORTS:
        raise ValueError(f"effort must be one of {', '.join(EFFORTS)}, got {effort!r}")
    given = [x is not None for x in (bpvf, kg, max_error)]
    if sum(given) > 1:
        raise ValueError("give at most one of bpvf, kg, max_error")
    for name, val in (("bpvf", bpvf), ("kg", kg), ("max_error", max_error)):
        if val is not None and not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive number, got {val}")
    if not any(given):
        kg = DEFAULT_KG
    prep = prepare(anim, scheme, levels, spatial)
    if progress is not None:
        progress(0.1)
    if max_error is not None:
        plans = loosen_to_max_error(prep, max_error_plans(prep, max_error), max_error)
        return assemble(prep, plans, progress)

    t, v = prep.header.frames, prep.header.vertices
    if kg is not None:
        norm = prep.extent
        target_sse = (kg / 100.0 * norm) ** 2
        if target_sse <= 0:
            raise InputError("the animation has no extent (all vertices coincide)")
        factors = BASIS_K_FACTORS if effort == "slow" else BASIS_K_FACTORS[1:2]
        pure = pure_basis(prep, fit_of(prep), kg, factors) if spatial else None
        if progress is not None:
            progress(0.5)
        if pure is not None and effort == "fast" and t * v > FAST_SMALL_INPUT:
            best = pure
        else:
            model = RateDistortionModel(prep.bands, prep.gains, prep.stencils, allow_basis=spatial)
            if progress is not None:
                progress(0.7)
            best = pure if pure is not None else encode_kg(prep, model, target_sse, kg)
            if pure is not None:
                # the model undercounts the plain stream's bits (by 5-45 % at KG 0.05-0.1 %,
                # more at coarse rates): code it only when its model size is near the basis'
                _, model_bits, _ = model.solve(model.lambda_for_distortion(target_sse))
                ratio = PLAIN_MODEL_RATIO["medium" if effort == "fast" else effort]
                if model_bits / 8.0 <= ratio * len(pure):
                    plain = encode_kg(prep, model, target_sse, kg)
                    best = pure if len(pure) < len(plain) else plain
        if progress is not None:
            progress(1.0)
        return best

    model = RateDistortionModel(prep.bands, prep.gains, prep.stencils, allow_basis=spatial)
    if progress is not None:
        progress(0.3)

    assert bpvf is not None
    target_bytes = bpvf * t * v / 8.0
    best = encode_bpvf(prep, model, target_bytes)
    if spatial:
        best_kg = stream_kg(prep, best)
        pure = pure_basis_bytes(prep, fit_of(prep), target_bytes, best_kg)
        if pure is not None and abs(len(pure) - target_bytes) <= 0.02 * target_bytes:
            if stream_kg(prep, pure) < best_kg:
                best = pure
    if progress is not None:
        progress(1.0)
    return best
