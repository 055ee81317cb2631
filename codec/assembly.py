"""The encoder's prepared input (lifted subbands, gains, stencils, header) and the assembly
of a stream from band plans; exact errors of plans and streams.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from codec.allocation import (
    BandPlan,
    Representation,
)
from codec.animation import Animation
from codec.band import band_rows, quantized_fields, reconstruct
from codec.basis import (
    QuantizedBasis,
    write_basis,
    write_coefs,
)
from codec.connectivity import encode_connectivity
from codec.container import (
    StreamHeader,
    write_chunk,
    write_file_header,
    write_header,
)
from codec.decoder import basis_positions, decode
from codec.entropy import encode_chunks
from codec.format import BandMode, ChunkType, SpatialMode
from codec.lifting import (
    Decomposition,
    effective_levels,
    lift,
    parse_scheme,
    synthesis_gains,
    unlift,
)
from codec.stencils import Stencils, build_stencils

Progress = Callable[[float], None]
"""Called with the fraction of the work done, 0..1."""


@dataclass
class Prepared:
    """The encoder's input and what every stream of it shares. The lifted subbands (`dec`,
    `bands`) are computed when first used: a stream of the trajectory basis alone needs only
    their lengths (`band_lengths`), so the fast search on a moving mesh never lifts the
    positions (a subband-sized float64 array saved)."""

    anim: Animation
    positions: np.ndarray  # (T, V, 3) float64
    gains: list[float]
    stencils: Stencils
    header: StreamHeader
    connectivity: bytes
    extent: float  # ||A - E(A)||, the KG error's denominator
    basis: QuantizedBasis | None = None
    basis_bands: list[np.ndarray] | None = None  # the basis approximation of each subband
    band_lengths: tuple[int, ...] = ()  # frames of each subband, LF first
    _dec: Decomposition | None = None
    _bands: list[np.ndarray] | None = None  # subbands other than dec's (with_basis' residual)

    @property
    def dec(self) -> Decomposition:
        """The lifted positions: LF `(n_0, V, 3)` and details, coarsest first, float64."""
        if self._dec is None:
            h = self.header
            self._dec = lift(self.positions, h.scheme_id, h.levels)
        return self._dec

    @property
    def bands(self) -> list[np.ndarray]:
        """The subbands the plain stream codes, `(n_b, V, 3)` float64, LF first."""
        if self._bands is not None:
            return self._bands
        return [self.dec.lf, *self.dec.details]


def with_basis(prep: Prepared, qb: QuantizedBasis) -> Prepared:
    """`prep` coding the residual of the trajectory basis `qb` instead of the subbands."""
    approx = qb.bands()
    plain = (
        prep.bands
        if prep.basis_bands is None
        else [b + a for b, a in zip(prep.bands, prep.basis_bands, strict=True)]
    )
    return replace(
        prep,
        _bands=[b - a for b, a in zip(plain, approx, strict=True)],
        header=replace(prep.header, basis=True),
        basis=qb,
        basis_bands=approx,
    )


def basis_only(prep: Prepared, qb: QuantizedBasis) -> Prepared:
    """`prep` for assembling the stream of the trajectory basis `qb` alone (with
    `empty_plans`): its bands are not the residual, which such a stream does not code (and
    so is not computed: two subband-sized arrays saved)."""
    return replace(prep, header=replace(prep.header, basis=True), basis=qb, basis_bands=None)


MAX_LEVELS = 24
"""Most temporal levels a stream may have (docs/format.md 3)."""


def check_levels(levels: int) -> None:
    """Refuse a level count outside 0..MAX_LEVELS. Within it, a short animation applies only
    ceil(log2 T) of them (the halvings until one frame is left): the stream header, and so
    `read_stream_info` and the CLI's report, say how many were applied."""
    if not 0 <= levels <= MAX_LEVELS:
        raise ValueError(
            f"levels must lie in 0..{MAX_LEVELS} (a T-frame animation applies at most "
            f"ceil(log2 T) of them), got {levels}"
        )


def prepare(anim: Animation, scheme: str, levels: int, spatial: bool) -> Prepared:
    anim.validate(anim.name or "input")
    check_levels(levels)
    sch = parse_scheme(scheme)
    positions = np.asarray(anim.positions, dtype=np.float64)
    t, v, _ = positions.shape
    n_levels = effective_levels(t, levels)
    like = lift(np.zeros((t, 1)), sch, n_levels)  # the subbands' lengths only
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
    return Prepared(
        anim=anim,
        positions=positions,
        gains=[lf_gain, *detail_gains],
        stencils=st,
        header=header,
        connectivity=encode_connectivity(faces, v),
        extent=float(np.linalg.norm(positions - positions.mean(axis=1, keepdims=True))),
        band_lengths=tuple(b.shape[0] for b in [like.lf, *like.details]),
    )


def decoded_positions(prep: Prepared, plans: list[BandPlan]) -> np.ndarray:
    """The float32 positions `(T, V, 3)` decode() returns for `plans` (no entropy coding)."""
    recon = []
    for plan, n in zip(plans, prep.band_lengths, strict=True):
        q, basis = quantized_fields(plan)
        recon.append(reconstruct(q, plan.steps, basis, n))
    if prep.basis_bands is not None:
        recon = [r + a for r, a in zip(recon, prep.basis_bands, strict=True)]
    h = prep.header
    dec = Decomposition(recon[0], recon[1:], h.frames, h.scheme_id, h.levels)
    return unlift(dec).astype(np.float32)


def decoded_kg(prep: Prepared, decoded: np.ndarray) -> float:
    """KG error (percent) of `(T, V, 3)` decoded positions against the prepared input
    (codec.metrics.kg_error's numbers, with one float64 temporary instead of two)."""
    if decoded.shape != prep.positions.shape:
        raise ValueError(f"decoded {decoded.shape} against input {prep.positions.shape}")
    d = np.subtract(prep.positions, decoded, dtype=np.float64).ravel()
    num = float(np.sqrt(d @ d))
    del d
    if num == 0.0:
        return 0.0
    if prep.extent == 0.0:
        return float("inf")
    return 100.0 * num / float(prep.extent)


def plans_error(prep: Prepared, plans: list[BandPlan]) -> float:
    """Exact KG error (percent) of quantizing with `plans`."""
    return decoded_kg(prep, decoded_positions(prep, plans))


def scaled(plans: list[BandPlan], factor: float) -> list[BandPlan]:
    return [BandPlan(p.representation, p.steps * factor) for p in plans]


def assemble(prep: Prepared, plans: list[BandPlan], progress: Progress | None) -> bytes:
    heads: list[bytes] = []
    residuals: list[np.ndarray] = []
    for plan in plans:
        head, resid = band_rows(plan, prep.stencils)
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


def stream_kg(prep: Prepared, data: bytes) -> float:
    """KG error (percent) of a coded stream against the prepared input."""
    return decoded_kg(prep, decode(data).positions)


def basis_error(prep: Prepared, qb: QuantizedBasis) -> float:
    """KG error (percent) of the trajectory basis alone."""
    h = prep.header
    return decoded_kg(prep, basis_positions(qb, h, h.levels, False, np.float32))


def empty_plans(prep: Prepared) -> list[BandPlan]:
    """Plans that code nothing of any subband (a BASIS band with no field)."""
    v = prep.header.vertices
    return [
        BandPlan(
            Representation(
                BandMode.BASIS,
                0,
                np.zeros((0, v, 3)),
                np.zeros((n, 0), dtype=np.float32),
                np.zeros((0, 3)),
            ),
            np.ones(3),
        )
        for n in prep.band_lengths
    ]
