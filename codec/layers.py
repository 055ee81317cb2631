"""Quality layers (format 1.2, docs/format.md 11): a segment as LAYER chunks, each prefix of
which decodes to every frame of the segment.

Encoder (`layer_segment`): the segment's v1.0 stream (codec.coder, unchanged search and final
indices) is re-layered. A plain-wavelet segment's LF and DETAIL payloads become its BAND
layers (temporal levels as quality layers). A trajectory-basis segment becomes BASIS layers:
the mean shape and fields as bit planes of their final indices (shift b_j = B - j, one plane
per layer, the sign with the first nonzero plane), the components entering in order of energy
when their first plane is nonzero, each with its temporal coefficients of every subband at full
precision; then its residual subbands, if any, as BAND layers. Every layer records the KG of
the prefix that ends with it (decoded here, as a decoder will).

Decoder (`SegmentDecoder`): layers added one by one, `positions()` for the prefix so far.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np

from codec.band import BAND_HEADER, BandHead, parse_band
from codec.basis import (
    MAX_COMPONENTS,
    ArrayMemo,
    QuantizedBasis,
    read_basis,
    read_coefs,
    with_band,
    write_coef_section,
)
from codec.container import (
    LAYER_HEAD,
    MAX_LAYERS,
    StreamHeader,
    read_stream_info,
    subband_frame_counts,
)
from codec.entropy import decode_residuals, encode_residuals, parent_activity
from codec.errors import FormatError
from codec.format import BandMode, LayerKind, Predictor, SpatialMode
from codec.jit import kernel
from codec.prediction import (
    column_residuals,
    from_column_residuals,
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

FIRST_SHARE = 0.05
"""The encoder's target for its first BASIS layer: the smallest shift B whose layer 0 is at
most this share of the segment's v1.0 stream (docs/format.md 11.7)."""

MIN_FIRST_BYTES = 256
"""... or at most this many bytes (small segments: a first layer of a few dozen bytes would
hold the mean shape alone)."""

MAX_AUTO_SHIFT = 12
"""Largest first shift the encoder's choice considers."""

MID_FRACTION = 1 / 3
"""The middle pass's shift, as a fraction of the first shift B: passes B, round(B / 3), 0
(measured on the six real sequences against B / 2 and 1, 2, 3 bit planes: docs/format.md
11.8)."""

ONE_PASS_MAX = 5
"""Up to this first shift, one refinement pass (a small segment's extra pass costs more in
stream overheads than it brings)."""

LAYER_SHARE = 0.10
"""The layers of a pass are cut at about this share of the segment's v1.0 stream."""

MIN_LAYER_BYTES = 512
"""... and at least this many bytes."""

ORDER_BY_GAIN = True
"""Within a pass, order the refinements and the new components by the squared error each
removes per byte (plan_layers' weights) rather than the new components first."""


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
                m = min(up, down)
                if r <= 2 * m:
                    delta = (r + 1) // 2 if r % 2 == 1 else -(r // 2)
                elif up > down:
                    delta = r - down
                else:
                    delta = up - r
                rows[i, j] = pred + delta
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
            up = hi - pred
            down = pred - lo
            r = residuals[i, j]
            if r < 0 or r > up + down:
                return i + 1
            m = min(up, down)
            if r <= 2 * m:
                delta = (r + 1) // 2 if r % 2 == 1 else -(r // 2)
            elif up > down:
                delta = r - down
            else:
                delta = up - r
            rows[i, j] = pred + delta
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


# ---------------------------------------------------------------------------------------------
# encoder


@dataclass(frozen=True)
class LayerStep:
    """One BASIS layer of the plan: its shift, the components present after it and the
    refined column range `[r0, r1)` (docs/format.md 11.5)."""

    shift: int
    components: int
    r0: int = 0
    r1: int = 0


def _alive(qb: QuantizedBasis, b: int) -> int:
    """1 + the last component whose final field indices reach 2^b (0 if none)."""
    if not qb.components:
        return 0
    alive = np.flatnonzero(np.abs(qb.fields_q).max(axis=1) >= (1 << b))
    return int(alive[-1]) + 1 if len(alive) else 0


def pass_shifts(first: int) -> list[int]:
    """The refinement passes' shifts after a first shift `first`: `first`, `round(first *
    MID_FRACTION)` (when `first` > ONE_PASS_MAX), 0."""
    mid = int(round(first * MID_FRACTION))
    return [first] + ([mid] if first > ONE_PASS_MAX else []) + ([0] if first else [])


def column_weights(qb: QuantizedBasis, h: StreamHeader) -> np.ndarray:
    """`(3 + K,)` what a unit of squared index error costs in squared position error, per
    column, summed over the segment's frames at full rate: `T m^2` for the mean columns, `f^2
    sum_{t,c} P[t][c][k]^2` for field k (`P` its synthesized coefficients; the components'
    cross terms neglected: their trajectories are nearly orthogonal)."""
    from codec.decoder import synthesize

    _, detail_lens = subband_frame_counts(h)
    part = synthesize(qb.coefficient_bands(), detail_lens, h.levels, True, h)
    assert part is not None  # (T, 3, K + 1)
    energy = np.einsum("tck,tck->k", part[:, :, :-1], part[:, :, :-1])
    return np.concatenate([np.full(3, part.shape[0] * qb.mean_step**2), energy * qb.field_step**2])


def _index_error(q: np.ndarray, b: int | None) -> np.ndarray:
    """Per column of final indices `q` `(V, w)`: the squared error sum of their values at
    shift b (None: the column absent, its values 0)."""
    if b is None:
        return np.sum(q.astype(np.float64) ** 2, axis=0)
    e = index_values(at_shift(q, b), np.full(q.shape[1], b)) - q
    return np.sum(e**2, axis=0)


def plan_layers(
    qb: QuantizedBasis,
    st: Stencils,
    shifts: list[int],
    target: float,
    weights: np.ndarray | None = None,
) -> list[LayerStep]:
    """The BASIS layers of passes at `shifts` (decreasing to 0): layer 0 = the mean and the
    components alive at shifts[0]; each later pass refines the present columns (mean first,
    then the components in order of energy), the last pass also brings the other components
    (at shift 0), cut into layers of about `target` bytes (estimated by order-0 entropy).
    weights: `(3 + K,)` `column_weights`: the last pass's refinements and new components are
    then merged, each sequence in its order, by the squared error each removes per estimated
    byte (else: the new components first)."""
    pairs = zip(shifts, shifts[1:], strict=False)
    if not shifts or shifts[-1] != 0 or any(a <= b for a, b in pairs):
        raise ValueError(f"shifts must decrease strictly to 0, got {shifts}")
    k_all = qb.components
    cols = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)[st.order]
    k0 = k_all if shifts[0] == 0 else _alive(qb, shifts[0])
    plan = [LayerStep(shifts[0], k0)]
    present = k0
    for prev, b in zip(shifts, shifts[1:], strict=False):
        # components enter in layer 0 or at shift 0 (coded once, directly: no refinement)
        new_k = k_all if b == 0 else present
        old = at_shift(cols[:, : 3 + present], prev)
        refined = at_shift(cols[:, : 3 + present], b)
        lo, hi = refinement_interval(old, np.full(old.shape[1], prev - b))
        ranks = np.empty_like(refined)
        _clamped(refined, ranks, lo, hi, st, np.zeros(old.shape[1], np.int64), False)
        costs = [order0_bits(ranks[:, c : c + 1]) / 8.0 for c in range(ranks.shape[1])]
        fresh = at_shift(cols[:, 3 + present : 3 + new_k], b)
        if fresh.shape[1]:
            resid, _ = column_residuals(fresh, st)
            costs += [order0_bits(resid[:, c : c + 1]) / 8.0 + 8.0 for c in range(resid.shape[1])]
        # items: the refinements of the present columns (mean, then components by energy)
        # and the new components; cut by size
        n_ref = 3 + present
        n_new = new_k - present
        if weights is None:
            order_items = [*range(n_ref, n_ref + n_new), *range(n_ref)]
        else:
            gain_ref = weights[:n_ref] * (
                _index_error(cols[:, :n_ref], prev) - _index_error(cols[:, :n_ref], b)
            )
            new_cols = cols[:, n_ref : n_ref + n_new]
            gain_new = weights[n_ref : n_ref + n_new] * (
                _index_error(new_cols, None) - _index_error(new_cols, b)
            )
            gains = np.concatenate([gain_ref, gain_new])
            order_items, i_r, i_n = [], 0, n_ref
            while i_r < n_ref or i_n < n_ref + n_new:
                take_new = i_r == n_ref or (
                    i_n < n_ref + n_new
                    and gains[i_n] * costs[i_r] > gains[i_r] * costs[i_n]
                )
                if take_new:
                    order_items.append(i_n)
                    i_n += 1
                else:
                    order_items.append(i_r)
                    i_r += 1
        cuts, acc = [], 0.0
        for pos_i, item in enumerate(order_items):
            acc += costs[item]
            if acc >= target and pos_i + 1 < len(order_items):
                cuts.append(pos_i + 1)
                acc = 0.0
        bounds = [0, *cuts, len(order_items)]
        for a, z in zip(bounds, bounds[1:], strict=False):
            ref = [c for c in order_items[a:z] if c < n_ref]
            k_after = present + sum(1 for c in order_items[:z] if c >= n_ref)
            r0, r1 = (ref[0], ref[-1] + 1) if ref else (0, 0)
            plan.append(LayerStep(b, k_after, r0, r1))
        present = new_k
    return plan


def basis_layer_bodies(
    qb: QuantizedBasis,
    st: Stencils,
    plan: list[LayerStep],
    first: tuple[int, bytes] | None = None,
) -> list[bytes]:
    """The BASIS layer bodies of `qb` following `plan` (see plan_layers); `first`: layer 0's
    field section as `_choose_first` coded it, `(shift, bytes)` (used when the shift is
    plan[0]'s)."""
    k_all = qb.components
    cols = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)[st.order]  # processing order
    shift = np.zeros(3 + k_all, dtype=np.int64)
    bodies = []
    k_prev = 0
    for j, step in enumerate(plan):
        b, kj = step.shift, step.components
        parts: list[bytes] = []
        if j == 0:
            parts.append(
                BASIS_LAYER_HEADER.pack(
                    k_all, len(plan), 0, 0, qb.mean_step, qb.field_step, qb.coef_step
                )
                + qb.scales.astype("<f4").tobytes()
            )
        parts.append(LAYER_STEP.pack(b, kj, step.r0, step.r1))
        for g in range(step.r0, step.r1, 3):
            sel = np.arange(g, min(g + 3, step.r1))
            d = shift[sel] - b
            if np.any(d < 1):
                raise ValueError(f"layer {j} refines a column not above shift {b}")
            old = np.ascontiguousarray(np.sign(cols[:, sel]) * (np.abs(cols[:, sel]) >> shift[sel]))
            new = at_shift(cols[:, sel], b)
            resid, predictors = refinement_residuals(new, old, d, st)
            parts.append(predictors.astype(np.uint8).tobytes())
            parts.append(_u32_block(encode_residuals(resid, st, _group_activity(old))))
            shift[sel] = b
        if j == 0 or kj > k_prev:
            c0, c1 = (0, 3 + kj) if j == 0 else (3 + k_prev, 3 + kj)
            if j == 0 and first is not None and first[0] == b:
                parts.append(first[1])
            else:
                vals = at_shift(cols[:, c0:c1], b)
                resid, predictors = column_residuals(vals, st)
                parts.append(predictors.astype(np.uint8).tobytes())
                parts.append(_u32_block(encode_residuals(resid, st)))
            shift[c0:c1] = b
            rows = list(range(k_prev, kj)) + ([k_all] if j == 0 else [])
            for band, q in enumerate(qb.coefs_q):
                parts.append(write_coef_section(q[:, :, rows], qb.band_factors[band]))
        k_prev = kj
        bodies.append(b"".join(parts))
    if k_prev != k_all or np.any(shift != 0):
        raise ValueError("the plan does not end with every component at shift 0")
    return bodies


@dataclass(frozen=True)
class LayeredSegment:
    """A segment as v1.2 layers: its basis flag, LAYER payloads (head + body) and KGs."""

    basis: bool
    payloads: list[bytes]
    kgs: list[float]


def _split_v10(
    data: bytes,
) -> tuple[StreamHeader, Stencils, QuantizedBasis | None, list[bytes]]:
    """A v1.0 stream's header, stencils, basis (all subbands' coefficients) and band bodies
    (the band payloads after the basis sections)."""
    from codec.decoder import mesh_of

    info = read_stream_info(data)
    h = info.header
    conn = info.chunks[1]
    _, st = mesh_of(
        conn.payload, h.vertices, h.faces, h.corners, h.spatial == SpatialMode.PARALLELOGRAM
    )
    lf_len, detail_lens = subband_frame_counts(h)
    lens = [lf_len, *detail_lens]
    payloads = [c.payload for c in info.chunks[2:]]
    if len(payloads) != h.levels + 1:
        raise ValueError(f"a complete v1.0 stream has {h.levels + 1} band chunks")
    if not h.basis:
        return h, st, None, payloads
    qb, pos = read_basis(payloads[0], st, lens[0], "LF", 0)
    bodies = [payloads[0][pos:]]
    for b in range(1, len(payloads)):
        coefs, factor, pos = read_coefs(payloads[b], 0, lens[b], qb.components + 1, "DETAIL", 0)
        qb = with_band(qb, coefs, factor)
        bodies.append(payloads[b][pos:])
    return h, st, qb, bodies


def _is_empty_band(body: bytes) -> bool:
    mode, _, _, k, *_ = BAND_HEADER.unpack_from(body, 0)
    return bool(mode == BandMode.BASIS and k == 0)


def _kg(positions: np.ndarray, decoded: np.ndarray, extent: float) -> float:
    d = np.subtract(positions, decoded, dtype=np.float64).ravel()
    num = float(np.sqrt(d @ d))
    if num == 0.0:
        return 0.0
    return 100.0 * num / extent if extent > 0 else float("inf")


_LAST: ArrayMemo[LayeredSegment] = ArrayMemo()
"""layer_segment's last result: a layered segment's bpvf rounds (codec/segments.py) often
search their way back to the same v1.0 stream."""


def layer_segment(
    v10: bytes,
    positions: np.ndarray,
    shifts: list[int] | None = None,
    layer_share: float | None = None,
) -> LayeredSegment:
    """Re-layer a segment's complete v1.0 stream (`codec.coder.encode` of its frames
    `positions` `(T_s, V, 3)`, for the KG of every prefix) as v1.2 layers (docs/format.md
    11.7). shifts: the BASIS passes' shifts (None: `choose_shifts`); layer_share: the layers'
    target size as a share of the stream (None: LAYER_SHARE). The same stream and frames
    layered again (the same array object, unchanged) give the last result without work."""
    key = (v10, None if shifts is None else tuple(shifts), layer_share)
    found = _LAST.get(positions, key)
    if found is not None:
        return found
    out = _layer_segment(v10, positions, shifts, layer_share)
    _LAST.put(positions, key, out)
    return out


def _layer_segment(
    v10: bytes,
    positions: np.ndarray,
    shifts: list[int] | None,
    layer_share: float | None,
) -> LayeredSegment:
    h, st, qb, band_bodies = _split_v10(v10)
    ref = np.asarray(positions, dtype=np.float64)
    extent = float(np.linalg.norm(ref - ref.mean(axis=1, keepdims=True)))
    if ref is not positions:  # the KGs below subtract in float64 from `positions` as given
        del ref  # (the same numbers): no float64 copy held while the prefixes are decoded
        ref = positions
    plan: list[LayerStep] = []
    bands = band_bodies
    if qb is None:
        kinds = [LayerKind.BAND] * len(band_bodies)
        bodies = band_bodies
    else:
        share = LAYER_SHARE if layer_share is None else layer_share
        first = None
        if shifts is None:
            shifts, first = _choose_first(qb, st, len(v10))
        target = max(share * len(v10), MIN_LAYER_BYTES)
        plan = plan_layers(qb, st, shifts, target, column_weights(qb, h) if ORDER_BY_GAIN else None)
        basis_bodies = basis_layer_bodies(qb, st, plan, first)
        bands = [] if all(_is_empty_band(b) for b in band_bodies) else band_bodies
        kinds = [LayerKind.BASIS] * len(basis_bodies) + [LayerKind.BAND] * len(bands)
        bodies = basis_bodies + bands
    if len(bodies) > MAX_LAYERS:
        raise ValueError(f"{len(bodies)} layers, at most {MAX_LAYERS}")
    n = len(bodies)
    payloads, kgs = [], []
    for j, out in enumerate(_prefix_positions(h, st, qb, plan, bands)):
        kg = _kg(ref, out, extent)
        kgs.append(kg)
        payloads.append(LAYER_HEAD.pack(int(kinds[j]), n, 0, kg) + bodies[j])
    if len(kgs) != n:
        raise AssertionError(f"{len(kgs)} prefixes reconstructed for {n} layers")
    return LayeredSegment(qb is not None, payloads, kgs)


def _prefix_positions(
    h: StreamHeader,
    st: Stencils,
    qb: QuantizedBasis | None,
    plan: list[LayerStep],
    band_bodies: list[bytes],
) -> Iterator[np.ndarray]:
    """The float32 `(T_s, V, 3)` full-rate positions a decoder reconstructs from each prefix
    of the layers (the BASIS layers of `plan`, then the BAND layers `band_bodies`), from the
    encoder's own indices (the refined index of a column at shift b is `at_shift(q, b)`)
    instead of decoding the layers: SegmentDecoder.positions' arithmetic (`reconstruct`) on
    the same numbers, so the same float32 results; the bands are decoded once."""
    from codec.decoder import decode_bands

    lf_len, detail_lens = subband_frame_counts(h)
    lens = [lf_len, *detail_lens]
    bs: _BasisState | None = None
    if qb is not None:
        k_all = qb.components
        cols = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)  # (V, 3 + K) vertex order
        coefs = qb.coefficient_bands()  # (n_b, 3, K + 1): q * step, as read_coefs gives
        shifts = np.zeros(3 + k_all, dtype=np.int64)
        bs = _BasisState(
            components=k_all,
            basis_layers=len(plan),
            steps=(qb.mean_step, qb.field_step, qb.coef_step),
            scales=np.zeros(0),
            index=np.zeros((st.vertices, 0), dtype=np.int64),
            coefs=[],
            translation=[c[:, :, k_all:] for c in coefs],
            shifts=shifts,
        )
        for j, step in enumerate(plan):
            kj = step.components
            shifts[step.r0 : step.r1] = step.shift
            if j == 0 or kj > bs.present:
                shifts[(0 if j == 0 else 3 + bs.present) : 3 + kj] = step.shift
            bs.present = kj
            bs.index = np.sign(cols[:, : 3 + kj]) * (np.abs(cols[:, : 3 + kj]) >> shifts[: 3 + kj])
            bs.coefs = [c[:, :, :kj] for c in coefs]
            if j < len(plan) - 1 or not band_bodies:
                yield reconstruct(h, st.vertices, lens, [], bs, h.levels, True)
    if not band_bodies:
        return
    names = [f"band {b}" for b in range(len(band_bodies))]
    heads = [
        parse_band(body, st, n, name, 0)
        for body, n, name in zip(band_bodies, lens, names, strict=False)
    ]
    bands = decode_bands(heads, st, lens[: len(heads)], names)
    for b in range(len(bands)):
        yield reconstruct(h, st.vertices, lens, bands[: b + 1], bs, h.levels, True)


def choose_shifts(qb: QuantizedBasis, st: Stencils, total: int) -> list[int]:
    """The passes (`pass_shifts`) of the smallest first shift B whose BASIS layer 0 is at
    most FIRST_SHARE of `total` bytes (or MIN_FIRST_BYTES), B at most the shift where the
    first component enters and MAX_AUTO_SHIFT."""
    return _choose_first(qb, st, total)[0]


def _choose_first(
    qb: QuantizedBasis, st: Stencils, total: int
) -> tuple[list[int], tuple[int, bytes] | None]:
    """choose_shifts, and layer 0's field section (b), `(B, bytes)`, if it was coded.

    Layer 0's size falls as B grows (fewer components, each index `2^-B` of the final one:
    about 1.5x per shift on every stream measured), so the scan starts at the largest B
    allowed, where layer 0 is cheapest to code, and goes down while it fits."""
    # at most the shift where the first component enters (a first layer without any would
    # show the mean shape alone)
    top = MAX_AUTO_SHIFT
    if qb.components:
        top = min(top, int(np.abs(qb.fields_q[0]).max()).bit_length() - 1)
    top = max(top, 0)
    limit = max(FIRST_SHARE * total, MIN_FIRST_BYTES)
    # layer 0 without its fields' residual stream: header, scales, step, the stream's length
    # and the temporal coefficients of its components (at full precision, often most of it)
    fixed = BASIS_LAYER_HEADER.size + 4 * len(qb.scales) + LAYER_STEP.size + 4
    sections: dict[int, bytes] = {}
    best: tuple[int, bytes] | None = None
    for b in range(top, -1, -1):
        k0 = qb.components if b == 0 else _alive(qb, b)
        if k0 not in sections:
            sections[k0] = _first_coef_sections(qb, k0)
        if fixed + len(sections[k0]) > limit:
            break  # too big whatever its fields code to: not entropy-coded
        fields = _first_fields(qb, st, LayerStep(b, k0))
        if fixed - 4 + len(fields) + len(sections[k0]) > limit:
            break
        best = (b, fields)
    return pass_shifts(top if best is None else best[0]), best


def _first_fields(qb: QuantizedBasis, st: Stencils, step: LayerStep) -> bytes:
    """Layer 0's field section (b) for `step`: predictors, u32 length, residual stream of
    the mean and the first `step.components` fields at `step.shift`."""
    cols = np.concatenate([qb.mean_q, qb.fields_q[: step.components].T], axis=1)[st.order]
    resid, predictors = column_residuals(at_shift(cols, step.shift), st)
    return predictors.astype(np.uint8).tobytes() + _u32_block(encode_residuals(resid, st))


def basis_layer_bodies_first(qb: QuantizedBasis, st: Stencils, shift: int) -> bytes:
    """Layer 0's body alone at first shift `shift` (what choose_shifts measures)."""
    k0 = qb.components if shift == 0 else _alive(qb, shift)
    return basis_layer_bodies_prefix(qb, st, LayerStep(shift, k0))


def _first_coef_sections(qb: QuantizedBasis, k0: int) -> bytes:
    """Layer 0's coefficient sections: components [0, k0) and the translation, every band."""
    rows = [*range(k0), qb.components]
    return b"".join(
        write_coef_section(q[:, :, rows], qb.band_factors[band])
        for band, q in enumerate(qb.coefs_q)
    )


def basis_layer_bodies_prefix(
    qb: QuantizedBasis, st: Stencils, step: LayerStep, coef_sections: bytes | None = None
) -> bytes:
    """Layer 0's body for `step` (placeholder steps in its header: what choose_shifts
    measures); `coef_sections`: `_first_coef_sections(qb, step.components)` if known."""
    k_all, k0, b = qb.components, step.components, step.shift
    if coef_sections is None:
        coef_sections = _first_coef_sections(qb, k0)
    parts = [
        BASIS_LAYER_HEADER.pack(k_all, 1, 0, 0, 1.0, 1.0, 1.0),
        qb.scales.astype("<f4").tobytes(),
        LAYER_STEP.pack(b, k0, 0, 0),
        _first_fields(qb, st, step),
        coef_sections,
    ]
    return b"".join(parts)


# ---------------------------------------------------------------------------------------------
# decoder


@dataclass
class _BasisState:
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


class SegmentDecoder:
    """The layers of one v1.2 segment, added in order (`add`), and the positions of the
    prefix so far (`positions`). `header`: the stream header with `frames := T_s` and the
    segment's basis flag (what codec.segments builds for a segment); `st`: the mesh
    stencils; `name`: how errors name the segment (e.g. "segment 0")."""

    def __init__(self, st: Stencils, header: StreamHeader, name: str = "segment") -> None:
        self.st = st
        self.header = header
        self.name = name
        lf_len, detail_lens = subband_frame_counts(header)
        self.lens = [lf_len, *detail_lens]
        self.basis: _BasisState | None = None
        self.band_heads: list[BandHead] = []
        self.count = 0

    def _where(self, j: int) -> str:
        return f"LAYER {j} of {self.name}"

    def add(self, payload: bytes, offset: int, j: int) -> None:
        """Add LAYER j's payload (head + body; `offset`: where the payload starts in the
        stream, for errors). The chunk order and head were checked by read_stream_info."""
        if j != self.count:
            raise FormatError(
                f"layer {j} added after {self.count} layers", chunk=self._where(j), offset=offset
            )
        kind = payload[0]
        body = payload[LAYER_HEAD.size :]
        at = offset + LAYER_HEAD.size
        if kind == LayerKind.BASIS:
            if not self.header.basis or self.band_heads:
                raise FormatError("unexpected BASIS layer", chunk=self._where(j), offset=offset)
            self._add_basis(body, at, j)
        else:
            if self.header.basis and (
                self.basis is None or self.basis.layers < self.basis.basis_layers
            ):
                raise FormatError(
                    "BAND layer before the last BASIS layer", chunk=self._where(j), offset=offset
                )
            b = len(self.band_heads)
            if b >= len(self.lens):
                raise FormatError("too many BAND layers", chunk=self._where(j), offset=offset)
            self.band_heads.append(parse_band(body, self.st, self.lens[b], self._where(j), at))
        self.count += 1

    def _add_basis(self, body: bytes, at: int, j: int) -> None:
        where = self._where(j)
        v = self.st.vertices
        pos = 0
        if j == 0:
            if len(body) < BASIS_LAYER_HEADER.size:
                raise FormatError("basis header truncated", chunk=where, offset=at)
            k, n_basis, flags, zero, m, f, g = BASIS_LAYER_HEADER.unpack_from(body, 0)
            steps = np.array([m, f, g])
            if k > MAX_COMPONENTS or flags or zero or not np.all(np.isfinite(steps) & (steps > 0)):
                raise FormatError("bad basis header", chunk=where, offset=at)
            pos = BASIS_LAYER_HEADER.size
            if pos + 4 * k > len(body):
                raise FormatError("basis scales truncated", chunk=where, offset=at + pos)
            scales = np.frombuffer(body, "<f4", k, pos).astype(np.float32)
            if not np.all(np.isfinite(scales) & (scales > 0)):
                raise FormatError("bad basis scales", chunk=where, offset=at + pos)
            pos += 4 * k
            self.basis = _BasisState(
                components=k,
                basis_layers=n_basis,
                steps=(float(m), float(f), float(g)),
                scales=np.append(scales.astype(np.float64), np.sqrt(v)),
                # what is allocated grows with the columns and components sent (each bounded
                # by its payload's size), not with the K claimed here
                index=np.zeros((v, 0), dtype=np.int64),
                coefs=[np.zeros((n, 3, 0)) for n in self.lens],
                translation=[np.zeros((n, 3, 1)) for n in self.lens],
            )
        bs = self.basis
        assert bs is not None
        if bs.layers >= bs.basis_layers:
            raise FormatError("more BASIS layers than layer 0 declared", chunk=where, offset=at)
        if pos + LAYER_STEP.size > len(body):
            raise FormatError("BASIS layer truncated", chunk=where, offset=at + pos)
        b, kj, r0, r1 = LAYER_STEP.unpack_from(body, pos)
        pad = body[pos + 1 : pos + 4]
        k_prev = bs.present
        if bs.shifts is None:
            bs.shifts = np.zeros(3 + bs.components, dtype=np.int64)
        if (
            pad != bytes(3)
            or b > MAX_SHIFT
            or not k_prev <= kj <= bs.components
            or not r0 <= r1 <= 3 + k_prev
            or (j == 0 and r1 > 0)
        ):
            raise FormatError(
                f"bad BASIS layer step (shift {b}, {kj} components after {k_prev} of "
                f"{bs.components}, refined columns [{r0}, {r1}))",
                chunk=where,
                offset=at + pos,
            )
        pos += LAYER_STEP.size
        for g in range(r0, r1, 3):
            sel = np.arange(g, min(g + 3, r1))
            w = len(sel)
            d = bs.shifts[sel] - b
            if np.any(d < 1):
                raise FormatError(
                    f"refinement to shift {b} of a column already at shift "
                    f"{int(bs.shifts[sel].min())}",
                    chunk=where,
                    offset=at + pos,
                )
            if pos + w > len(body):
                raise FormatError("refinement predictors truncated", chunk=where, offset=at)
            predictors = np.frombuffer(body, np.uint8, w, pos).astype(np.int64)
            if int(predictors.max(initial=0)) > Predictor.MEAN:
                raise FormatError("unknown refinement predictor", chunk=where, offset=at + pos)
            pos += w
            payload, pos = _read_block(body, pos, where, at)
            rows = np.ascontiguousarray(bs.index[:, g : g + w])  # refined in place
            act = np.empty((v, 3), dtype=np.int64)
            if _group_prepare_kernel(rows, d, act):
                raise FormatError("refined index out of range", chunk=where, offset=at + pos)
            r = decode_residuals(payload, self.st, w, act, where=where)
            st = self.st
            bad = _refine_kernel(
                rows, d, r, st.term_ptr, st.term_row, st.term_weight, st.divisor, st.mean_ptr,
                st.mean_row, predictors,
            )  # fmt: skip
            if bad:
                raise FormatError(
                    f"refinement rank outside its interval in columns {g}..{g + w - 1} (row "
                    f"{bad - 1})",
                    chunk=where,
                    offset=at + pos,
                )
            bs.index[:, g : g + w] = rows
            bs.shifts[sel] = b
        if j == 0 or kj > k_prev:
            c0, c1 = (0, 3 + kj) if j == 0 else (3 + k_prev, 3 + kj)
            ncols = c1 - c0
            if pos + ncols > len(body):
                raise FormatError("field predictors truncated", chunk=where, offset=at + pos)
            predictors = np.frombuffer(body, np.uint8, ncols, pos).astype(np.int64)
            if int(predictors.max(initial=0)) > Predictor.MEAN:
                raise FormatError("unknown field predictor", chunk=where, offset=at + pos)
            pos += ncols
            payload, pos = _read_block(body, pos, where, at)
            if ncols * v > (1 << 22) + (len(payload) << 16):
                raise FormatError("fields too large for their payload", chunk=where, offset=at)
            resid = decode_residuals(payload, self.st, ncols, where=where)
            rows = from_column_residuals(resid, self.st, predictors)
            if rows.size and int(np.abs(rows).max()) > INDEX_LIMIT:
                raise FormatError("field index out of range", chunk=where, offset=at + pos)
            assert c0 == bs.index.shape[1]
            bs.index = np.concatenate([bs.index, rows], axis=1)
            bs.shifts[c0:c1] = b
            comp_rows = [*range(k_prev, kj)] + ([bs.components] if j == 0 else [])
            for band, n in enumerate(self.lens):
                q, factor, pos = read_coefs(body, pos, n, len(comp_rows), where, at)
                step = (bs.steps[2] * factor) / bs.scales[comp_rows]
                vals = q.astype(np.float64) * step[None, None, :]
                if j == 0:
                    bs.translation[band] = vals[:, :, -1:]
                    vals = vals[:, :, :-1]
                bs.coefs[band] = np.concatenate([bs.coefs[band], vals], axis=2)
        if pos != len(body):
            raise FormatError(
                f"{len(body) - pos} bytes left over in the BASIS layer",
                chunk=where,
                offset=at + pos,
            )
        bs.present = kj
        bs.layers += 1
        if bs.layers == bs.basis_layers and (kj != bs.components or np.any(bs.shifts)):
            raise FormatError(
                "the last BASIS layer leaves components missing or columns not at shift 0",
                chunk=where,
                offset=at,
            )

    def positions(self, levels: int | None = None, full_rate: bool = True) -> np.ndarray:
        """float32 positions of the prefix so far: `(T_s, V, 3)` at full rate, else the
        `levels` frames (docs/format.md 11.5); missing subbands and components are zero."""
        from codec.decoder import decode_bands

        h = self.header
        k = h.levels if levels is None else levels
        if self.count == 0:
            raise FormatError("no layer of the segment", chunk=self._where(0), offset=0)
        if self.header.basis and self.basis is None:
            raise FormatError("no BASIS layer", chunk=self._where(0), offset=0)
        first_band = self.count - len(self.band_heads)
        names = [self._where(j) for j in range(first_band, self.count)]
        bands = (
            decode_bands(self.band_heads, self.st, self.lens[: len(self.band_heads)], names)
            if self.band_heads
            else []
        )
        bs = self.basis
        if bs is not None:  # the indices to vertex order
            index = np.empty_like(bs.index)
            index[self.st.order] = bs.index
            bs = replace(bs, index=index)
        out = reconstruct(h, self.st.vertices, self.lens, bands, bs, k, full_rate)
        if not np.all(np.isfinite(out)):
            raise FormatError(
                "decoded positions are not finite", chunk=self._where(self.count - 1), offset=0
            )
        return out


def reconstruct(
    h: StreamHeader,
    v: int,
    lens: list[int],
    bands: list[np.ndarray],
    bs: _BasisState | None,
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


def _read_block(body: bytes, pos: int, where: str, at: int) -> tuple[bytes, int]:
    if pos + 4 > len(body):
        raise FormatError("block length truncated", chunk=where, offset=at + pos)
    (length,) = struct.unpack_from("<I", body, pos)
    pos += 4
    if pos + length > len(body):
        raise FormatError("block truncated", chunk=where, offset=at + pos)
    return body[pos : pos + length], pos + length


__all__ = [
    "LayeredSegment",
    "SegmentDecoder",
    "at_shift",
    "basis_layer_bodies",
    "choose_shifts",
    "plan_layers",
    "index_values",
    "layer_segment",
]
