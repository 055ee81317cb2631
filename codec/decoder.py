"""Decode a `.mwv` stream, or any chunk-aligned prefix of one, to an Animation."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from codec.animation import Animation, Faces
from codec.band import BandHead, finish_band, parse_band
from codec.basis import (
    QuantizedBasis,
    read_basis,
    read_coefs,
    with_band,
)
from codec.connectivity import decode_connectivity
from codec.container import (
    StreamHeader,
    read_stream_info,
    subband_frame_counts,
)
from codec.entropy import decode_chunks
from codec.errors import FormatError
from codec.format import SpatialMode
from codec.lifting import (
    Decomposition,
    unlift,
)
from codec.prediction import from_residuals
from codec.quantization import dequantize
from codec.stencils import Stencils, build_stencils


def synthesize(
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


def basis_positions(
    qb: QuantizedBasis,
    h: StreamHeader,
    k: int,
    full_rate: bool,
    dtype: type[np.floating[Any]] = np.float64,
) -> np.ndarray:
    """`(T', V, 3)` positions of the trajectory basis alone with `k` detail levels, computed
    in float64 and stored as `dtype` (float32: the float64 sums rounded, as `astype` does).

    Synthesis is linear along t: the `(n, 3, K + 1)` coefficients are synthesized (tiny) and
    projected onto the fields once, instead of synthesizing every band's `(n, V, 3)` part."""
    fields = dequantize(qb.fields_q, qb.field_step)  # (K, V); the translation field is 1
    return basis_part(qb.mean(), fields, qb.coefficient_bands(), h, k, full_rate, dtype)


def basis_part(
    mean: np.ndarray,
    fields: np.ndarray,
    coef_bands: list[np.ndarray],
    h: StreamHeader,
    k: int,
    full_rate: bool,
    dtype: type[np.floating[Any]] = np.float64,
) -> np.ndarray:
    """`(T', V, 3)` positions of a decoded basis: mean `(V, 3)`, fields `(K, V)` float64 and
    per subband `(n_b, 3, K + 1)` coefficients (the translation last), `k` detail levels."""
    _, detail_lens = subband_frame_counts(h)
    part = synthesize(coef_bands, detail_lens, k, full_rate, h)
    assert part is not None  # (T', 3, K + 1)
    n_out, v = part.shape[0], h.vertices
    proj = (part[:, :, :-1].reshape(n_out * 3, -1) @ fields).reshape(n_out, 3, v)
    out = np.empty((n_out, v, 3), dtype=dtype)
    for c in range(3):  # one pass per coordinate: mean + translation + basis
        np.add(proj[:, c, :], (mean[:, c][None, :] + part[:, c, -1:]), out=out[:, :, c])
    return out


@lru_cache(maxsize=8)
def mesh_of(
    payload: bytes, vertices: int, faces: int, corners: int, spatial: bool
) -> tuple[Faces, Stencils]:
    """Faces and prediction stencils of a connectivity payload (cached: a progressive client
    decodes prefix after prefix of the same stream)."""
    decoded = decode_connectivity(payload, vertices, faces, corners)
    st = build_stencils(decoded, vertices, spatial=spatial)
    for arr in (decoded.indices, decoded.sizes):
        arr.flags.writeable = False  # shared between callers through the cache
    return decoded, st


def decode_bands(
    heads: list[BandHead], st: Stencils, lens: list[int], names: list[str]
) -> list[np.ndarray]:
    """The `(n_b, V, 3)` float64 subbands of consecutive band payloads (parsed by
    `parse_band`; each band's parent activity from the previous one's residuals)."""
    residuals = decode_chunks(
        [hd.residual_payload for hd in heads],
        st,
        [3 * hd.fields for hd in heads],
        where=[f"{name} (offset {hd.offset})" for name, hd in zip(names, heads, strict=True)],
    )
    if not residuals:
        return []
    # the spatial inverse runs once over the columns of all chunks, each with its predictor
    stacked = np.concatenate(residuals, axis=1)
    predictors = np.concatenate(
        [np.full(r.shape[1], hd.predictor) for r, hd in zip(residuals, heads, strict=True)]
    )
    rows_all = from_residuals(stacked, st, predictors.astype(np.int64))
    parts = np.split(rows_all, np.cumsum([r.shape[1] for r in residuals])[:-1], axis=1)
    return [
        finish_band(hd, r, st, n, name)
        for hd, r, n, name in zip(heads, parts, lens, names, strict=True)
    ]


def decode(data: bytes, *, levels: int | None = None, full_rate: bool = False) -> Animation:
    """Decode a `.mwv` stream, or a prefix ending on a chunk boundary.

    levels: detail levels to apply (None: all present); the result has
    ceil(T / 2**(N - k)) frames at fps / 2**(N - k), or all T frames with full_rate=True (the
    missing finer details taken as zero). Raises FormatError on malformed input.
    """
    info = read_stream_info(data)
    h = info.header
    if h.segmented:  # format 1.1: segment by segment (codec/segments.py, docs/format.md 10)
        from codec.segments import decode as decode_segmented

        return decode_segmented(data, levels=levels, full_rate=full_rate)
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
    faces, st = mesh_of(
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
        heads.append(parse_band(c.payload[pos:], st, n, name, c.offset + 8 + pos))
    bands = decode_bands(heads, st, lens, names)
    fps = h.fps if full_rate else h.fps / (1 << (h.levels - k))
    # a corrupt stream may overflow float32 (or float64): no warning, the check below refuses it
    with np.errstate(over="ignore", invalid="ignore"):
        positions = synthesize(bands, detail_lens, k, full_rate, h, skip_zero=qb is not None)
        if positions is None:  # the basis alone: its float32 positions directly
            assert qb is not None
            out = basis_positions(qb, h, k, full_rate, np.float32)
        else:
            if qb is not None:
                positions += basis_positions(qb, h, k, full_rate)
            out = positions.astype(np.float32)
            del positions
    if not np.all(np.isfinite(out)):
        raise FormatError("decoded positions are not finite", chunk="LF", offset=lf_chunk.offset)
    return Animation(positions=out, faces=faces, fps=fps)
