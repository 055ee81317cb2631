"""Encode an animation to a `.mwv` stream (and, re-exported, decode one).

Pipeline: temporal lifting (codec/lifting.py) -> per-subband representation and quantizer steps
(codec/allocation.py) -> quantization -> spatial prediction of the indices
(codec/prediction.py) -> context-adaptive range coding (codec/entropy.py) -> chunks
(codec/container.py). Connectivity is coded once (codec/connectivity.py).

Modules: codec/assembly.py (prepared input, stream assembly), codec/band.py (band payloads),
codec/rate.py (the plain stream's rate searches), codec/basis_policy.py (the trajectory basis
stream), codec/decoder.py (decode), codec/blas.py (one BLAS thread while encoding). This
module holds the policy: the kg mode's search over the basis and plain streams, and the bpvf
mode's search for the KG target whose stream has the size asked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from codec.allocation import RateDistortionModel
from codec.animation import Animation
from codec.assembly import Prepared, Progress, assemble, plans_error, prepare
from codec.band import BAND_HEADER, BAND_PREDICTOR_MASK, band_rows
from codec.basis import BasisFit
from codec.basis_policy import BASIS_K_FACTORS, fit_of, pure_basis_found, pure_basis_measured
from codec.blas import single_threaded_blas
from codec.container import read_stream_info
from codec.decoder import decode, mesh_of
from codec.errors import InputError
from codec.rate import encode_kg_measured, fit_kg, loosen_to_max_error, max_error_plans

__all__ = [
    "BAND_HEADER",
    "BAND_PREDICTOR_MASK",
    "DEFAULT_EFFORT",
    "DEFAULT_KG",
    "EFFORTS",
    "Progress",
    "RateUnreachable",
    "SearchHint",
    "decode",
    "encode",
    "encode_searched",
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


PLAIN_MODEL_SLACK = 1.05
"""A bpvf search does not code a plain stream whose model size exceeds this times the size
asked (measured: the model is 5-45 % below the coded size, never above)."""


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
    search_hint: SearchHint | None = None,
) -> bytes:
    """Compress `anim` (positions `(T, V, 3)`) to a `.mwv` stream.

    bpvf: target size in bits per vertex per frame, everything counted: the kg mode's stream
    for the KG target whose stream has that size (at most BPVF_TOLERANCE = 0.4 % larger, and
    usually within it below), so at any size the bpvf mode reaches the kg mode's error. A
    size below the coarsest stream (headers, connectivity, mean shape) raises ValueError
    naming the smallest; one above the finest (float32 precision) gives the finest, smaller.
    kg: the fewest bits whose KG error (percent) is <= kg; any positive value (above ~100 %
    the stream hardly shrinks further). max_error: an absolute bound on every coordinate's
    reconstruction error (in position units). At most one; none means kg = DEFAULT_KG.
    levels: 0..24 (docs/format.md 3); a T-frame animation applies at most ceil(log2 T)
    (the stream header says how many). spatial=False is the seed paper's i.i.d. subband
    coding.
    effort (`EFFORTS`, for kg and bpvf): how much of the encoder's search to run. "fast" codes the
    trajectory basis at one component count (the plain wavelet stream only when there is no
    basis, or for small inputs, `FAST_SMALL_INPUT`); "medium" also codes the plain stream
    when the rate model says it may be smaller; "slow" tries three component counts and the
    plain stream more often. Measured on the six real sequences at KG 0.1 / 0.3 %: "medium"
    is 0-0.6 % smaller than "fast" (one sequence of six) for 1.7-2.8x the time, "slow" within
    0.1 % of "medium" for 1.4-2.3x more.

    search_hint (bpvf only): where a bpvf search on similar frames ended (`encode_searched`),
    tried first: segments of one animation (codec/segments.py) search from the first's.

    The bytes depend only on the input and the arguments: BLAS runs on one thread meanwhile
    (codec/blas.py), whatever the process's thread settings.
    """
    return encode_searched(
        anim,
        bpvf=bpvf,
        kg=kg,
        max_error=max_error,
        scheme=scheme,
        levels=levels,
        spatial=spatial,
        effort=effort,
        progress=progress,
        search_hint=search_hint,
    )[0]


@dataclass(frozen=True)
class SearchHint:
    """Where a bpvf search ended: the KG targets (percent) of the stream it kept and of its
    nearest finer neighbour tried (too big), if any; `short`: the stream kept is more than
    BPVF_SHORT below the size asked (no kg-mode stream up to that size has a smaller error,
    e.g. above the finest trajectory-basis stream the plain one is far bigger); `basis`: the
    stream kept is a trajectory-basis stream."""

    kg_targets: tuple[float, ...]
    short: bool = False
    basis: bool = False


def encode_searched(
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
    search_hint: SearchHint | None = None,
) -> tuple[bytes, SearchHint | None]:
    """`encode`, and with bpvf where its search ended (None for the other targets)."""
    with single_threaded_blas():
        return _encode(
            anim, bpvf, kg, max_error, scheme, levels, spatial, effort, progress, search_hint
        )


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
    hint: SearchHint | None,
) -> tuple[bytes, SearchHint | None]:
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
        return assemble(prep, plans, progress), None
    if prep.extent <= 0:
        raise InputError("the animation has no extent (all vertices coincide)")
    # a bpvf search keeps the fit and basis streams for its input: codec/segments.py may
    # search a layered segment again (the layers' extra bytes off its share)
    search = _KgSearch(prep, spatial, effort, keep=bpvf is not None)
    ended: SearchHint | None = None
    if kg is not None:
        best = search.stream(kg, progress)
    else:
        assert bpvf is not None
        best, ended = _bpvf_stream(search, bpvf, progress, hint)
    if progress is not None:
        progress(1.0)
    return best, ended


class RateUnreachable(ValueError):
    """A bpvf target below the smallest stream of the animation (headers, connectivity and
    the mean shape at the coarsest steps). Carries the numbers, so that a caller coding parts
    of an animation (codec/segments.py) can restate them for the whole."""

    def __init__(
        self,
        bpvf: float,
        smallest_bytes: int,
        vertex_frames: int,
        connectivity: int,
        estimated: bool = False,
    ):
        self.bpvf = bpvf
        self.smallest_bytes = smallest_bytes
        self.vertex_frames = vertex_frames
        self.smallest_bpvf = smallest_bytes * 8.0 / vertex_frames
        self.connectivity_bytes = connectivity
        self.estimated = estimated
        about = "about " if estimated else ""
        super().__init__(
            f"bpvf {bpvf:g} is below the smallest stream of this animation, "
            f"{about}{self.smallest_bpvf:.4g} bpvf ({about}{smallest_bytes} bytes, of which "
            f"{connectivity} are the connectivity)"
        )

    def __reduce__(self) -> tuple[Any, ...]:  # picklable (segments encoded in worker processes)
        return (
            type(self),
            (
                self.bpvf,
                self.smallest_bytes,
                self.vertex_frames,
                self.connectivity_bytes,
                self.estimated,
            ),
        )


_UNSET: Any = object()


@dataclass
class _KgSearch:
    """The kg mode's search on one prepared input: the trajectory basis (pure, at the
    component counts of `effort`) and the plain wavelet stream, the smaller meeting the
    target kept. The basis fit and the rate model do not depend on the target: they are
    computed once, for all the targets a bpvf search tries."""

    prep: Prepared
    spatial: bool
    effort: str
    keep: bool = False  # remember the fit and basis streams for this input (fit_of)
    _fit: Any = _UNSET
    _model: RateDistortionModel | None = None
    skipped_bytes: float = 0.0  # the model size of the plain stream `measured` last skipped
    _found: Any = None  # keep: the basis streams remembered for this input (pure_basis_found)

    def fit(self) -> BasisFit | None:
        if self._fit is _UNSET:
            self._fit = fit_of(self.prep, self.keep) if self.spatial else None
        return cast("BasisFit | None", self._fit)

    def model(self) -> RateDistortionModel:
        if self._model is None:
            prep = self.prep
            self._model = RateDistortionModel(
                prep.bands, prep.gains, prep.stencils, allow_basis=self.spatial
            )
        return self._model

    def stream(self, kg: float, progress: Progress | None = None) -> bytes:
        """The kg mode's stream: the smallest found whose KG error is <= kg (percent)."""
        return self.measured(kg, progress)[0]

    def measured(
        self,
        kg: float,
        progress: Progress | None = None,
        cap: float | None = None,
        with_plain: bool = True,
    ) -> tuple[bytes, float]:
        """`stream`'s bytes and their exact KG error (percent), as decoding them gives it
        (measured by the searches on the plans: no decode). cap (bytes): a plain wavelet
        stream whose rate model alone says it exceeds PLAIN_MODEL_SLACK times this is not
        coded (the model undercounts): then `(b"", inf)` when no basis stream meets `kg`
        (the bpvf search's "too big", at the cost of a model solve instead of an encode).
        with_plain=False: the same without the model, whenever a basis stream exists (no plain
        stream is considered)."""
        prep, effort = self.prep, self.effort
        t, v = prep.header.frames, prep.header.vertices
        target_sse = (kg / 100.0 * prep.extent) ** 2
        factors = BASIS_K_FACTORS if effort == "slow" else BASIS_K_FACTORS[1:2]
        fit = self.fit()
        if progress is not None:
            progress(0.3)
        if self.keep and fit is not None and self._found is None:
            self._found = pure_basis_found(prep, fit)  # one digest of the input per search
        pure = (
            pure_basis_measured(prep, fit, kg, factors, self.keep, self._found)
            if self.spatial
            else None
        )
        if progress is not None:
            progress(0.5)
        if pure is not None and effort == "fast" and t * v > FAST_SMALL_INPUT:
            return pure
        self.skipped_bytes = 0.0
        if not with_plain and self.fit() is not None:
            return pure if pure is not None else (b"", float("inf"))
        model = self.model()
        if progress is not None:
            progress(0.7)
        # the model undercounts the plain stream's bits (by 5-45 % at KG 0.05-0.1 %, more at
        # coarse rates): code it only when its model size is near the basis' (and the cap)
        _, model_bits, _ = model.solve(model.lambda_for_distortion(target_sse))
        if cap is not None and model_bits / 8.0 > PLAIN_MODEL_SLACK * cap:
            self.skipped_bytes = model_bits / 8.0  # a lower bound on the plain stream's size
            return pure if pure is not None else (b"", float("inf"))
        if pure is None:
            return encode_kg_measured(prep, model, target_sse, kg)
        ratio = PLAIN_MODEL_RATIO["medium" if effort == "fast" else effort]
        if model_bits / 8.0 <= ratio * len(pure[0]):
            plain = encode_kg_measured(prep, model, target_sse, kg)
            return pure if len(pure[0]) < len(plain[0]) else plain
        return pure


BPVF_TOLERANCE = 0.004
"""The bpvf mode's streams are at most this fraction above the target size, and it stops
searching once one is within this fraction below (1 % after 6 encodes, 2 % after 10)."""

BPVF_SEARCH_ENCODES = 14
"""kg-mode encodes a bpvf search runs at most (it stops sooner when it lands in the band)."""

COARSEST_KG = 1000.0
"""KG target (percent) of the smallest stream the bpvf search considers: past ~100 % the
streams hardly shrink (headers, connectivity and the mean shape remain)."""

FINEST_KG = 1e-7
"""KG target (percent) of the largest: below float32 precision of any real animation."""


BPVF_SHORT = 0.02
"""A bpvf stream more than this fraction below the size asked is reported `short`."""


def _bpvf_stream(
    search: _KgSearch, bpvf: float, progress: Progress | None, hint: SearchHint | None = None
) -> tuple[bytes, SearchHint]:
    """The kg mode's stream for the KG target whose stream has the size `bpvf` asks for:
    a search on ln(kg target) against ln(size) (secant, then regula falsi once the target is
    bracketed), keeping the least-error stream within BPVF_TOLERANCE above the size (so at
    any size the bpvf mode reaches what the kg mode reaches). Raises RateUnreachable when
    even the coarsest stream is larger than asked. `hint`: KG targets tried first (where the
    search on similar frames ended): on the segments of one animation the search then often
    ends after one or two encodes instead of 6-14. Returns the stream and where the search
    ended."""
    prep = search.prep
    t, v = prep.header.frames, prep.header.vertices
    target = bpvf * t * v / 8.0
    limit = target * (1.0 + BPVF_TOLERANCE)
    tried: dict[float, tuple[bytes, float]] = {}  # ln kg target -> (stream, its KG)
    model_big: dict[float, float] = {}  # targets whose plain stream is too big: ln(size) bound
    # the first segment's search ended in the gap between the finest basis stream and the
    # far bigger plain ones (short, on a basis stream): this one searches the basis streams
    # alone (the plain ones taken as too big)
    with_plain = not (hint is not None and hint.short and hint.basis)

    def at(x: float) -> float:
        """ln(size / target) of the kg-mode stream for kg target e^x."""
        if x not in tried:
            done_before = len(tried)

            def inner(p: float) -> None:  # the stages of this kg-mode encode
                assert progress is not None
                progress(0.1 + 0.85 * (done_before + p) / BPVF_SEARCH_ENCODES)

            try:
                data, kg = search.measured(
                    float(np.exp(x)), None if progress is None else inner, limit, with_plain
                )
                if not data:
                    bound = max(search.skipped_bytes, PLAIN_MODEL_SLACK * limit)
                    model_big[x] = float(np.log(bound / target))
            except ValueError:  # finer than the index range allows
                data, kg = b"", float("inf")
            tried[x] = (data, kg)
            if progress is not None:
                progress(0.1 + 0.85 * len(tried) / BPVF_SEARCH_ENCODES)
        data = tried[x][0]
        if x in model_big:  # too big by at least the model's size or margin
            return model_big[x]
        return float(np.log(len(data) / target)) if data else np.inf

    def fitting() -> list[tuple[bytes, float]]:
        return [(d, k) for d, k in tried.values() if d and len(d) <= limit]

    def done() -> bool:
        fits = fitting()
        if not fits:
            return False
        best_size = len(min(fits, key=lambda dk: dk[1])[0])
        # a size that jitters with the target (small meshes: component counts, predictor
        # choices) may never land in the band: accept more below it as the encodes add up
        n = len(tried)
        below = BPVF_TOLERANCE if n < 6 else 0.01 if n < 10 else 0.02
        return best_size >= target * (1.0 - below)

    x_lo, x_hi = float(np.log(FINEST_KG)), float(np.log(COARSEST_KG))
    # start at the KG 0.1 % stream (or the hint's first target), then secant steps (size ~
    # kg^-0.7 as a first guess; the hint's second target when it lies on the side to go)
    starts = [] if hint is None else [float(np.log(k)) for k in hint.kg_targets]
    x0 = float(np.clip(starts[0], x_lo, x_hi)) if starts else float(np.log(DEFAULT_KG))
    y0 = at(x0)
    x1 = float(np.clip(x0 + y0 / 0.7, x_lo, x_hi))
    if len(starts) > 1 and np.isfinite(y0) and (starts[1] - x0) * y0 > 0:
        x1 = float(np.clip(starts[1], x_lo, x_hi))
    if starts and done():
        x1, y1 = x0, y0
    else:
        y1 = at(x1)
    bracketed = streak = 0
    while not done() and len(tried) < BPVF_SEARCH_ENCODES:
        pts = sorted((x, at(x)) for x in tried)
        big = [(x, y) for x, y in pts if y > 0]  # x -> finer targets are bigger streams
        small = [(x, y) for x, y in pts if y <= 0]
        if big and small:
            xb, yb = max(big)  # coarsest target still too big
            xs, ys = min((p for p in small if p[0] > xb), default=min(small))
            bracketed += 1
            jump = not with_plain  # basis streams alone: "too big" has no size
            if jump or not np.isfinite(yb) or not np.isfinite(ys) or xs <= xb or bracketed % 2 == 0:
                # bisection every other step: regula falsi alone crawls across a jump
                x_new = 0.5 * (xb + xs)
            else:
                x_new = xb + (xs - xb) * yb / (yb - ys)  # regula falsi on ln size
                width = xs - xb
                # keep away from the ends (a jumpy size curve stalls regula falsi)
                x_new = float(np.clip(x_new, xb + 0.1 * width, xs - 0.1 * width))
            # bracketed within 0.5 % in kg (the KG errors then differ by about as much), the
            # size jumps past the band (e.g. from the basis to the plain stream): keep the
            # best below; next to a target too fine to code, 30 % in kg is close enough (past
            # the finest stream, float32 precision, more bits buy nothing)
            if xs - xb < (0.005 if np.isfinite(yb) else 0.3):
                break
        else:
            if not small and x1 >= x_hi - 1e-9 or not big and x1 <= x_lo + 1e-9:
                break  # too big at the coarsest target, or too small at the finest
            slope = (y1 - y0) / (x1 - x0) if x1 != x0 and np.isfinite(y1 - y0) else -0.7
            if not slope < -0.05:
                slope = -0.7
            # from a hint (similar frames' search), the target lies near: small steps first
            reach = 0.02 * 2.0**streak if hint is not None else 3.0
            streak += 1
            move = float(np.clip(-y1 / slope, -reach, reach))
            x0, y0 = x1, y1
            x_new = float(np.clip(x1 + move, x_lo, x_hi))
        if x_new in tried:
            break
        x1, y1 = x_new, at(x_new)
    fits = fitting()
    if not fits:
        at(x_hi)
        data = tried[x_hi][0]
        if len(data) > limit:
            raise RateUnreachable(bpvf, len(data), t * v, len(prep.connectivity))
        return data, SearchHint((COARSEST_KG,), len(data) < target * (1.0 - BPVF_SHORT))
    data = min(fits, key=lambda dk: (dk[1], -len(dk[0])))[0]
    x_kept = next(x for x, (d, _) in tried.items() if d is data)
    finer = [x for x, (d, _) in tried.items() if x < x_kept and (not d or len(d) > limit)]
    targets = (x_kept, max(finer)) if finer else (x_kept,)
    short = len(data) < target * (1.0 - BPVF_SHORT)
    basis = read_stream_info(data).header.basis
    return data, SearchHint(tuple(float(np.exp(x)) for x in targets), short, basis)
