"""Quality layers, encoder side (docs/format.md 11.7): a segment's v1.0 stream (codec.coder,
unchanged search and final indices) re-layered as LAYER payloads (`layer_segment`). A
plain-wavelet segment's LF and DETAIL payloads become its BAND layers. A trajectory-basis
segment becomes BASIS layers: layer 0 at the first shift B (`choose_shifts`), then passes of
bit-plane refinements (`pass_shifts`, `plan_layers`: the components not in layer 0 enter in
the last pass, ordered with its refinements by error removed per byte), coded by
`basis_layer_bodies`; then its residual subbands, if any, as BAND layers. Every layer records
the KG of the prefix that ends with it, reconstructed from the encoder's own indices
(`codec.layers.reconstruct`, the decoder's arithmetic). The decoder: codec.layers_decoder.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from codec.band import BAND_HEADER, parse_band
from codec.basis import (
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
from codec.entropy import encode_residuals
from codec.format import BandMode, LayerKind, SpatialMode
from codec.layers import (
    BASIS_LAYER_HEADER,
    LAYER_STEP,
    BasisState,
    _clamped,
    _group_activity,
    _u32_block,
    at_shift,
    index_values,
    reconstruct,
    refinement_interval,
    refinement_residuals,
)
from codec.prediction import (
    column_residuals,
    order0_bits,
)
from codec.stencils import Stencils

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
    bs: BasisState | None = None
    if qb is not None:
        k_all = qb.components
        cols = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)  # (V, 3 + K) vertex order
        coefs = qb.coefficient_bands()  # (n_b, 3, K + 1): q * step, as read_coefs gives
        shifts = np.zeros(3 + k_all, dtype=np.int64)
        bs = BasisState(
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



__all__ = [
    "LayerStep",
    "LayeredSegment",
    "basis_layer_bodies",
    "choose_shifts",
    "column_weights",
    "layer_segment",
    "pass_shifts",
    "plan_layers",
]
