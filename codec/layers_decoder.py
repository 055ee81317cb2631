"""Quality layers, decoder side (docs/format.md 11.3-11.5): `SegmentDecoder`, the layers of
one segment added one by one and `positions()` for the prefix so far. The encoder:
codec.layers_encoder; what both share (the rank code, the reconstruction): codec.layers.
"""

from __future__ import annotations

import struct
from dataclasses import replace

import numpy as np

from codec.band import BandHead, parse_band
from codec.basis import (
    MAX_COMPONENTS,
    read_coefs,
)
from codec.container import (
    LAYER_HEAD,
    StreamHeader,
    subband_frame_counts,
)
from codec.entropy import decode_residuals
from codec.errors import FormatError
from codec.format import LayerKind, Predictor
from codec.layers import (
    BASIS_LAYER_HEADER,
    INDEX_LIMIT,
    LAYER_STEP,
    MAX_SHIFT,
    BasisState,
    _group_prepare_kernel,
    _refine_kernel,
    reconstruct,
)
from codec.prediction import (
    from_column_residuals,
)
from codec.stencils import Stencils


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
        self.basis: BasisState | None = None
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
            self.basis = BasisState(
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



def _read_block(body: bytes, pos: int, where: str, at: int) -> tuple[bytes, int]:
    if pos + 4 > len(body):
        raise FormatError("block length truncated", chunk=where, offset=at + pos)
    (length,) = struct.unpack_from("<I", body, pos)
    pos += 4
    if pos + length > len(body):
        raise FormatError("block truncated", chunk=where, offset=at + pos)
    return body[pos : pos + length], pos + length



__all__ = ["SegmentDecoder"]
