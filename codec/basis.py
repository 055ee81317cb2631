"""Trajectory basis: a low-rank (PCA-like) model of the motion inside the level structure.

The centred positions, as a `(3T, V)` matrix (rows = coordinate x frame), are approximated by
`U F`: K scalar spatial fields `F` (K, V) (a field of the mesh per component, scaled by its
singular value) and unit temporal coefficient vectors `U` (3T, K). The coefficients are lifted
along time with the stream's scheme, so each level carries its own coefficients: the LF chunk
holds the mean shape, the fields and the LF coefficients; each detail chunk the coefficients of
its level. The wavelet coder then codes what the basis misses (the residual subbands).

Quantization: fields (and the mean) with one step each, spatially predicted and range-coded like
any mesh field; coefficient k of subband b with step `coef_step / scale_k / sqrt(w_b)` (the
error of component k reaches the output with weight scale_k^2 and the lifting gain w_b).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from codec.entropy import decode_residuals, encode_residuals
from codec.errors import FormatError
from codec.lifting import Decomposition, lift
from codec.prediction import Stencils, from_residuals, to_residuals
from codec.quantization import dequantize, quantize

MAX_COMPONENTS = 1024
"""Largest number of basis components a stream may carry."""

BASIS_HEADER = struct.Struct("<I3d")
"""K, mean step, field step, coefficient step."""

COEF_HEADER = struct.Struct("<dI")
"""band factor 1 / sqrt(w_b), coefficient payload length."""


@dataclass(frozen=True)
class BasisFit:
    """The unquantized trajectory basis of an animation."""

    mean: np.ndarray  # (V, 3)
    fields: np.ndarray  # (K, V): singular value times right singular vector
    scales: np.ndarray  # (K,) singular values
    coef_bands: list[np.ndarray]  # per subband (n_b, 3, K): lifted unit coefficients


@dataclass(frozen=True)
class QuantizedBasis:
    """What the stream carries of a basis, and its reconstruction per subband."""

    mean_step: float
    field_step: float
    coef_step: float
    scales: np.ndarray  # (K,) float32
    mean_q: np.ndarray  # (V, 3) int64
    fields_q: np.ndarray  # (K, V) int64
    coefs_q: list[np.ndarray]  # per subband (n_b, 3, K) int64
    band_factors: list[float]  # per subband 1 / sqrt(w_b)

    @property
    def components(self) -> int:
        return int(len(self.scales))

    def coef_steps(self, band: int) -> np.ndarray:
        """(K,) dequantization steps of subband `band`'s coefficients."""
        return (self.coef_step * self.band_factors[band]) / self.scales.astype(np.float64)

    def bands(self) -> list[np.ndarray]:
        """The basis approximation of every subband, `(n_b, V, 3)` float64."""
        mean = dequantize(self.mean_q, self.mean_step)
        fields = dequantize(self.fields_q, self.field_step)
        out = []
        for b, q in enumerate(self.coefs_q):
            coefs = dequantize(q, self.coef_steps(b)[None, None, :])  # (n, 3, K)
            band = np.einsum("nck,kv->nvc", coefs, fields)
            if b == 0:
                band = band + mean[None]
            out.append(band)
        return out


def fit_basis(positions: np.ndarray, dec_like: Decomposition, max_components: int) -> BasisFit:
    """SVD of the centred `(3T, V)` trajectory matrix; coefficients lifted like `dec_like`."""
    t, v, _ = positions.shape
    mean = positions.mean(axis=0)
    m = (positions - mean[None]).transpose(2, 0, 1).reshape(3 * t, v)  # rows (c, t)
    if 3 * t <= v:
        evals, evecs = np.linalg.eigh(m @ m.T)
        order = np.argsort(evals)[::-1]
        u = evecs[:, order]
        scales = np.sqrt(np.maximum(evals[order], 0.0))
    else:
        evals, evecs = np.linalg.eigh(m.T @ m)
        order = np.argsort(evals)[::-1]
        w = evecs[:, order]
        scales = np.sqrt(np.maximum(evals[order], 0.0))
        u = (m @ w) / np.maximum(scales, 1e-300)[None, :]
    k = int(min(max_components, np.count_nonzero(scales > scales[0] * 1e-9) if len(scales) else 0))
    u, scales = u[:, :k], scales[:k]
    fields = (u.T @ m) if k else np.zeros((0, v))  # = scales * right singular vectors
    coefs = u.reshape(3, t, k).transpose(1, 0, 2)  # (T, 3, K)
    d = lift(coefs, dec_like.scheme, dec_like.levels)
    return BasisFit(mean, fields, scales, [d.lf, *d.details])


def quantize_basis(
    fit: BasisFit, gains: list[float], field_step: float, coef_ratio: float = 1.0
) -> QuantizedBasis:
    """Quantize a fit: trailing components whose field is all zero are dropped."""
    t = fit.coef_bands[0].shape[0]  # LF length; the mean's weight is the frame count
    frames = sum(b.shape[0] for b in fit.coef_bands)
    del t
    fields_q = quantize(fit.fields, field_step)
    alive = np.flatnonzero(np.any(fields_q != 0, axis=1))
    k = int(alive[-1]) + 1 if len(alive) else 0
    scales = fit.scales[:k].astype(np.float32)
    mean_step = field_step / np.sqrt(frames)
    coef_step = field_step * coef_ratio
    factors = [1.0 / float(np.sqrt(g)) for g in gains]
    qb = QuantizedBasis(
        mean_step=float(mean_step),
        field_step=float(field_step),
        coef_step=float(coef_step),
        scales=scales,
        mean_q=quantize(fit.mean, mean_step),
        fields_q=fields_q[:k],
        coefs_q=[],
        band_factors=factors,
    )
    coefs_q = [
        quantize(c[:, :, :k], qb.coef_steps(b)[None, None, :])
        for b, c in enumerate(fit.coef_bands)
    ]
    return QuantizedBasis(
        qb.mean_step, qb.field_step, qb.coef_step, scales, qb.mean_q, qb.fields_q, coefs_q,
        factors,
    )


def estimated_sse(fit: BasisFit, qb: QuantizedBasis, gains: list[float]) -> float:
    """Model of the basis alone's squared error (no reconstruction): dropped components,
    field and mean quantization errors (unit coefficient vectors), and coefficient errors
    weighted by the component scale and the lifting gains."""
    k = qb.components
    frames = sum(c.shape[0] for c in fit.coef_bands)
    total = float(np.sum(fit.scales[k:].astype(np.float64) ** 2))
    total += float(np.sum((fit.fields[:k] - dequantize(qb.fields_q, qb.field_step)) ** 2))
    total += frames * float(np.sum((fit.mean - dequantize(qb.mean_q, qb.mean_step)) ** 2))
    s2 = fit.scales[:k].astype(np.float64) ** 2
    for b, (c, q) in enumerate(zip(fit.coef_bands, qb.coefs_q, strict=True)):
        err = c[:, :, :k] - dequantize(q, qb.coef_steps(b)[None, None, :])
        total += gains[b] * float(np.einsum("tck,tck,k->", err, err, s2))
    return total


def chain_stencils(rows: int) -> Stencils:
    """Stencils for coefficient blocks: row k's context looks at row k-1; no prediction."""
    idx = np.arange(rows, dtype=np.int64)
    ptr = np.concatenate([[0, 0], np.arange(1, rows, dtype=np.int64)]) if rows else np.zeros(1)
    return Stencils(
        order=idx,
        rank=idx,
        layer_start=np.arange(rows + 1, dtype=np.int64),
        term_ptr=ptr.astype(np.int64)[: rows + 1],
        term_row=np.arange(rows - 1, dtype=np.int64) if rows > 1 else np.zeros(0, np.int64),
        term_weight=np.ones(max(rows - 1, 0), dtype=np.int64),
        divisor=np.zeros(rows, dtype=np.int64),
    )


def _coef_rows(q: np.ndarray) -> np.ndarray:
    """(n, 3, K) coefficients as K rows of 3n columns (frame-major, then coordinate)."""
    n, _, k = q.shape
    return q.transpose(2, 0, 1).reshape(k, 3 * n)


def write_coefs(qb: QuantizedBasis, band: int) -> bytes:
    """A chunk's coefficient section."""
    rows = _coef_rows(qb.coefs_q[band])
    payload = encode_residuals(rows, chain_stencils(len(rows)))
    return COEF_HEADER.pack(qb.band_factors[band], len(payload)) + payload


def read_coefs(
    data: bytes, pos: int, n: int, k: int, where: str, offset: int
) -> tuple[np.ndarray, float, int]:
    """Parse a coefficient section at `pos`: ((n, 3, K) indices, band factor, end position)."""
    if pos + COEF_HEADER.size > len(data):
        raise FormatError("basis coefficients truncated", chunk=where, offset=offset + pos)
    factor, length = COEF_HEADER.unpack_from(data, pos)
    pos += COEF_HEADER.size
    if not (np.isfinite(factor) and factor > 0) or pos + length > len(data):
        raise FormatError("bad basis coefficient section", chunk=where, offset=offset + pos)
    if 3 * n * k > (1 << 22) + (length << 16):
        raise FormatError("coefficient block too large for its payload", chunk=where, offset=pos)
    rows = decode_residuals(data[pos : pos + length], chain_stencils(k), 3 * n, where=where)
    q = rows.reshape(k, n, 3).transpose(1, 2, 0)
    return q, float(factor), pos + length


def write_basis(qb: QuantizedBasis, st: Stencils) -> bytes:
    """The LF chunk's basis section: header, scales, spatial block, LF coefficients."""
    spatial = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)[st.order]  # (V, 3 + K)
    payload = encode_residuals(to_residuals(spatial, st), st)
    return b"".join(
        [
            BASIS_HEADER.pack(qb.components, qb.mean_step, qb.field_step, qb.coef_step),
            qb.scales.astype("<f4").tobytes(),
            struct.pack("<I", len(payload)),
            payload,
            write_coefs(qb, 0),
        ]
    )


def read_basis(
    data: bytes, st: Stencils, n_lf: int, where: str, offset: int
) -> tuple[QuantizedBasis, int]:
    """Parse the LF chunk's basis section; returns the basis (LF coefficients only) and the
    position after it."""
    if len(data) < BASIS_HEADER.size:
        raise FormatError("basis header truncated", chunk=where, offset=offset)
    k, mean_step, field_step, coef_step = BASIS_HEADER.unpack_from(data, 0)
    steps = np.array([mean_step, field_step, coef_step])
    if k > MAX_COMPONENTS or not np.all(np.isfinite(steps) & (steps > 0)):
        raise FormatError("bad basis header", chunk=where, offset=offset)
    pos = BASIS_HEADER.size
    if pos + 4 * k + 4 > len(data):
        raise FormatError("basis scales truncated", chunk=where, offset=offset + pos)
    scales = np.frombuffer(data, "<f4", k, pos).astype(np.float32)
    if not np.all(np.isfinite(scales) & (scales > 0)):
        raise FormatError("bad basis scales", chunk=where, offset=offset + pos)
    pos += 4 * k
    (length,) = struct.unpack_from("<I", data, pos)
    pos += 4
    if pos + length > len(data):
        raise FormatError("basis fields truncated", chunk=where, offset=offset + pos)
    v = st.vertices
    if (3 + k) * v > (1 << 22) + (length << 16):
        raise FormatError("basis fields too large for their payload", chunk=where, offset=pos)
    resid = decode_residuals(data[pos : pos + length], st, 3 + k, where=where)
    rows = from_residuals(resid, st)
    spatial = np.empty_like(rows)
    spatial[st.order] = rows
    pos += length
    coefs, factor, pos = read_coefs(data, pos, n_lf, k, where, offset)
    qb = QuantizedBasis(
        mean_step=float(mean_step),
        field_step=float(field_step),
        coef_step=float(coef_step),
        scales=scales,
        mean_q=spatial[:, :3],
        fields_q=spatial[:, 3:].T.copy(),
        coefs_q=[coefs],
        band_factors=[factor],
    )
    return qb, pos


def with_band(qb: QuantizedBasis, coefs: np.ndarray, factor: float) -> QuantizedBasis:
    """`qb` with one more subband's coefficients."""
    return QuantizedBasis(
        qb.mean_step,
        qb.field_step,
        qb.coef_step,
        qb.scales,
        qb.mean_q,
        qb.fields_q,
        [*qb.coefs_q, coefs],
        [*qb.band_factors, factor],
    )
