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
The encoder's rate tools (`RateTools`, no format change) refine that: each component's field
step by its own D + lambda R choice (folded into the component's transmitted scale, which only
sets its coefficient steps), and the field indices chosen in prediction order with a dead zone
on their prediction residuals.
"""

from __future__ import annotations

import hashlib
import struct
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, Generic, TypeVar

import numpy as np

from codec.entropy import coded_bits, decode_residuals, encode_residuals
from codec.errors import FormatError
from codec.format import Predictor
from codec.jit import kernel
from codec.lifting import Decomposition, lift
from codec.prediction import (
    column_bits,
    column_residuals,
    dpcm_quantize,
    from_column_residuals,
    to_residuals,
)
from codec.quantization import dequantize, quantize
from codec.stencils import Stencils


def symmetric_eigh(gram: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (ascending) and eigenvectors of a symmetric matrix (LAPACK syevr: numpy's
    eigh is an order of magnitude slower on these sizes here)."""
    import scipy.linalg  # the encoder's only: decoding never loads scipy

    evals, evecs = scipy.linalg.eigh(gram, driver="evr")
    return np.asarray(evals), np.asarray(evecs)


_V = TypeVar("_V")


class ArrayMemo(Generic[_V]):
    """The last value computed from one input array (and a key), kept while that array lives:
    the bpvf searches of a layered segment (codec/segments.py) encode the same frames several
    times. A hit needs the same array object, the same key and the same contents (a digest,
    so that an array changed in place is not mistaken for the one remembered). The entry is
    one tuple, replaced whole (threads see an old entry or a new one, never a mix)."""

    def __init__(self) -> None:
        self._entry: tuple[weakref.ref[np.ndarray], bytes, Any, _V] | None = None

    @staticmethod
    def _digest_of(arr: np.ndarray) -> bytes:
        h = hashlib.sha256()  # SHA-NI: ~1.5 GB/s here
        h.update(repr((arr.shape, arr.dtype.str)).encode())
        h.update(np.ascontiguousarray(arr).reshape(-1).view(np.uint8).data)
        return h.digest()

    def _drop(self, ref: weakref.ref[np.ndarray]) -> None:
        entry = self._entry
        if entry is not None and entry[0] is ref:
            self._entry = None

    def get(self, arr: np.ndarray, key: Any) -> _V | None:
        entry = self._entry
        if entry is None or entry[0]() is not arr or entry[2] != key:
            return None
        return entry[3] if self._digest_of(arr) == entry[1] else None

    def put(self, arr: np.ndarray, key: Any, value: _V) -> None:
        try:
            ref = weakref.ref(arr, self._drop)
        except TypeError:  # not weakly referenceable: nothing kept
            self._entry = None
            return
        self._entry = (ref, self._digest_of(arr), key, value)


@dataclass
class RateTools:
    """The basis quantizer's encoder-only rate tools (no format change: any decoder reads
    what they choose). Off by default for now: on a 98-vertex test clip they make the size
    jitter with the KG target, which breaks the bpvf search's restart from a hint
    (tests/test_segments.py, codec/coder.py, not ours); `python -m benchmarks.bench_rate
    --rate-tools` measures them on (and each off alone, `off`, for its ablation table).

    rd_steps: each component's field step (and the mean's) scaled by the multiplier of
    STEP_GRID minimising D + lambda R (`_step_multipliers`); the multiplier goes into the
    component's transmitted scale, so its coefficient steps follow.
    dpcm: the fields quantized in prediction order, each prediction residual rounded with
    dead zone DPCM_DEADZONE (`codec.prediction.dpcm_quantize`)."""

    rd_steps: bool = False
    dpcm: bool = False

    @staticmethod
    def names() -> tuple[str, ...]:
        return ("rd_steps", "dpcm")

    @contextmanager
    def off(self, name: str) -> Iterator[None]:
        """Switch tool `name` off inside the block (single-threaded benchmarks only)."""
        with self.using(**{name: False}):
            yield

    @contextmanager
    def using(self, **flags: bool) -> Iterator[None]:
        """Set the named tools inside the block (single-threaded benchmarks and tests)."""
        for name in flags:
            if name not in self.names():
                raise ValueError(f"unknown rate tool {name!r}; known: {', '.join(self.names())}")
        was = {name: getattr(self, name) for name in flags}
        for name, value in flags.items():
            setattr(self, name, value)
        try:
            yield
        finally:
            for name, value in was.items():
                setattr(self, name, value)


RATE_TOOLS = RateTools()
"""The process's rate tools (all off: the default encoder, see RateTools)."""

DPCM_DEADZONE = 0.1
"""Dead zone of the fields' prediction residuals (rate tool `dpcm`). Measured at KG 0.1 % on
horse-collapse / walking-cat: 0.05 / 0.1 / 0.15 / 0.2 / 0.3 gave -1.7 / -2.2 / -2.0 / -1.2 /
+1.1 % and -0.7 / -0.7 / +0.2 / +1.3 / +4.8 % of the stream (benchmarks/README_rate.md)."""

MAX_COMPONENTS = 1024
"""Largest number of basis components a stream may carry."""

BASIS_HEADER = struct.Struct("<IB3x3d")
"""K, flags (0), mean, field and coefficient steps."""

COEF_HEADER = struct.Struct("<dI")
"""band factor 1 / sqrt(w_b), coefficient payload length."""


@dataclass(frozen=True)
class BasisFit:
    """The unquantized trajectory basis of an animation."""

    mean: np.ndarray  # (V, 3)
    positions: np.ndarray  # (T, V, 3) float64, the input (a reference, not a copy)
    fields: np.ndarray  # (K, V): singular value times right singular vector
    scales: np.ndarray  # (K,) singular values
    like: Decomposition  # scheme, levels and frame count of the stream (arrays unused)
    open_coefs: list[np.ndarray]  # per subband (n_b, 3, K + 1): lifted open-loop coefficients
    dropped_energy: float = 0.0  # energy of the components left out of `fields`
    mean_factor: float = 1.0  # the mean's step is field_step * mean_factor / sqrt(T)
    predictors: np.ndarray | None = None  # (K,) the fields' predictors for `dpcm` (rd_fit's)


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
        """(K + 1,) dequantization steps of subband `band`'s coefficients (the last: the
        translation, whose field is 1 everywhere: scale sqrt(V))."""
        scales = np.append(self.scales.astype(np.float64), np.sqrt(self.mean_q.shape[0]))
        return (self.coef_step * self.band_factors[band]) / scales

    def all_fields(self) -> np.ndarray:
        """`(K + 1, V)` decoded fields, the translation field of ones last."""
        fields = dequantize(self.fields_q, self.field_step)
        return np.concatenate([fields, np.ones((1, self.mean_q.shape[0]))])

    def mean(self) -> np.ndarray:
        """`(V, 3)` decoded mean shape."""
        return dequantize(self.mean_q, self.mean_step)

    def coefficient_bands(self) -> list[np.ndarray]:
        """Decoded coefficients of every subband, `(n_b, 3, K + 1)` float64 (the translation
        component last)."""
        return [
            dequantize(q, self.coef_steps(b)[None, None, :]) for b, q in enumerate(self.coefs_q)
        ]

    def bands(self) -> list[np.ndarray]:
        """The basis approximation of every subband, `(n_b, V, 3)` float64."""
        mean = dequantize(self.mean_q, self.mean_step)
        fields = self.all_fields()
        out = []
        for b, q in enumerate(self.coefs_q):
            coefs = dequantize(q, self.coef_steps(b)[None, None, :])  # (n, 3, K)
            n = coefs.shape[0]
            band = (coefs.reshape(n * 3, -1) @ fields).reshape(n, 3, -1).transpose(0, 2, 1)
            if b == 0:
                band = band + mean[None]
            out.append(band)
        return out


def fit_basis(positions: np.ndarray, dec_like: Decomposition, max_components: int) -> BasisFit:
    """SVD of the centred `(3T, V)` trajectory matrix; coefficients lifted like `dec_like`.

    Working memory: the `(3T, V)` float64 matrix and the `(K, V)` fields (no other full-size
    temporaries: the centring runs frame by frame and coordinate by coordinate)."""
    t, v, _ = positions.shape
    centroid = positions.mean(axis=1, keepdims=True)  # (T, 1, 3) each frame's centroid
    # mean shape of the centred frames: the same sums, in the same order, as
    # (positions - centroid).mean(axis=0), without that (T, V, 3) array
    acc = positions[0] - centroid[0]
    for i in range(1, t):
        acc += positions[i] - centroid[i]
    mean = acc / t
    rows = np.empty((3, t, v))  # rows (c, t)
    for c in range(3):
        np.subtract(positions[:, :, c], centroid[:, :, c], out=rows[c])
        rows[c] -= mean[None, :, c]
    m = rows.reshape(3 * t, v)
    del rows
    if 3 * t <= v:
        evals, evecs = symmetric_eigh(m @ m.T)
        order = np.argsort(evals)[::-1]
        u = evecs[:, order]
        scales = np.sqrt(np.maximum(evals[order], 0.0))
    else:
        evals, evecs = symmetric_eigh(m.T @ m)
        order = np.argsort(evals)[::-1]
        w = evecs[:, order]
        scales = np.sqrt(np.maximum(evals[order], 0.0))
        u = (m @ w) / np.maximum(scales, 1e-300)[None, :]
    k = int(min(max_components, np.count_nonzero(scales > scales[0] * 1e-9) if len(scales) else 0))
    u, scales = u[:, :k], scales[:k]
    fields = (u.T @ m) if k else np.zeros((0, v))  # = scales * right singular vectors
    del m
    shift = (positions.mean(axis=1) - mean.mean(axis=0))[:, :, None]  # (T, 3, 1) translation
    coefs = np.concatenate([u.reshape(3, t, k).transpose(1, 0, 2), shift], axis=2)
    d = lift(coefs, dec_like.scheme, dec_like.levels)
    return BasisFit(mean, positions, fields, scales, dec_like, [d.lf, *d.details])


def truncate_fit(fit: BasisFit, k: int) -> BasisFit:
    """The fit with its first k components only (the translation is kept)."""
    keep = [*range(k), fit.fields.shape[0]]
    return replace(
        fit,
        fields=fit.fields[:k],
        predictors=None if fit.predictors is None else fit.predictors[:k],
        scales=fit.scales[:k],
        open_coefs=[c[:, :, keep] for c in fit.open_coefs],
        dropped_energy=fit.dropped_energy + float(np.sum(fit.scales[k:].astype(np.float64) ** 2)),
    )


def estimated_sse(fit: BasisFit, gains: list[float], field_step: float) -> float:
    """A cheap model of the basis alone's squared error at `field_step` (open-loop
    coefficients, cross terms neglected): dropped components, field, mean and coefficient
    quantization errors, the latter weighted by the component scale and the lifting gains."""
    t = fit.like.frames
    v = fit.fields.shape[1]
    mean_step = field_step * fit.mean_factor / np.sqrt(t)
    one = np.ones(1)
    total = fit.dropped_energy
    total += _rounding_energy(fit.fields.reshape(-1, 1), one * field_step, one)
    total += t * _rounding_energy(fit.mean.reshape(-1, 1), one * mean_step, one)
    weight = np.append(fit.scales.astype(np.float64) ** 2, float(v))
    steps = field_step / np.sqrt(weight)
    for b, c in enumerate(fit.open_coefs):
        step_b = steps / np.sqrt(gains[b])
        total += gains[b] * _rounding_energy(c.reshape(-1, c.shape[-1]), step_b, weight)
    return total


@kernel
def _rounding_kernel(x: np.ndarray, steps: np.ndarray, weight: np.ndarray) -> float:
    total = 0.0
    for i in range(x.shape[0]):
        for k in range(x.shape[1]):
            a = abs(x[i, k])
            d = a - np.floor(a / steps[k] + 0.5) * steps[k]
            total += weight[k] * d * d
    return total


def _rounding_energy(x: np.ndarray, steps: np.ndarray, weight: np.ndarray) -> float:
    """sum_i,k weight[k] (x[i,k] - step[k] * q[i,k])^2 for `(N, K)` x, with q the indices
    `quantize` gives (no index array is built: the basis step search calls this often)."""
    return float(
        _rounding_kernel(
            np.ascontiguousarray(x, dtype=np.float64),
            np.ascontiguousarray(steps, dtype=np.float64),
            np.ascontiguousarray(weight, dtype=np.float64),
        )
    )


def _closed_loop(fit: BasisFit, mean_hat: np.ndarray, fields_hat: np.ndarray) -> np.ndarray:
    """Coefficients `(3T, K + 1)` best fitting the positions given the decoded mean and the
    fields `(K + 1, V)` (the last one the translation field of ones)."""
    t, v, _ = fit.positions.shape
    # (3T, V), rows (c, t): positions - mean + (mean - mean_hat), built in place
    rows = np.empty((3, t, v))
    for c in range(3):
        np.subtract(fit.positions[:, :, c], fit.mean[None, :, c], out=rows[c])
        rows[c] += (fit.mean - mean_hat)[None, :, c]
    m = rows.reshape(3 * t, v)
    del rows
    gram = fields_hat @ fields_hat.T
    rhs = m @ fields_hat.T
    try:
        return np.asarray(np.linalg.solve(gram, rhs.T).T)
    except np.linalg.LinAlgError:  # coarse steps made two fields dependent
        return np.asarray(np.linalg.lstsq(gram, rhs.T, rcond=None)[0].T)


def quantize_basis(
    fit: BasisFit, gains: list[float], field_step: float, coef_ratio: float = 1.0,
    stencils: Stencils | None = None,
) -> QuantizedBasis:
    """Quantize a fit: trailing components whose field is all zero are dropped; the
    coefficients are refitted to the decoded mean and fields (closed loop) before lifting."""
    t = fit.like.frames
    mean_step = field_step * fit.mean_factor / np.sqrt(t)
    fields = fit.fields
    fields_q = quantize(fields, field_step)
    alive = np.flatnonzero(np.any(fields_q != 0, axis=1))
    k = int(alive[-1]) + 1 if len(alive) else 0
    fields_q = fields_q[:k]
    scales = fit.scales[:k].astype(np.float32)
    mean_q = quantize(fit.mean, mean_step)
    if stencils is not None and RATE_TOOLS.dpcm and k:
        fields_q = _dpcm_fields(fields, mean_q, fields_q, field_step, stencils, fit.predictors)
    v = fit.positions.shape[1]
    fields_all = np.concatenate([dequantize(fields_q, field_step), np.ones((1, v))])
    coefs = _closed_loop(fit, dequantize(mean_q, mean_step), fields_all)
    lifted = lift(coefs.reshape(3, t, k + 1).transpose(1, 0, 2), fit.like.scheme, fit.like.levels)
    qb = QuantizedBasis(
        mean_step=float(mean_step),
        field_step=float(field_step),
        coef_step=float(field_step * coef_ratio),
        scales=scales,
        mean_q=mean_q,
        fields_q=fields_q,
        coefs_q=[],
        band_factors=[1.0 / float(np.sqrt(g)) for g in gains],
    )
    coefs_q = [
        quantize(c, qb.coef_steps(b)[None, None, :])
        for b, c in enumerate([lifted.lf, *lifted.details])
    ]
    return replace(qb, coefs_q=coefs_q)


STEP_GRID = np.array([0.8, 0.9, 1.0, 1.12, 1.26, 1.41, 1.6, 1.8, 2.0])
"""Step multipliers the rate tool `rd_steps` chooses from (at high rate 1 is the optimum)."""


def rd_fit(fit: BasisFit, field_step: float, st: Stencils) -> BasisFit:
    """Rate tool `rd_steps`: the fit with each component's field step (and the mean's)
    scaled by its multiplier of STEP_GRID at a field step near `field_step` (a model's guess
    of the final one: fixed multipliers keep the error smooth in the step the searches
    bisect). Component k's field is divided by m_k and its scale too (the coefficients,
    refitted in closed loop, grow by m_k; a decoder sees one more basis). Unchanged when the
    tool is off or there are no components."""
    if not RATE_TOOLS.rd_steps or not len(fit.scales):
        return fit
    mean_step = field_step * fit.mean_factor / np.sqrt(fit.like.frames)
    mult, m_mean = _step_multipliers(fit, field_step, mean_step, st)
    keep = np.append(mult, 1.0)  # the translation's coefficients are unchanged
    fields = fit.fields / mult[:, None]
    # the predictors `dpcm` keeps, chosen once here (not at every step the search tries)
    _, predictors = column_residuals(quantize(fields.T[st.order], field_step), st)
    return replace(
        fit,
        fields=fields,
        scales=(fit.scales / mult).astype(fit.scales.dtype),
        open_coefs=[c * keep[None, None, :] for c in fit.open_coefs],
        mean_factor=fit.mean_factor * m_mean,
        predictors=predictors,
    )


def _step_multipliers(
    fit: BasisFit, field_step: float, mean_step: float, st: Stencils
) -> tuple[np.ndarray, float]:
    """`(K,)` field step multipliers and the mean's, each minimising D + lambda R on its own
    (R: order-0 bits of the parallelogram residuals, D: output error energy), lambda the
    high-rate slope 2 ln2 step^2 / 12 of the plain step."""
    lam = 2.0 * np.log(2.0) * field_step**2 / 12.0
    t = fit.like.frames
    x = np.concatenate([fit.mean, fit.fields.T], axis=1)[st.order]  # (V, 3 + K)
    base = np.concatenate([np.full(3, mean_step), np.full(fit.fields.shape[0], field_step)])
    weight = np.concatenate([np.full(3, float(t)), np.ones(fit.fields.shape[0])])
    cost = np.empty((len(STEP_GRID), x.shape[1]))
    for i, m in enumerate(STEP_GRID):
        step = base * m
        q = quantize(x, step[None, :])
        d = weight * ((x - q * step[None, :]) ** 2).sum(axis=0)
        r = column_bits(to_residuals(q, st))
        cost[i] = d + lam * r
    best = STEP_GRID[np.argmin(cost, axis=0)]
    mean_cost = cost[:, :3].sum(axis=1)
    m_mean = float(STEP_GRID[int(np.argmin(mean_cost))])
    return best[3:].astype(np.float64), m_mean


def _dpcm_fields(
    fields: np.ndarray, mean_q: np.ndarray, fields_q: np.ndarray, field_step: float,
    st: Stencils, chosen: np.ndarray | None = None,
) -> np.ndarray:
    """`(K, V)` field indices re-chosen in prediction order (rate tool `dpcm`): each column
    keeps the predictor `chosen` gives it (rd_fit's), else the one `column_residuals` picks
    for its plainly rounded indices, and its residuals are rounded with dead zone
    DPCM_DEADZONE."""
    k = fields_q.shape[0]
    if chosen is not None and len(chosen) >= k:
        predictors = chosen[:k]
    else:
        _, predictors = column_residuals(fields_q.T[st.order], st)
    x = (fields[:k].T / field_step)[st.order]
    out = dpcm_quantize(x, st, predictors, DPCM_DEADZONE)
    spatial = np.empty_like(out)
    spatial[st.order] = out
    return spatial.T.copy()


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
        mean_ptr=np.zeros(rows + 1, dtype=np.int64),
        mean_row=np.zeros(0, dtype=np.int64),
        mean_div=np.zeros(rows, dtype=np.int64),
    )


def _coef_rows(q: np.ndarray) -> np.ndarray:
    """(n, 3, K) coefficients as K rows of 3n columns (frame-major, then coordinate)."""
    n, _, k = q.shape
    return q.transpose(2, 0, 1).reshape(k, 3 * n)


COEF_MAGNITUDE_BITS = 46
"""Coefficient indices stay below 2^46 (checked by the quantizer's range limit)."""


def split_magnitudes(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exp-Golomb-like split of integers: the signed class `c = sign(r) (1 + floor(log2|r|))`
    (0 for r = 0), the mantissa `|r| - 2^(|c|-1)` and its width `|c| - 1` in bits."""
    mag = np.abs(values)
    cls = np.zeros_like(values)
    nz = mag > 0
    cls[nz] = np.floor(np.log2(mag[nz])).astype(np.int64) + 1
    # float log2 can be off by one at powers of two: fix exactly with integers
    low = np.where(nz, np.left_shift(1, np.maximum(cls - 1, 0)), 0)
    cls = np.where(nz & (low > mag), cls - 1, cls)
    cls = np.where(nz & (np.left_shift(1, np.maximum(cls, 0)) <= mag), cls + 1, cls)
    width = np.maximum(cls - 1, 0)
    mant = np.where(nz, mag - np.left_shift(1, width), 0)
    return np.sign(values) * cls, mant, width


def pack_bits(values: np.ndarray, widths: np.ndarray) -> bytes:
    """Each value's `width` low bits, most significant first, packed MSB-first into bytes."""
    total = int(widths.sum())
    if total == 0:
        return b""
    owner = np.repeat(np.arange(len(values)), widths)
    start = np.cumsum(widths) - widths
    shift = widths[owner] - 1 - (np.arange(total) - start[owner])
    bits = (values[owner] >> shift) & 1
    return np.packbits(bits.astype(np.uint8)).tobytes()


def unpack_bits(data: bytes, widths: np.ndarray, where: str) -> np.ndarray:
    """Inverse of `pack_bits`; the data must be exactly the bytes the widths need."""
    total = int(widths.sum())
    if len(data) != (total + 7) // 8:
        raise FormatError(f"mantissa bits: {len(data)} bytes for {total} bits in {where}")
    if total == 0:
        return np.zeros(len(widths), dtype=np.int64)
    bits = np.unpackbits(np.frombuffer(data, np.uint8))
    if bits[total:].any():
        raise FormatError(f"nonzero mantissa padding in {where}")
    owner = np.repeat(np.arange(len(widths)), widths)
    start = np.cumsum(widths) - widths
    shift = widths[owner] - 1 - (np.arange(total) - start[owner])
    out = np.zeros(len(widths), dtype=np.int64)
    np.add.at(out, owner, bits[:total].astype(np.int64) << shift)
    return out


def coefs_bits(qb: QuantizedBasis, band: int) -> float:
    """Estimated size (bits) of `write_coefs(qb, band)` (ideal code lengths, for searches)."""
    rows = _coef_rows(qb.coefs_q[band])
    cls, _, width = split_magnitudes(rows)
    coded = coded_bits([cls], chain_stencils(len(rows)))[0]
    return 8.0 * (COEF_HEADER.size + 4) + coded + float(width.sum())


def write_coefs(qb: QuantizedBasis, band: int) -> bytes:
    """A chunk's coefficient section: magnitude classes range-coded, mantissas as raw bits."""
    return write_coef_section(qb.coefs_q[band], qb.band_factors[band])


def write_coef_section(q: np.ndarray, factor: float) -> bytes:
    """The coefficient section (docs/format.md 6.6) of `(n, 3, rows)` indices: one row per
    component (chain stencils), band factor `factor`."""
    rows = _coef_rows(q)
    cls, mant, width = split_magnitudes(rows)
    payload = encode_residuals(cls, chain_stencils(len(rows)))
    raw = pack_bits(mant.ravel(), width.ravel())
    return COEF_HEADER.pack(factor, len(payload)) + payload + struct.pack("<I", len(raw)) + raw


def read_coefs(
    data: bytes, pos: int, n: int, k: int, where: str, offset: int
) -> tuple[np.ndarray, float, int]:
    """Parse a coefficient section at `pos`: ((n, 3, K) indices, band factor, end position)."""
    if pos + COEF_HEADER.size > len(data):
        raise FormatError("basis coefficients truncated", chunk=where, offset=offset + pos)
    factor, length = COEF_HEADER.unpack_from(data, pos)
    pos += COEF_HEADER.size
    if not (np.isfinite(factor) and factor > 0) or pos + length + 4 > len(data):
        raise FormatError("bad basis coefficient section", chunk=where, offset=offset + pos)
    if 3 * n * k > (1 << 22) + (length << 16):
        raise FormatError("coefficient block too large for its payload", chunk=where, offset=pos)
    cls = decode_residuals(data[pos : pos + length], chain_stencils(k), 3 * n, where=where)
    pos += length
    if np.abs(cls).max(initial=0) > COEF_MAGNITUDE_BITS:
        raise FormatError("coefficient magnitude class out of range", chunk=where, offset=pos)
    (n_raw,) = struct.unpack_from("<I", data, pos)
    pos += 4
    if pos + n_raw > len(data):
        raise FormatError("coefficient mantissas truncated", chunk=where, offset=offset + pos)
    width = np.maximum(np.abs(cls) - 1, 0).ravel()
    mant = unpack_bits(data[pos : pos + n_raw], width, where).reshape(cls.shape)
    mag = np.where(cls != 0, np.left_shift(1, width.reshape(cls.shape)) + mant, 0)
    rows = np.sign(cls) * mag
    q = rows.reshape(k, n, 3).transpose(1, 2, 0)
    return q, float(factor), pos + n_raw


def _spatial_block(qb: QuantizedBasis, st: Stencils) -> tuple[np.ndarray, np.ndarray]:
    """The basis section's `(V, 3 + K)` spatial residuals and per-column predictors."""
    spatial = np.concatenate([qb.mean_q, qb.fields_q.T], axis=1)[st.order]  # (V, 3 + K)
    return column_residuals(spatial, st)


def basis_bits(qb: QuantizedBasis, st: Stencils) -> float:
    """Estimated size (bits) of `write_basis(qb, st)` (ideal code lengths, for searches)."""
    resid, predictors = _spatial_block(qb, st)
    fixed = BASIS_HEADER.size + 4 * len(qb.scales) + len(predictors) + 4
    return 8.0 * fixed + coded_bits([resid], st)[0] + coefs_bits(qb, 0)


def write_basis(qb: QuantizedBasis, st: Stencils) -> bytes:
    """The LF chunk's basis section: header, scales, spatial block, LF coefficients."""
    resid, predictors = _spatial_block(qb, st)
    payload = encode_residuals(resid, st)
    return b"".join(
        [
            BASIS_HEADER.pack(qb.components, 0, qb.mean_step, qb.field_step, qb.coef_step),
            qb.scales.astype("<f4").tobytes(),
            predictors.astype(np.uint8).tobytes(),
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
    k, flags, mean_step, field_step, coef_step = BASIS_HEADER.unpack_from(data, 0)
    steps = np.array([mean_step, field_step, coef_step])
    if k > MAX_COMPONENTS or flags or not np.all(np.isfinite(steps) & (steps > 0)):
        raise FormatError("bad basis header", chunk=where, offset=offset)
    pos = BASIS_HEADER.size
    if pos + 4 * k + 4 > len(data):
        raise FormatError("basis scales truncated", chunk=where, offset=offset + pos)
    scales = np.frombuffer(data, "<f4", k, pos).astype(np.float32)
    if not np.all(np.isfinite(scales) & (scales > 0)):
        raise FormatError("bad basis scales", chunk=where, offset=offset + pos)
    pos += 4 * k
    if pos + 3 + k + 4 > len(data):
        raise FormatError("basis predictors truncated", chunk=where, offset=offset + pos)
    predictors = np.frombuffer(data, np.uint8, 3 + k, pos).astype(np.int64)
    if int(predictors.max(initial=0)) > Predictor.MEAN:
        raise FormatError("unknown basis predictor", chunk=where, offset=offset + pos)
    pos += 3 + k
    (length,) = struct.unpack_from("<I", data, pos)
    pos += 4
    if pos + length > len(data):
        raise FormatError("basis fields truncated", chunk=where, offset=offset + pos)
    v = st.vertices
    if (3 + k) * v > (1 << 22) + (length << 16):
        raise FormatError("basis fields too large for their payload", chunk=where, offset=pos)
    resid = decode_residuals(data[pos : pos + length], st, 3 + k, where=where)
    rows = from_column_residuals(resid, st, predictors)
    spatial = np.empty_like(rows)
    spatial[st.order] = rows
    pos += length
    coefs, factor, pos = read_coefs(data, pos, n_lf, k + 1, where, offset)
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
