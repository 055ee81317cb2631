"""Band payloads (docs/format.md 6): the band header, the quantized fields of a planned
subband and their residual rows (encoder); parsing a payload and rebuilding the subband
(decoder).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from codec.allocation import (
    BandPlan,
    basis_fields_kept,
    temporal_residuals,
    temporal_unresiduals,
)
from codec.errors import FormatError
from codec.format import BandMode, Predictor
from codec.prediction import best_residuals
from codec.quantization import dequantize, quantize
from codec.stencils import Stencils

BAND_HEADER = struct.Struct("<BBHI3d")
"""mode, temporal order, flags, K (fields), steps (x, y, z)."""


BAND_PREDICTOR_MASK = 3
"""Band flags bits 0-1: the `Predictor` of the spatial prediction (docs/format.md 6.4)."""


def quantized_fields(plan: BandPlan) -> tuple[np.ndarray, np.ndarray | None]:
    """(K, V, 3) int64 indices and the (n, K) float32 basis (BASIS mode) of a planned band."""
    rep = plan.representation
    if rep.mode == BandMode.BASIS:
        kept = basis_fields_kept(rep, plan.steps)
        assert rep.basis is not None
        return quantize(rep.fields[:kept], plan.steps), rep.basis[:, :kept]
    return quantize(rep.fields, plan.steps), None


def reconstruct(q: np.ndarray, steps: np.ndarray, basis: np.ndarray | None, n: int) -> np.ndarray:
    """Subband `(n, V, 3)` float64 from its indices."""
    fields = dequantize(q, steps)
    if basis is None:
        return fields
    v = q.shape[1]
    if basis.shape[1] == 0:
        return np.zeros((n, v, 3))
    return (basis.astype(np.float64) @ fields.reshape(len(q), -1)).reshape(n, v, 3)


def band_rows(plan: BandPlan, st: Stencils) -> tuple[bytes, np.ndarray]:
    """A subband's payload head (band header + basis) and its residual rows `(V, 3K)`."""
    q, basis = quantized_fields(plan)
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
class BandHead:
    mode: BandMode
    temporal: int
    predictor: int
    fields: int
    steps: np.ndarray
    basis: np.ndarray | None
    residual_payload: bytes
    offset: int  # of the residual stream in the stream


def parse_band(payload: bytes, st: Stencils, n: int, where: str, offset: int) -> BandHead:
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
    return BandHead(
        band_mode,
        temporal,
        flags & BAND_PREDICTOR_MASK,
        k,
        steps_arr,
        basis,
        rest,
        offset + pos,
    )


def finish_band(head: BandHead, rows: np.ndarray, st: Stencils, n: int, where: str) -> np.ndarray:
    """`(n, V, 3)` float64 subband from its decoded index rows (processing order)."""
    v, k = st.vertices, head.fields
    q = np.empty_like(rows)
    q[st.order] = rows
    q = temporal_unresiduals(q.reshape(v, k, 3).transpose(1, 0, 2), head.temporal)
    if q.size and int(np.abs(q).max()) > (1 << 52):
        raise FormatError("coefficient out of range", chunk=where, offset=head.offset)
    return reconstruct(q, head.steps, head.basis, n)
