"""Encode an animation to a `.mwv` stream and decode any chunk-aligned prefix of one.

Pipeline: temporal lifting (codec/lifting.py) -> per-subband representation and quantizer steps
(codec/allocation.py) -> quantization -> spatial prediction of the indices
(codec/prediction.py) -> context-adaptive range coding (codec/entropy.py) -> chunks
(codec/container.py). Connectivity is coded once (codec/connectivity.py).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from codec.allocation import (
    BandPlan,
    RateDistortionModel,
    Representation,
    basis_fields_kept,
    temporal_residuals,
    temporal_unresiduals,
)
from codec.animation import Animation, Faces
from codec.basis import (
    MAX_COMPONENTS,
    BasisFit,
    QuantizedBasis,
    basis_bits,
    coefs_bits,
    estimated_sse,
    fit_basis,
    quantize_basis,
    read_basis,
    read_coefs,
    truncate_fit,
    with_band,
    write_basis,
    write_coefs,
)
from codec.connectivity import decode_connectivity, encode_connectivity
from codec.container import (
    StreamHeader,
    read_stream_info,
    subband_frame_counts,
    write_chunk,
    write_file_header,
    write_header,
)
from codec.entropy import decode_chunks, encode_chunks
from codec.errors import FormatError, InputError
from codec.format import BandMode, ChunkType, Predictor, SpatialMode
from codec.lifting import (
    Decomposition,
    effective_levels,
    lift,
    parse_scheme,
    synthesis_gains,
    unlift,
)
from codec.metrics import kg_error
from codec.prediction import best_residuals, from_residuals
from codec.quantization import dequantize, quantize
from codec.stencils import Stencils, build_stencils

DEFAULT_KG = 0.1

EFFORTS = ("fast", "medium", "slow")
"""Encoder search levels (see `encode`)."""

DEFAULT_EFFORT = "fast"
"""KG error (percent) aimed at when no target is given."""

BAND_HEADER = struct.Struct("<BBHI3d")
"""mode, temporal order, flags, K (fields), steps (x, y, z)."""

BAND_PREDICTOR_MASK = 3
"""Band flags bits 0-1: the `Predictor` of the spatial prediction (docs/format.md 6.4)."""

Progress = Callable[[float], None]


@dataclass
class _Prepared:
    anim: Animation
    positions: np.ndarray  # (T, V, 3) float64
    dec: Decomposition
    bands: list[np.ndarray]
    gains: list[float]
    stencils: Stencils
    header: StreamHeader
    connectivity: bytes
    extent: float  # ||A - E(A)||, the KG error's denominator
    basis: QuantizedBasis | None = None
    basis_bands: list[np.ndarray] | None = None  # the basis approximation of each subband


def _with_basis(prep: _Prepared, qb: QuantizedBasis) -> _Prepared:
    """`prep` coding the residual of the trajectory basis `qb` instead of the subbands."""
    approx = qb.bands()
    plain = (
        prep.bands
        if prep.basis_bands is None
        else [b + a for b, a in zip(prep.bands, prep.basis_bands, strict=True)]
    )
    return replace(
        prep,
        bands=[b - a for b, a in zip(plain, approx, strict=True)],
        header=replace(prep.header, basis=True),
        basis=qb,
        basis_bands=approx,
    )


def _prepare(anim: Animation, scheme: str, levels: int, spatial: bool) -> _Prepared:
    anim.validate(anim.name or "input")
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    sch = parse_scheme(scheme)
    positions = np.asarray(anim.positions, dtype=np.float64)
    t, v, _ = positions.shape
    n_levels = effective_levels(t, levels)
    dec = lift(positions, sch, n_levels)
    lf_gain, detail_gains = synthesis_gains(t, sch, n_levels)
    faces = anim.faces
    st = build_stencils(faces, v, spatial=spatial)
    header = StreamHeader(
        frames=t,
        vertices=v,
        faces=faces.count,
        corners=int(len(faces.indices)),
        fps=float(anim.fps),
        scheme_id=sch,
        levels=n_levels,
        spatial=SpatialMode.PARALLELOGRAM if spatial else SpatialMode.NONE,
    )
    return _Prepared(
        anim=anim,
        positions=positions,
        dec=dec,
        bands=[dec.lf, *dec.details],
        gains=[lf_gain, *detail_gains],
        stencils=st,
        header=header,
        connectivity=encode_connectivity(faces, v),
        extent=float(np.linalg.norm(positions - positions.mean(axis=1, keepdims=True))),
    )


def _quantized_fields(plan: BandPlan) -> tuple[np.ndarray, np.ndarray | None]:
    """(K, V, 3) int64 indices and the (n, K) float32 basis (BASIS mode) of a planned band."""
    rep = plan.representation
    if rep.mode == BandMode.BASIS:
        kept = basis_fields_kept(rep, plan.steps)
        assert rep.basis is not None
        return quantize(rep.fields[:kept], plan.steps), rep.basis[:, :kept]
    return quantize(rep.fields, plan.steps), None


def _reconstruct(q: np.ndarray, steps: np.ndarray, basis: np.ndarray | None, n: int) -> np.ndarray:
    """Subband `(n, V, 3)` float64 from its indices."""
    fields = dequantize(q, steps)
    if basis is None:
        return fields
    v = q.shape[1]
    if basis.shape[1] == 0:
        return np.zeros((n, v, 3))
    return (basis.astype(np.float64) @ fields.reshape(len(q), -1)).reshape(n, v, 3)


def _band_rows(plan: BandPlan, st: Stencils) -> tuple[bytes, np.ndarray]:
    """A subband's payload head (band header + basis) and its residual rows `(V, 3K)`."""
    q, basis = _quantized_fields(plan)
    rep = plan.representation
    k, v, _ = q.shape
    q = temporal_residuals(q, rep.temporal)
    rows = q.transpose(1, 0, 2).reshape(v, 3 * k)[st.order]
    resid, predictor = best_residuals(rows, st)
    flags = int(predictor)
    head = BAND_HEADER.pack(int(rep.mode), int(rep.temporal), flags, k, *plan.steps.tolist())
    side = basis.astype("<f4").tobytes() if basis is not None else b""
    return head + side, resid


@dataclass(frozen=True)
class _BandHead:
    mode: BandMode
    temporal: int
    predictor: int
    fields: int
    steps: np.ndarray
    basis: np.ndarray | None
    residual_payload: bytes
    offset: int  # of the residual stream in the stream


def _parse_band(payload: bytes, st: Stencils, n: int, where: str, offset: int) -> _BandHead:
    """The band header, basis and residual stream of one subband chunk payload."""
    if len(payload) < BAND_HEADER.size:
        raise FormatError("band header truncated", chunk=where, offset=offset)
    mode, temporal, flags, k, *steps = BAND_HEADER.unpack_from(payload, 0)
    try:
        band_mode = BandMode(mode)
    except ValueError:
        raise FormatError(f"unknown band mode {mode}", chunk=where, offset=offset) from None
    if temporal not in (0, 1, 2) or flags & ~BAND_PREDICTOR_MASK or flags > Predictor.MEAN:
        raise FormatError("bad band flags", chunk=where, offset=offset + 1)
    if band_mode == BandMode.FRAMES and k != n or band_mode == BandMode.BASIS and k > n:
        raise FormatError(f"{k} fields for a {n}-frame band", chunk=where, offset=offset + 4)
    steps_arr = np.array(steps, dtype=np.float64)
    if not np.all(np.isfinite(steps_arr) & (steps_arr > 0)):
        raise FormatError("quantizer steps must be finite and positive", chunk=where, offset=offset)
    pos = BAND_HEADER.size
    basis = None
    if band_mode == BandMode.BASIS:
        need = 4 * n * k
        if pos + need > len(payload):
            raise FormatError("basis truncated", chunk=where, offset=offset + pos)
        basis = np.frombuffer(payload, "<f4", n * k, pos).reshape(n, k).astype(np.float32)
        if not np.all(np.isfinite(basis)):
            raise FormatError("non-finite basis value", chunk=where, offset=offset + pos)
        pos += need
    rest = payload[pos:]
    # every coded symbol costs some bits: bound the work by the payload size
    if 3 * k * st.vertices > (1 << 22) + (len(rest) << 16):
        raise FormatError("band too large for its payload", chunk=where, offset=offset + pos)
    return _BandHead(
        band_mode,
        temporal,
        flags & BAND_PREDICTOR_MASK,
        k,
        steps_arr,
        basis,
        rest,
        offset + pos,
    )


def _finish_band(head: _BandHead, rows: np.ndarray, st: Stencils, n: int, where: str) -> np.ndarray:
    """`(n, V, 3)` float64 subband from its decoded index rows (processing order)."""
    v, k = st.vertices, head.fields
    q = np.empty_like(rows)
    q[st.order] = rows
    q = temporal_unresiduals(q.reshape(v, k, 3).transpose(1, 0, 2), head.temporal)
    if q.size and int(np.abs(q).max()) > (1 << 52):
        raise FormatError("coefficient out of range", chunk=where, offset=head.offset)
    return _reconstruct(q, head.steps, head.basis, n)


def _decoded_positions(prep: _Prepared, plans: list[BandPlan]) -> np.ndarray:
    """The float32 positions `(T, V, 3)` decode() returns for `plans` (no entropy coding)."""
    recon = []
    for plan, band in zip(plans, prep.bands, strict=True):
        q, basis = _quantized_fields(plan)
        recon.append(_reconstruct(q, plan.steps, basis, band.shape[0]))
    if prep.basis_bands is not None:
        recon = [r + a for r, a in zip(recon, prep.basis_bands, strict=True)]
    dec = Decomposition(recon[0], recon[1:], prep.dec.frames, prep.dec.scheme, prep.dec.levels)
    return unlift(dec).astype(np.float32)


def _kg(prep: _Prepared, decoded: np.ndarray) -> float:
    """KG error (percent) of `(T, V, 3)` decoded positions against the prepared input."""
    return kg_error(prep.positions, decoded, extent=prep.extent)


def _plans_error(prep: _Prepared, plans: list[BandPlan]) -> float:
    """Exact KG error (percent) of quantizing with `plans`."""
    return _kg(prep, _decoded_positions(prep, plans))


def _largest_passing(ok: Callable[[float], bool], lo: float, hi: float, steps: int) -> float:
    """Bisection for the largest x in [lo, hi] with ok(x), given ok(lo) and not ok(hi)."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _scaled(plans: list[BandPlan], factor: float) -> list[BandPlan]:
    return [BandPlan(p.representation, p.steps * factor) for p in plans]


def _assemble(prep: _Prepared, plans: list[BandPlan], progress: Progress | None) -> bytes:
    heads: list[bytes] = []
    residuals: list[np.ndarray] = []
    for plan in plans:
        head, resid = _band_rows(plan, prep.stencils)
        heads.append(head)
        residuals.append(resid)
    if progress is not None:
        progress(0.7)
    coded = encode_chunks(residuals, prep.stencils)
    parts = [
        write_file_header(),
        write_chunk(ChunkType.HEADER, 0, write_header(prep.header)),
        write_chunk(ChunkType.CONNECTIVITY, 0, prep.connectivity),
    ]
    for b, (head, body) in enumerate(zip(heads, coded, strict=True)):
        kind = ChunkType.LF if b == 0 else ChunkType.DETAIL
        extra = b""
        if prep.basis is not None:
            extra = write_basis(prep.basis, prep.stencils) if b == 0 else write_coefs(prep.basis, b)
        parts.append(write_chunk(kind, b, extra + head + body))
    if progress is not None:
        progress(1.0)
    return b"".join(parts)


def _max_error_plans(prep: _Prepared, bound: float) -> list[BandPlan]:
    """Steps whose worst-case synthesis error stays within `bound` per coordinate."""
    l1 = _synthesis_l1(prep)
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


def _plans_max_error(prep: _Prepared, plans: list[BandPlan]) -> float:
    """Largest per-coordinate error of the float32 positions decode() would return."""
    out = _decoded_positions(prep, plans).astype(np.float64)
    return float(np.abs(out - prep.positions).max())


def _loosen_to_max_error(prep: _Prepared, plans: list[BandPlan], bound: float) -> list[BandPlan]:
    """Scale up the worst-case-safe steps while the measured error of the actual output stays
    within `bound` (the decoder computes the same numbers), keeping a float32 margin."""
    eps = 2.0 * float(np.finfo(np.float32).eps) * float(np.abs(prep.positions).max())
    limit = bound - eps
    if _plans_max_error(prep, plans) > limit:
        return plans

    def ok(x: float) -> bool:  # x: log2 of the step factor
        return _plans_max_error(prep, _scaled(plans, 2.0**x)) <= limit

    if ok(6.0):
        return _scaled(plans, 2.0**6.0)
    return _scaled(plans, 2.0 ** _largest_passing(ok, 0.0, 6.0, 10))


def _synthesis_l1(prep: _Prepared) -> np.ndarray:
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
    """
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
    prep = _prepare(anim, scheme, levels, spatial)
    if progress is not None:
        progress(0.1)
    if max_error is not None:
        plans = _loosen_to_max_error(prep, _max_error_plans(prep, max_error), max_error)
        return _assemble(prep, plans, progress)

    t, v = prep.header.frames, prep.header.vertices
    if kg is not None:
        norm = prep.extent
        target_sse = (kg / 100.0 * norm) ** 2
        if target_sse <= 0:
            raise InputError("the animation has no extent (all vertices coincide)")
        factors = BASIS_K_FACTORS if effort == "slow" else BASIS_K_FACTORS[1:2]
        pure = _pure_basis(prep, _fit_of(prep), kg, factors) if spatial else None
        if progress is not None:
            progress(0.5)
        if pure is not None and effort == "fast" and t * v > FAST_SMALL_INPUT:
            best = pure
        else:
            model = RateDistortionModel(prep.bands, prep.gains, prep.stencils, allow_basis=spatial)
            if progress is not None:
                progress(0.7)
            best = pure if pure is not None else _encode_kg(prep, model, target_sse, kg)
            if pure is not None:
                # the model undercounts the plain stream's bits (by 5-45 % at KG 0.05-0.1 %,
                # more at coarse rates): code it only when its model size is near the basis'
                _, model_bits, _ = model.solve(model.lambda_for_distortion(target_sse))
                ratio = PLAIN_MODEL_RATIO["medium" if effort == "fast" else effort]
                if model_bits / 8.0 <= ratio * len(pure):
                    plain = _encode_kg(prep, model, target_sse, kg)
                    best = pure if len(pure) < len(plain) else plain
        if progress is not None:
            progress(1.0)
        return best

    model = RateDistortionModel(prep.bands, prep.gains, prep.stencils, allow_basis=spatial)
    if progress is not None:
        progress(0.3)

    assert bpvf is not None
    target_bytes = bpvf * t * v / 8.0
    best = _encode_bpvf(prep, model, target_bytes)
    if spatial:
        best_kg = _stream_kg(prep, best)
        pure = _pure_basis_bytes(prep, _fit_of(prep), target_bytes, best_kg)
        if pure is not None and abs(len(pure) - target_bytes) <= 0.02 * target_bytes:
            if _stream_kg(prep, pure) < best_kg:
                best = pure
    if progress is not None:
        progress(1.0)
    return best


def _stream_kg(prep: _Prepared, data: bytes) -> float:
    """KG error (percent) of a coded stream against the prepared input."""
    return _kg(prep, decode(data).positions)


def _encode_bpvf(prep: _Prepared, model: RateDistortionModel | None, target_bytes: float) -> bytes:
    """The stream of `prep` whose size is closest to `target_bytes` (within 1-2 % if it can)."""
    if model is None:
        model = RateDistortionModel(prep.bands, prep.gains, prep.stencils)
    fixed = 8 + 3 * 12 + len(prep.connectivity) + 28 + len(prep.bands) * (12 + BAND_HEADER.size)
    calib = 1.0
    best: bytes | None = None
    for _ in range(4):
        budget_bits = max((target_bytes - fixed) * 8.0 / calib, 1.0)
        plans, model_bits, _ = model.solve(model.lambda_for_bits(budget_bits))
        data = _assemble(prep, plans, None)
        best = data if best is None or _closer(data, best, target_bytes) else best
        if abs(len(data) - target_bytes) <= 0.01 * target_bytes:
            break
        calib = max((len(data) - fixed) * 8.0, 1.0) / max(model_bits, 1.0)
    assert best is not None
    if abs(len(best) - target_bytes) > 0.015 * target_bytes:
        best = _fit_bytes(prep, plans, target_bytes, best)
    return best


def _encode_kg(
    prep: _Prepared, model: RateDistortionModel | None, target_sse: float, kg: float
) -> bytes:
    """The stream of `prep` whose KG error is just below `kg`."""
    if model is None:
        model = RateDistortionModel(prep.bands, prep.gains, prep.stencils)
    plans, _, _ = model.solve(model.lambda_for_distortion(target_sse))
    return _assemble(prep, _fit_kg(prep, plans, kg), None)


def _basis_error(prep: _Prepared, qb: QuantizedBasis) -> float:
    """KG error (percent) of the trajectory basis alone."""
    h = prep.header
    return _kg(prep, _basis_positions(qb, h, h.levels, False).astype(np.float32))


def _empty_plans(prep: _Prepared) -> list[BandPlan]:
    """Plans that code nothing of any subband (a BASIS band with no field)."""
    v = prep.header.vertices
    return [
        BandPlan(
            Representation(
                BandMode.BASIS,
                0,
                np.zeros((0, v, 3)),
                np.zeros((band.shape[0], 0), dtype=np.float32),
                np.zeros((0, 3)),
            ),
            np.ones(3),
        )
        for band in prep.bands
    ]


BASIS_K_FACTORS = (1.1, 1.25, 1.4)
"""Component counts tried (effort "slow"; the others try the middle one first), relative to
the fewest whose truncation alone stays within 90 % of the error target (more components than
needed cost field and coefficient bits)."""

PLAIN_MODEL_RATIO = {"medium": 1.0, "slow": 1.25}
"""The plain wavelet stream is coded when its model size is at most this times the basis
stream's size."""

FAST_SMALL_INPUT = 1 << 17
"""Effort "fast" searches like "medium" on inputs of at most this many vertex-frames (where
the search costs little time and the plain stream wins more often: small meshes)."""


def _component_counts(
    prep: _Prepared, fit: BasisFit, kg: float, factors: tuple[float, ...] = BASIS_K_FACTORS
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


def _pure_basis(
    prep: _Prepared, fit: BasisFit | None, kg: float, factors: tuple[float, ...] = BASIS_K_FACTORS
) -> bytes | None:
    """The trajectory basis alone, at the component count (of `factors`, else of all the
    BASIS_K_FACTORS if none of those meets `kg`) and coarsest field step meeting `kg` that
    codes smallest (None: no basis)."""
    if fit is None:
        return None
    counts = _component_counts(prep, fit, kg, factors)
    counts += [k for k in _component_counts(prep, fit, kg) if k not in counts]
    found: list[QuantizedBasis] = []
    for i, k in enumerate(counts):
        if found and i >= len(factors):
            break
        part = truncate_fit(fit, k)
        step = _basis_step(prep, part, kg)
        if step is not None:
            found.append(quantize_basis(part, prep.gains, step))
    if not found:
        return None
    # the candidates differ only in their basis sections: compare those sizes (ideal code
    # lengths, within a few bytes of the coder's) and entropy-code the winner alone
    best = found[0]
    if len(found) > 1:
        sizes = [
            basis_bits(qb, prep.stencils)
            + sum(coefs_bits(qb, b) for b in range(1, len(prep.bands)))
            for qb in found
        ]
        best = found[int(np.argmin(sizes))]
    pure = _with_basis(prep, best)
    return _assemble(pure, _empty_plans(pure), None)


def _fit_of(prep: _Prepared) -> BasisFit | None:
    t, v = prep.header.frames, prep.header.vertices
    if t < 4 or 3 * t > 4096 and v > 4096:
        return None
    fit = fit_basis(prep.positions, prep.dec, min(3 * t, v, MAX_COMPONENTS))
    extent = prep.extent
    if not len(fit.scales) or float(fit.scales[0]) <= 1e-9 * max(extent, 1e-300):
        return None  # no motion worth a basis
    return fit


def _basis_step(prep: _Prepared, fit: BasisFit, goal: float) -> float | None:
    """The largest field step whose basis alone has KG <= goal: bisection in log2 on the
    error model, then the exact error, shrinking while the model was optimistic."""
    norm = prep.extent
    target = (goal / 100.0 * norm) ** 2
    top = np.log2(float(fit.scales[0]))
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

    def exact(log_step: float) -> float:
        try:
            return _basis_error(prep, quantize_basis(fit, prep.gains, 2.0**log_step))
        except ValueError:
            return float("inf")

    # the model neglects the closed-loop gain: search on the exact error (KG ~ step)
    good: float | None = None
    bad: float | None = None
    x = lo
    for _ in range(6):
        err = exact(x)
        if err <= goal:
            good = x if good is None else max(good, x)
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
    return None if good is None else float(2.0**good)


def _pure_basis_bytes(
    prep: _Prepared, fit: BasisFit | None, target_bytes: float, kg_hint: float
) -> bytes | None:
    """The trajectory basis alone at the size closest to `target_bytes` (secant search on the
    field step, starting where the basis meets `kg_hint`)."""
    if fit is None:
        return None
    step = _basis_step(prep, fit, kg_hint)
    if step is None:
        return None

    def coded(log_step: float) -> bytes:
        pure = _with_basis(prep, quantize_basis(fit, prep.gains, 2.0**log_step))
        return _assemble(pure, _empty_plans(pure), None)

    x0 = float(np.log2(step))
    first = coded(x0)
    return _secant_to_size(coded, x0, first, first, target_bytes, flat_slope=-1.0)


def _secant_to_size(
    coded: Callable[[float], bytes],
    x0: float,
    first: bytes,
    best: bytes,
    target: float,
    flat_slope: float,
) -> bytes:
    """Secant search on x (log2 of a step or step factor; `first` = coded(x0)) for the stream
    closest in size to `target`, starting from `best`; stops within 1 %. A flat or wrong-way
    slope (fixed overhead dominates) is replaced by `flat_slope`, and the moves are bounded."""
    y0 = np.log(len(first))
    x1 = x0 + (0.25 if len(first) > target else -0.25)
    lo, hi = x0 - 40.0, x0 + 40.0
    for _ in range(8):
        data = coded(x1)
        if _closer(data, best, target):
            best = data
        if abs(len(data) - target) <= 0.01 * target:
            break
        y1 = np.log(len(data))
        slope = (y1 - y0) / (x1 - x0) if x1 != x0 else -1.0
        if not slope < -0.05:
            slope = flat_slope
        move = float(np.clip((np.log(target) - y1) / slope, -4.0, 4.0))
        x0, y0, x1 = x1, y1, float(np.clip(x1 + move, lo, hi))
    return best


def _closer(a: bytes, b: bytes, target: float) -> bool:
    return abs(len(a) - target) < abs(len(b) - target)


def _weighted_sse(prep: _Prepared, plans: list[BandPlan]) -> float:
    """Quantization error energy weighted by synthesis gains (the model of the output SSE)."""
    total = 0.0
    for plan, band, gain in zip(plans, prep.bands, prep.gains, strict=True):
        q, basis = _quantized_fields(plan)
        err = _reconstruct(q, plan.steps, basis, band.shape[0]) - band
        total += gain * float(np.einsum("ijk,ijk->", err, err))
    return total


def _fit_kg(prep: _Prepared, plans: list[BandPlan], kg: float) -> list[BandPlan]:
    """Scale all steps so the exact KG error is just below `kg`.

    A secant search on log(error) against log(step factor) using the gain-weighted model of
    the error, then the exact error, shrinking when the model was optimistic.
    """
    norm = prep.extent
    target = np.log((kg / 100.0 * norm) ** 2)

    def log_sse(x: float) -> float:
        try:
            return float(np.log(max(_weighted_sse(prep, _scaled(plans, 2.0**x)), 1e-300)))
        except ValueError:  # steps too fine for the index range
            return -np.inf

    def exact(factor: float) -> float:
        try:
            return _plans_error(prep, _scaled(plans, factor))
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
            return _scaled(plans, factor)
        factor *= 0.999 * kg / err

    # the model was far off (e.g. subbands that barely code): bisect on the exact error
    def ok(x: float) -> bool:
        return exact(2.0**x) <= kg

    hi = float(np.log2(factor))
    if not ok(hi - 30.0):
        raise ValueError(f"KG target {kg} % is not reachable")
    return _scaled(plans, 2.0 ** _largest_passing(ok, hi - 30.0, hi, 12))


def _fit_bytes(prep: _Prepared, plans: list[BandPlan], target: float, best: bytes) -> bytes:
    """Secant search on a common step factor for the real coded size."""

    def coded(x: float) -> bytes:
        return _assemble(prep, _scaled(plans, 2.0**x), None)

    return _secant_to_size(coded, 0.0, coded(0.0), best, target, flat_slope=-0.5)


def _synthesize(
    bands: list[np.ndarray],
    detail_lens: list[int],
    k: int,
    full_rate: bool,
    h: StreamHeader,
    skip_zero: bool = False,
) -> np.ndarray | None:
    """Temporal synthesis of the LF band and `k` detail bands (`(n_b, ...)` each; the missing
    finer details are zero): `(T, ...)` with full_rate, else the level's frames. With
    skip_zero, None when every band is zero (nothing to add)."""
    if skip_zero and not any(b.any() for b in bands):
        return None
    tail = bands[0].shape[1:]
    details = list(bands[1:]) + [np.zeros((n, *tail)) for n in detail_lens[k:]]
    dec = Decomposition(bands[0], details, h.frames, h.scheme_id, h.levels)
    return unlift(dec) if full_rate else unlift(dec, levels=k)


def _basis_positions(qb: QuantizedBasis, h: StreamHeader, k: int, full_rate: bool) -> np.ndarray:
    """`(T', V, 3)` float64 positions of the trajectory basis alone with `k` detail levels.

    Synthesis is linear along t: the `(n, 3, K + 1)` coefficients are synthesized (tiny) and
    projected onto the fields once, instead of synthesizing every band's `(n, V, 3)` part."""
    _, detail_lens = subband_frame_counts(h)
    part = _synthesize(qb.coefficient_bands(), detail_lens, k, full_rate, h)
    assert part is not None  # (T', 3, K + 1)
    n_out, v = part.shape[0], h.vertices
    fields = dequantize(qb.fields_q, qb.field_step)  # (K, V); the translation field is 1
    proj = (part[:, :, :-1].reshape(n_out * 3, -1) @ fields).reshape(n_out, 3, v)
    out = np.empty((n_out, v, 3))
    mean = qb.mean()
    for c in range(3):  # one pass per coordinate: mean + translation + basis
        np.add(proj[:, c, :], (mean[:, c][None, :] + part[:, c, -1:]), out=out[:, :, c])
    return out


@lru_cache(maxsize=8)
def _mesh_of(
    payload: bytes, vertices: int, faces: int, corners: int, spatial: bool
) -> tuple[Faces, Stencils]:
    """Faces and prediction stencils of a connectivity payload (cached: a progressive client
    decodes prefix after prefix of the same stream)."""
    decoded = decode_connectivity(payload, vertices, faces, corners)
    st = build_stencils(decoded, vertices, spatial=spatial)
    for arr in (decoded.indices, decoded.sizes):
        arr.flags.writeable = False  # shared between callers through the cache
    return decoded, st


def decode(data: bytes, *, levels: int | None = None, full_rate: bool = False) -> Animation:
    """Decode a `.mwv` stream, or a prefix ending on a chunk boundary.

    levels: detail levels to apply (None: all present); the result has
    ceil(T / 2**(N - k)) frames at fps / 2**(N - k), or all T frames with full_rate=True (the
    missing finer details taken as zero). Raises FormatError on malformed input.
    """
    info = read_stream_info(data)
    h = info.header
    if len(info.chunks) < 3:
        raise FormatError("stream prefix ends before the LF chunk", chunk="LF", offset=len(data))
    available = len(info.chunks) - 3
    k = available if levels is None else levels
    if not 0 <= k <= h.levels:
        raise ValueError(f"levels must lie in [0, {h.levels}], got {k}")
    if k > available:
        raise FormatError(
            f"{k} detail levels asked for, the stream holds {available}",
            chunk=f"DETAIL {available + 1}",
            offset=len(data),
        )
    conn = info.chunks[1]
    faces, st = _mesh_of(
        conn.payload, h.vertices, h.faces, h.corners, h.spatial == SpatialMode.PARALLELOGRAM
    )
    lf_len, detail_lens = subband_frame_counts(h)
    lf_chunk = info.chunks[2]
    lens = [lf_len, *detail_lens[:k]]
    names = ["LF"] + [f"DETAIL {j + 1}" for j in range(k)]
    chunks = info.chunks[2 : 3 + k]
    qb: QuantizedBasis | None = None
    heads = []
    for b, (c, n, name) in enumerate(zip(chunks, lens, names, strict=True)):
        pos = 0
        if h.basis:
            if b == 0:
                qb, pos = read_basis(c.payload, st, n, name, c.offset + 8)
            else:
                assert qb is not None
                coefs, factor, pos = read_coefs(
                    c.payload, 0, n, qb.components + 1, name, c.offset + 8
                )
                qb = with_band(qb, coefs, factor)
        heads.append(_parse_band(c.payload[pos:], st, n, name, c.offset + 8 + pos))
    residuals = decode_chunks(
        [hd.residual_payload for hd in heads],
        st,
        [3 * hd.fields for hd in heads],
        where=[f"{name} (offset {hd.offset})" for name, hd in zip(names, heads, strict=True)],
    )
    # the spatial inverse runs once over the columns of all chunks, each with its predictor
    stacked = np.concatenate(residuals, axis=1)
    predictors = np.concatenate(
        [np.full(r.shape[1], hd.predictor) for r, hd in zip(residuals, heads, strict=True)]
    )
    rows_all = from_residuals(stacked, st, predictors.astype(np.int64))
    parts = np.split(rows_all, np.cumsum([r.shape[1] for r in residuals])[:-1], axis=1)
    bands = [
        _finish_band(hd, r, st, n, name)
        for hd, r, n, name in zip(heads, parts, lens, names, strict=True)
    ]
    fps = h.fps if full_rate else h.fps / (1 << (h.levels - k))
    positions = _synthesize(bands, detail_lens, k, full_rate, h, skip_zero=qb is not None)
    if qb is not None:
        proj = _basis_positions(qb, h, k, full_rate)
        positions = proj if positions is None else positions + proj
    assert positions is not None
    out = positions.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise FormatError("decoded positions are not finite", chunk="LF", offset=lf_chunk.offset)
    return Animation(positions=out, faces=faces, fps=fps)
