"""Probe (issue 14, not a codec): what local trajectory bases could save, coded for real.

Vertices are clustered into P parts that move alike (k-means on their first global basis
field values, seeded); each part gets its own trajectory basis (SVD of its centred
trajectories), components kept across the parts greedily by energy per coded value until the
truncation error is 90 % of the KG budget. Then everything is quantized like meshwave's basis
(one field step over all parts, the mean at step / sqrt(T), coefficient k at step / s_k,
coefficients refitted in closed loop to the decoded fields) and costed with meshwave's own
entropy coder: each part's fields spatially predicted on the part's own sub-mesh
(`codec.stencils.build_stencils`, `codec.entropy.coded_bits`), the mean on the whole mesh, the
coefficients as `codec.basis.coefs_bits` codes them (no temporal lifting here: a little
pessimistic), the part map at its order-0 entropy against the part of the vertex's first
neighbour in traversal order, a 4-byte scale per component. The field step is bisected until
the decoded KG meets the target. Compared with the same terms of a single global basis coded
the same way (P = 1), so the ratio isolates the local bases.

    python -m benchmarks.probe_local_basis [--kg 0.1] [--parts 1 4 8 16] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy.cluster.vq import kmeans2

from benchmarks.data import data_dir
from benchmarks.objload import read_animation
from codec.animation import Animation, Faces
from codec.basis import chain_stencils, split_magnitudes
from codec.entropy import coded_bits
from codec.metrics import kg_error
from codec.prediction import column_residuals
from codec.quantization import dequantize, quantize
from codec.stencils import build_stencils


def sub_faces(faces: Faces, keep: np.ndarray, v: int) -> Faces:
    """The faces whose corners all lie in `keep` (vertex ids), renumbered 0..len(keep)-1."""
    remap = np.full(v, -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    ends = np.cumsum(faces.sizes)
    starts = ends - faces.sizes
    lists = []
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        ids = remap[faces.indices[s:e]]
        if np.all(ids >= 0):
            lists.append(ids.tolist())
    return Faces.from_lists(lists) if lists else Faces(np.zeros(0, np.int64), np.zeros(0, np.int64))


def field_bits(q: np.ndarray, st) -> float:  # noqa: ANN001 - Stencils
    """Bits of `(V, C)` integer columns (vertex order) spatially predicted and range-coded."""
    if q.shape[1] == 0:
        return 0.0
    resid, _ = column_residuals(q[st.order], st)
    return float(coded_bits([resid], st)[0]) + 8.0 * (q.shape[1] + 4)


def coef_bits(q: np.ndarray) -> float:
    """Bits of `(3T, K)` coefficient indices coded like codec.basis (classes + mantissas)."""
    if q.shape[1] == 0:
        return 0.0
    rows = q.T
    cls, _, width = split_magnitudes(rows)
    return float(coded_bits([cls], chain_stencils(len(rows)))[0] + width.sum()) + 8.0 * 16


class Parts:
    """Clustering, per-part SVDs and stencils of one animation for a part count."""

    def __init__(self, anim: Animation, parts: int, kg: float) -> None:
        x = anim.positions.astype(np.float64)
        t, v, _ = x.shape
        self.t, self.v = t, v
        self.target = kg
        self.ref = anim.positions
        self.centroid = x.mean(axis=1, keepdims=True)
        xc = x - self.centroid
        self.mean = xc.mean(axis=0)
        m = (xc - self.mean[None]).transpose(2, 0, 1).reshape(3 * t, v)
        self.m = m
        den = float(np.sum(xc**2))
        allow = (0.9 * kg / 100.0) ** 2 * den
        if parts > 1:
            _, s, vt = np.linalg.svd(m, full_matrices=False)
            feats = vt[:24].T * s[:24]
            _, lab = kmeans2(feats, parts, seed=1, minit="++")
        else:
            lab = np.zeros(v, dtype=np.int64)
        self.labels = lab
        self.groups = [np.flatnonzero(lab == p) for p in range(parts)]
        self.groups = [g for g in self.groups if len(g)]
        comps = []
        self.svd = []
        for gi, g in enumerate(self.groups):
            u, s, vt = np.linalg.svd(m[:, g], full_matrices=False)
            self.svd.append((u, s, vt))
            comps += [(float(s[k] ** 2), len(g) + 3 * t, gi) for k in range(len(s))]
        comps.sort(key=lambda c: -c[0] / c[1])
        total = sum(c[0] for c in comps)
        kept = 0.0
        self.k = [0] * len(self.groups)
        for en, _, gi in comps:
            if total - kept <= allow:
                break
            kept += en
            self.k[gi] += 1
        self.stencils = [build_stencils(sub_faces(anim.faces, g, v), len(g)) for g in self.groups]
        self.st_all = build_stencils(anim.faces, v)
        self.map_bits = self._map_bits(anim)

    def _map_bits(self, anim: Animation) -> float:
        if len(self.groups) == 1:
            return 0.0
        st = self.st_all
        lab = self.labels[st.order]
        first = np.full(len(lab), -1)
        for i in range(len(lab)):
            t0, t1 = st.mean_ptr[i], st.mean_ptr[i + 1]
            if t1 > t0:
                first[i] = lab[st.mean_row[t0]]
        same = lab == first
        p_same = max(min(same.mean(), 1 - 1e-9), 1e-9)
        h = -(p_same * math.log2(p_same) + (1 - p_same) * math.log2(1 - p_same))
        return len(lab) * h + float((~same).sum()) * math.log2(max(len(self.groups) - 1, 1))

    def code(self, step: float) -> tuple[float, float]:
        """(bits, KG %) of everything at field step `step`."""
        t = self.t
        mean_step = step / math.sqrt(t)
        mean_q = quantize(self.mean, mean_step)
        bits = field_bits(mean_q, self.st_all) + self.map_bits
        mean_hat = dequantize(mean_q, mean_step)
        rec = np.broadcast_to(mean_hat.T.reshape(3, 1, self.v), (3, t, self.v)).copy()
        rows = self.m.reshape(3, t, self.v) + (self.mean - mean_hat).T[:, None, :]
        rows = rows.reshape(3 * t, self.v)
        for g, st, (_, s, vt), k in zip(self.groups, self.stencils, self.svd, self.k,
                                        strict=True):
            if k == 0:
                continue
            fields = s[:k, None] * vt[:k]
            fq = quantize(fields, step)
            fh = dequantize(fq, step)
            bits += field_bits(fq.T, st) + 32.0 * k
            gram = fh @ fh.T
            coefs = np.linalg.lstsq(gram, fh @ rows[:, g].T, rcond=None)[0].T  # (3T, k)
            cs = step / np.maximum(s[:k], 1e-300)
            cq = quantize(coefs, cs[None, :])
            bits += coef_bits(cq)
            rec[:, :, g] += (dequantize(cq, cs[None, :]) @ fh).reshape(3, t, len(g))
        pos = rec.transpose(1, 2, 0) + self.centroid
        bits += 3 * t * 32.0  # the per-frame centroid, float32
        return bits, kg_error(self.ref, pos.astype(np.float32))

    def at_target(self) -> tuple[float, float, float]:
        """(bits, KG, step) of the coarsest step meeting the target (bisection in log2)."""
        lo, hi = -30.0, 4.0
        best = None
        for _ in range(22):
            mid = 0.5 * (lo + hi)
            b, e = self.code(2.0**mid)
            if e <= self.target:
                lo, best = mid, (b, e, 2.0**mid)
            else:
                hi = mid
            if hi - lo < 0.01:
                break
        assert best is not None
        return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kg", type=float, default=0.1)
    ap.add_argument("--parts", nargs="*", type=int, default=[1, 4, 8, 16])
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args(argv)
    seqs = sorted(p for p in data_dir().iterdir() if p.is_dir())
    if args.only:
        seqs = [p for p in seqs if p.name in args.only]
    for seq in seqs:
        anim = read_animation(seq)
        base = None
        cells = []
        for p in args.parts:
            parts = Parts(anim, p, args.kg)
            bits, kg, _ = parts.at_target()
            bpvf = bits / (anim.frames * anim.vertices)
            base = bpvf if base is None else base
            cells.append(f"P={p}: {bpvf:.3f} bpvf (K {sum(parts.k)}, map "
                         f"{parts.map_bits / anim.vertices:.2f} b/v, KG {kg:.4f}, "
                         f"{bpvf / base:.2f}x)")
        print(f"{seq.name:<17} " + "  ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
