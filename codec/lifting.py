"""Temporal lifting wavelet (Payan & Antonini) along axis 0 of `(T, ...)` arrays, and its inverse.

One level splits a signal of `n` samples into `ceil(n/2)` even samples (-> low-pass `s`) and
`floor(n/2)` odd samples (-> detail `d`):

    predict  d[i] = x[2i+1] - sum_k p_k (x[2i+2-2k] + x[2i+2k])      k = 1..K
    update   s[i] = x[2i]   + u (d[i-1] + d[i])

with `(p_k), u` set by the scheme `[2K, 2 if u else 0]`. The transform is not normalised: the
LF keeps the signal's units (a constant signal stays that constant), and `synthesis_gains`
gives the weight of each subband's quantization noise in the output MSE.

Boundaries use the whole-sample symmetric extension of each level's input
(`x[-k] = x[k]`, `x[n-1+k] = x[n-1-k]`, folded repeatedly for signals shorter than the filter),
which maps to whole/half-sample symmetric extensions of the polyphase arrays. Every `T >= 1`
and every level count works; levels are capped at `ceil(log2 T)`.

All trailing axes (typically `(V, 3)`) are processed at once; the maths is float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from codec.format import SCHEME_NAMES, Scheme

SchemeLike = Scheme | str | Sequence[int]
"""A scheme given as a `Scheme` member, a name ("4,2", "[4,2]") or a pair `(4, 2)`."""

_PREDICT: dict[Scheme, tuple[float, ...]] = {
    Scheme.S20: (1 / 2,),
    Scheme.S22: (1 / 2,),
    Scheme.S42: (9 / 16, -1 / 16),
    Scheme.S62: (150 / 256, -25 / 256, 3 / 256),
}
"""Predict weights on the 1st, 2nd, ... even neighbour on each side of an odd sample."""

_UPDATE: dict[Scheme, float] = {
    Scheme.S20: 0.0,
    Scheme.S22: 1 / 4,
    Scheme.S42: 1 / 4,
    Scheme.S62: 1 / 4,
}
"""Update weight on each of the two details next to an even sample (0: no update step)."""

_BY_PAIR: dict[tuple[int, int], Scheme] = {
    (int(a), int(b)): s for s, name in SCHEME_NAMES.items() for a, b in [name.split(",")]
}

_GAIN_BATCH_BYTES = 4 << 20
"""Memory cap for one batch of impulses pushed through `unlift` by `synthesis_gains`."""

_REP_MARGIN = 24
"""`synthesis_gains` works on a length of about `_REP_MARGIN * 2**L` frames when T is longer."""


def _valid_schemes() -> str:
    return ", ".join(f"'{n}'" for n in SCHEME_NAMES.values())


def parse_scheme(s: SchemeLike) -> Scheme:
    """Normalise a scheme given as a `Scheme`, a name ("4,2", "[4,2]", "(4, 2)") or a pair.

    Raises ValueError naming the bad value and the valid schemes.
    """
    if isinstance(s, Scheme):
        return s
    pair: tuple[int, int] | None = None
    if isinstance(s, str):
        text = s.strip().strip("[]()").replace(" ", "")
        parts = text.split(",")
        if len(parts) == 2 and all(p.isdigit() for p in parts):
            pair = (int(parts[0]), int(parts[1]))
    elif isinstance(s, Sequence) and len(s) == 2:
        a, b = s[0], s[1]
        if all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (a, b)):
            pair = (int(a), int(b))
    if pair is not None and pair in _BY_PAIR:
        return _BY_PAIR[pair]
    raise ValueError(
        f"unknown lifting scheme {s!r}; valid schemes are {_valid_schemes()} "
        "(as a string, an (n, m) pair or a codec.format.Scheme member)"
    )


def effective_levels(frames: int, levels: int) -> int:
    """Levels actually applied to `frames` samples: `min(levels, ceil(log2 frames))`.

    Each level maps n samples to ceil(n/2) LF samples; the cap is the number of halvings until
    one sample is left (T = 1 -> 0 levels).
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    return min(int(levels), (int(frames) - 1).bit_length())


def _level_lengths(frames: int, levels: int) -> list[int]:
    """Input length of each level, finest first, then the LF length: `L + 1` values."""
    out = [int(frames)]
    for _ in range(levels):
        out.append((out[-1] + 1) // 2)
    return out


def subband_lengths(frames: int, levels: int) -> tuple[int, list[int]]:
    """`(LF length, [detail lengths, coarsest first])` for `frames` samples and `levels` levels.

    `levels` is capped by `effective_levels`; the lengths always sum to `frames`.
    """
    lev = effective_levels(frames, levels)
    n = _level_lengths(frames, lev)
    return n[-1], [n[j] // 2 for j in range(lev - 1, -1, -1)]


@dataclass
class Decomposition:
    """Result of `lift`.

    lf: `(ceil(T / 2**levels), ...)` float64 low-pass frames (signal units).
    details: one `(len_j, ...)` float64 array per level, COARSEST FIRST: `details[0]` is the
    deepest level, `details[-1]` the finest with `floor(T/2)` frames.
    frames: T, the number of input frames. scheme: the lifting scheme. levels: the effective
    number of levels (`len(details)`).
    """

    lf: np.ndarray
    details: list[np.ndarray]
    frames: int
    scheme: Scheme
    levels: int


def _fold(pos: np.ndarray, n: int) -> np.ndarray:
    """Whole-sample symmetric fold of integer positions into `[0, n-1]` (n >= 2)."""
    period = 2 * (n - 1)
    m = np.mod(pos, period)
    return np.where(m > n - 1, period - m, m)


@lru_cache(maxsize=512)
def _predict_index(n: int, taps: int) -> np.ndarray:
    """Even-sample indices `e[j]`, `j = 1-taps .. n//2 - 1 + taps`, under symmetric extension."""
    j = np.arange(1 - taps, n // 2 + taps)
    idx = _fold(2 * j, n) // 2
    idx.flags.writeable = False
    return idx


@lru_cache(maxsize=512)
def _update_index(n: int) -> np.ndarray:
    """Detail indices `d[j]`, `j = -1 .. ceil(n/2) - 1`, under symmetric extension."""
    j = np.arange(-1, (n + 1) // 2)
    idx = (_fold(2 * j + 1, n) - 1) // 2
    idx.flags.writeable = False
    return idx


def _prediction(e: np.ndarray, n: int, weights: tuple[float, ...]) -> np.ndarray:
    """Prediction of the `n // 2` odd samples from the even samples `e` of an n-sample signal."""
    taps = len(weights)
    no = n // 2
    ep = np.take(e, _predict_index(n, taps), axis=0)
    out = np.zeros((no,) + e.shape[1:], dtype=np.float64)
    for k, w in enumerate(weights, start=1):
        out += w * (ep[taps - k : taps - k + no] + ep[taps - 1 + k : taps - 1 + k + no])
    return out


def _update(d: np.ndarray, n: int, weight: float) -> np.ndarray:
    """Update term `weight * (d[i-1] + d[i])` for the `ceil(n/2)` even samples."""
    dp = np.take(d, _update_index(n), axis=0)
    return weight * (dp[:-1] + dp[1:])


def _analysis_step(a: np.ndarray, scheme: Scheme) -> tuple[np.ndarray, np.ndarray]:
    """One level: `(n, ...)` -> (`(ceil(n/2), ...)` LF, `(floor(n/2), ...)` detail)."""
    n = a.shape[0]
    e, o = a[0::2], a[1::2]
    d = o - _prediction(e, n, _PREDICT[scheme])
    u = _UPDATE[scheme]
    s = e + _update(d, n, u) if u else e.copy()
    return s, d


def _synthesis_step(s: np.ndarray, d: np.ndarray, scheme: Scheme) -> np.ndarray:
    """Inverse of `_analysis_step`: LF and detail -> `(len(s) + len(d), ...)` signal."""
    n = s.shape[0] + d.shape[0]
    u = _UPDATE[scheme]
    e = s - _update(d, n, u) if u else s
    out = np.empty((n,) + s.shape[1:], dtype=np.float64)
    out[0::2] = e
    out[1::2] = d + _prediction(e, n, _PREDICT[scheme])
    return out


def lift(x: np.ndarray, scheme: SchemeLike, levels: int) -> Decomposition:
    """Temporal wavelet analysis of `x` `(T, ...)` along axis 0, in float64.

    `levels` is capped by `effective_levels(T, levels)`; the effective count is recorded.
    """
    sch = parse_scheme(scheme)
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 1 or a.shape[0] < 1:
        raise ValueError(f"x must have at least one frame along axis 0, got shape {a.shape}")
    frames = int(a.shape[0])
    lev = effective_levels(frames, levels)
    details: list[np.ndarray] = []
    for _ in range(lev):
        a, d = _analysis_step(a, sch)
        details.append(d)
    details.reverse()
    lf = a.copy() if lev == 0 else a
    return Decomposition(lf=lf, details=details, frames=frames, scheme=sch, levels=lev)


def _check(dec: Decomposition) -> None:
    lev = dec.levels
    if lev != effective_levels(dec.frames, lev) or len(dec.details) != lev:
        raise ValueError(
            f"decomposition of {dec.frames} frames cannot have {lev} levels "
            f"and {len(dec.details)} detail arrays"
        )
    lf_len, det_lens = subband_lengths(dec.frames, lev)
    tail = dec.lf.shape[1:]
    if dec.lf.shape[0] != lf_len:
        raise ValueError(f"LF has {dec.lf.shape[0]} frames, expected {lf_len}")
    for i, (d, m) in enumerate(zip(dec.details, det_lens, strict=True)):
        if d.shape != (m,) + tail:
            raise ValueError(f"details[{i}] has shape {d.shape}, expected {(m,) + tail}")


def unlift(dec: Decomposition, levels: int | None = None, full_rate: bool = False) -> np.ndarray:
    """Temporal wavelet synthesis, float64.

    levels=None: all levels, returns the `(T, ...)` signal.
    levels=k (0..dec.levels): applies only the k coarsest detail levels and returns the
    `(ceil(T / 2**(L-k)), ...)` LF signal of level L-k (what a decoder of a stream prefix shows).
    full_rate=True: returns all T frames, the missing finer details taken as zero.
    """
    _check(dec)
    lev = dec.levels
    k = lev if levels is None else int(levels)
    if not 0 <= k <= lev:
        raise ValueError(f"levels must be in 0..{lev} for this decomposition, got {levels}")
    sch = parse_scheme(dec.scheme)
    a = np.asarray(dec.lf, dtype=np.float64)
    for d in dec.details[:k]:
        a = _synthesis_step(a, np.asarray(d, dtype=np.float64), sch)
    if full_rate:
        for d in dec.details[k:]:
            a = _synthesis_step(a, np.zeros(d.shape, dtype=np.float64), sch)
    return a.copy() if a is dec.lf else a


def _impulse_spacings(scheme: Scheme, levels: int) -> list[int]:
    """Per subband (LF, details coarsest first), a coefficient spacing at which synthesis
    responses of impulses are disjoint.

    An impulse in the LF of level i reaches `2K-1` samples of that level's input on each side;
    one in a detail reaches `2K` (with update) or 0 (without). In frames that is times
    `2**(i-1)`, and each finer level adds `(2K-1) * 2**(i-1)`. Symmetric folding only brings a
    response closer, so the bound holds at the boundaries too.
    """
    k2 = 2 * len(_PREDICT[scheme]) - 1
    rd = k2 + 1 if _UPDATE[scheme] else 0
    spans = [2 * k2 * (2**levels - 1) // 2**levels + 1]  # LF: spacing 2**L, radius k2*(2**L-1)
    for j in range(levels, 0, -1):  # detail of level j: spacing 2**j
        radius = rd * 2 ** (j - 1) + k2 * (2 ** (j - 1) - 1)
        spans.append(2 * radius // 2**j + 1)
    return spans


def _subband_energies(frames: int, scheme: Scheme, levels: int) -> np.ndarray:
    """Per subband, the sum over its coefficients of the squared L2 norm of the synthesis
    response to a unit impulse there (exact: impulses packed so responses never overlap)."""
    lf_len, det_lens = subband_lengths(frames, levels)
    lens = [lf_len, *det_lens]
    # Columns: (subband, residue); a column holds impulses at residue, residue + P, ...
    spacing = _impulse_spacings(scheme, levels)
    columns = [
        (b, r) for b, (m, p) in enumerate(zip(lens, spacing, strict=True)) for r in range(min(m, p))
    ]
    batch = max(1, _GAIN_BATCH_BYTES // (8 * 4 * frames))
    energies = np.zeros(len(lens), dtype=np.float64)
    for start in range(0, len(columns), batch):
        cols = columns[start : start + batch]
        bands = [np.zeros((m, len(cols)), dtype=np.float64) for m in lens]
        for c, (b, r) in enumerate(cols):
            bands[b][r :: spacing[b], c] = 1.0
        dec = Decomposition(bands[0], bands[1:], frames, scheme, levels)
        col_energy = np.einsum("tc,tc->c", y := unlift(dec), y)
        np.add.at(energies, np.array([b for b, _ in cols]), col_energy)
    return energies


@lru_cache(maxsize=256)
def _gains(frames: int, scheme: Scheme, levels: int) -> tuple[float, ...]:
    lf_len, det_lens = subband_lengths(frames, levels)
    counts = np.array([lf_len, *det_lens], dtype=np.float64)
    step = 2**levels
    rep = _REP_MARGIN * step + frames % step
    if frames <= rep + step:
        energies = _subband_energies(frames, scheme, levels)
    else:
        # Same boundary structure (same T mod 2**L): adding 2**L frames only adds interior
        # coefficients, so the energy sums are affine in the coefficient count.
        e1 = _subband_energies(rep, scheme, levels)
        e2 = _subband_energies(rep + step, scheme, levels)
        l1, d1 = subband_lengths(rep, levels)
        l2, d2 = subband_lengths(rep + step, levels)
        n1 = np.array([l1, *d1], dtype=np.float64)
        n2 = np.array([l2, *d2], dtype=np.float64)
        energies = e1 + (counts - n1) * (e2 - e1) / (n2 - n1)
    return tuple(float(v) for v in energies / counts)


def synthesis_gains(frames: int, scheme: SchemeLike, levels: int) -> tuple[float, list[float]]:
    """Noise weights `(w_LF, [w_detail, coarsest first])` of each subband in the output MSE.

    White noise of variance `s_k**2` on every coefficient of subband k (length n_k) raises the
    MSE of `unlift` (mean over all T x ... samples) by `(n_k / T) * w_k * s_k**2`; `w_k` is the
    mean over the subband of the squared L2 norm of the synthesis response to a unit impulse.
    Exact; cost about `O(min(T, 24 * 2**L) * 12 * L)`, results cached. Levels are capped.
    """
    sch = parse_scheme(scheme)
    lev = effective_levels(frames, levels)
    if lev == 0:
        return 1.0, []
    g = _gains(int(frames), sch, lev)
    return g[0], list(g[1:])


__all__ = [
    "Decomposition",
    "SchemeLike",
    "effective_levels",
    "lift",
    "parse_scheme",
    "subband_lengths",
    "synthesis_gains",
    "unlift",
]
