"""Spatial prediction of quantized coefficients across the mesh, in breadth-first layers.

Every vertex gets a *stencil* computed from the connectivity alone (so the decoder rebuilds it):
vertices are grouped in breadth-first layers from one seed per connected component (a central
vertex, found by a double sweep), and a vertex is predicted only from vertices of earlier layers:
- by the rounded mean of its parallelogram predictions `a + b - c` (a triangle `(v, a, b)` whose
  edge `(a, b)` is shared with a triangle `(a, b, c)`, all of `a, b, c` in earlier layers);
- otherwise by the rounded mean of its earlier-layer neighbours;
- otherwise (layer 0, isolated vertices) by 0.
Polygons are fan-triangulated for this purpose only. Prediction works on integers, exactly:
`pred = floor((2 S + n) / (2 n))` for a weighted term sum `S` over `n` predictions. The encoder
computes every residual at once; the decoder runs one vectorised step per layer.

Arrays of coefficients are handled as rows (vertices in processing order) by columns (fields x
coordinates), int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from codec.animation import Faces
from codec.format import Predictor


@dataclass(frozen=True)
class Stencils:
    """Prediction structure of a mesh.

    order: `(V,)` vertex ids in processing order (layer by layer, increasing id within a layer).
    rank: `(V,)` position of each vertex in `order`.
    layer_start: `(L + 1,)` row offsets of each layer in processing order.
    term_ptr: `(V + 1,)` CSR pointers: row i's terms are `term_row[term_ptr[i]:term_ptr[i+1]]`.
    term_row: rows (processing order) of the vertices each row is predicted from.
    term_weight: `+1` / `-1` weight of each term.
    divisor: `(V,)` number of predictions averaged per row (0 = predicted as 0).
    mean_ptr, mean_row, mean_div: the same for the plain mean of every earlier neighbour
    (used by the BLEND predictor; layers respect both).
    """

    order: np.ndarray
    rank: np.ndarray
    layer_start: np.ndarray
    term_ptr: np.ndarray
    term_row: np.ndarray
    term_weight: np.ndarray
    divisor: np.ndarray
    mean_ptr: np.ndarray
    mean_row: np.ndarray
    mean_div: np.ndarray

    @property
    def layers(self) -> int:
        return int(len(self.layer_start) - 1)

    @property
    def vertices(self) -> int:
        return int(len(self.order))


def _edges(tri: np.ndarray) -> np.ndarray:
    """Undirected unique edges `(E, 2)` (min, max) of a triangle array."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if not len(e):
        return e.reshape(0, 2)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _distances(adj: sparse.csr_matrix, seeds: np.ndarray) -> np.ndarray:
    """Hop distance to the nearest seed (-1 where unreachable)."""
    d = sparse.csgraph.dijkstra(adj, directed=False, indices=seeds, unweighted=True, min_only=True)
    out = np.where(np.isfinite(d), d, -1).astype(np.int64)
    return out


def _farthest(dist: np.ndarray, comp: np.ndarray, ncomp: int) -> np.ndarray:
    """Per component, the vertex farthest from the seeds (lowest id on ties)."""
    n = len(dist)
    key = dist * (n + 1) + (n - np.arange(n))
    far = np.full(ncomp, -1, dtype=np.int64)
    np.maximum.at(far, comp, key)
    return np.asarray(n - far % (n + 1), dtype=np.int64)


def _central_seeds(adj: sparse.csr_matrix, n: int) -> np.ndarray:
    """One central vertex per connected component (double-sweep approximation), sorted."""
    ncomp, comp = sparse.csgraph.connected_components(adj, directed=False)
    first = np.full(ncomp, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    end_a = _farthest(_distances(adj, first), comp, ncomp)
    dist_a = _distances(adj, end_a)
    end_b = _farthest(dist_a, comp, ncomp)
    dist_b = _distances(adj, end_b)
    ecc = np.maximum(dist_a, dist_b)
    key = ecc * (n + 1) + np.arange(n)
    best = np.full(ncomp, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(best, comp, key)
    return np.sort(best % (n + 1))


def _bfs_order(adj: sparse.csr_matrix, seeds: np.ndarray, n: int) -> np.ndarray:
    """Breadth-first order from a virtual root adjacent to every seed (seeds by increasing id,
    neighbours by increasing id): one linear-time pass over all components."""
    coo = adj.tocoo()
    rows = np.concatenate([coo.row, np.full(len(seeds), n), seeds])
    cols = np.concatenate([coo.col, seeds, np.full(len(seeds), n)])
    big = sparse.coo_matrix(
        (np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n + 1, n + 1)
    ).tocsr()
    big.sort_indices()
    order = sparse.csgraph.breadth_first_order(
        big, n, directed=False, return_predecessors=False
    )
    order = order[order != n].astype(np.int64)
    if len(order) != n:  # every vertex is in a component with a seed; guard anyway
        seen = np.zeros(n, dtype=bool)
        seen[order] = True
        order = np.concatenate([order, np.flatnonzero(~seen)])
    return order


DEPTH_BLOCK = 512
"""Rows relaxed together when computing dependency depths."""


def _depths(term_ptr: np.ndarray, term_row: np.ndarray) -> np.ndarray:
    """Dependency depth of each row, rows given in a topological order (terms point back):
    0 without terms, else 1 + the largest depth of its terms. Blocks of rows are relaxed
    together until stable (chains inside a block are short)."""
    n = len(term_ptr) - 1
    depth = np.zeros(n, dtype=np.int64)
    counts = np.diff(term_ptr)
    owner = np.repeat(np.arange(n), counts)
    for b0 in range(0, n, DEPTH_BLOCK):
        b1 = min(n, b0 + DEPTH_BLOCK)
        t0, t1 = int(term_ptr[b0]), int(term_ptr[b1])
        if t0 == t1:
            continue
        rows = owner[t0:t1] - b0
        src = term_row[t0:t1]
        for _ in range(b1 - b0 + 1):
            cand = np.zeros(b1 - b0, dtype=np.int64)
            np.maximum.at(cand, rows, depth[src] + 1)
            if np.array_equal(cand, depth[b0:b1]):
                break
            depth[b0:b1] = cand
    return depth


def build_stencils(faces: Faces, n_vertices: int, *, spatial: bool = True) -> Stencils:
    """The prediction structure of a mesh; `spatial=False` gives no prediction at all."""
    n = int(n_vertices)
    if not spatial or faces.count == 0 or n == 0:
        return _no_prediction(n)
    tri = faces.triangulate().astype(np.int64)
    edges = _edges(tri)
    if len(edges) == 0:
        return _no_prediction(n)
    adj = sparse.coo_matrix(
        (np.ones(2 * len(edges), dtype=np.int8), (edges.ravel(), edges[:, ::-1].ravel())),
        shape=(n, n),
    ).tocsr()
    seeds = _central_seeds(adj, n)
    bfs = _bfs_order(adj, seeds, n)
    pos = np.empty(n, dtype=np.int64)
    pos[bfs] = np.arange(n)

    # Parallelogram candidates: for each triangle corner v with opposite edge (a, b), every
    # other triangle corner c on edge (a, b); usable when a, b, c all come before v.
    corners = np.concatenate([tri, tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]])  # (v, a, b)
    ok = (corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2])
    ok &= corners[:, 0] != corners[:, 2]
    corners = corners[ok]
    lo = np.minimum(corners[:, 1], corners[:, 2])
    hi = np.maximum(corners[:, 1], corners[:, 2])
    ekey = lo * n + hi
    srt = np.argsort(ekey, kind="stable")
    ekey_s = ekey[srt]
    start = np.searchsorted(ekey_s, ekey, side="left")
    counts = np.minimum(np.searchsorted(ekey_s, ekey, side="right") - start, 8)
    rep = np.repeat(np.arange(len(corners)), counts)
    offs = np.arange(len(rep)) - np.repeat(np.cumsum(counts) - counts, counts)
    partner = srt[start[rep] + offs]
    v, a, b = corners[rep, 0], corners[rep, 1], corners[rep, 2]
    c = corners[partner, 0]
    pv = pos[v]
    good = (c != v) & (pos[a] < pv) & (pos[b] < pv) & (pos[c] < pv)
    par = np.stack([v[good], a[good], b[good], c[good]], axis=1)
    if len(par):
        k1 = par[:, 0] * n + par[:, 3]
        k2 = par[:, 1] * n + par[:, 2]
        srt_p = np.lexsort((k2, k1))
        k1, k2, par = k1[srt_p], k2[srt_p], par[srt_p]
        first = np.ones(len(par), dtype=bool)
        first[1:] = (k1[1:] != k1[:-1]) | (k2[1:] != k2[:-1])
        par = par[first]
    else:
        par = par.reshape(0, 4)
    has_par = np.zeros(n, dtype=bool)
    has_par[par[:, 0]] = True

    # Neighbour-mean fallback for vertices without a parallelogram; every earlier neighbour
    # for the BLEND predictor.
    d_edges = np.concatenate([edges, edges[:, ::-1]])  # (v, u)
    earlier = d_edges[pos[d_edges[:, 1]] < pos[d_edges[:, 0]]]
    nbr = earlier[~has_par[earlier[:, 0]]]

    # Terms in BFS order first, to compute dependency depths (the decoder's layers).
    terms = np.concatenate(
        [
            np.stack([par[:, 0], par[:, 1], np.ones(len(par), np.int64)], axis=1),
            np.stack([par[:, 0], par[:, 2], np.ones(len(par), np.int64)], axis=1),
            np.stack([par[:, 0], par[:, 3], -np.ones(len(par), np.int64)], axis=1),
            np.stack([nbr[:, 0], nbr[:, 1], np.ones(len(nbr), np.int64)], axis=1),
        ]
    )
    divisor_v = np.bincount(par[:, 0], minlength=n) + np.bincount(nbr[:, 0], minlength=n)
    deps = np.concatenate([terms[:, :2], earlier])
    bptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(pos[deps[:, 0]], minlength=n), out=bptr[1:])
    tb = deps[np.argsort(pos[deps[:, 0]], kind="stable")]
    depth = _depths(bptr, pos[tb[:, 1]])[pos]  # per vertex

    order = np.lexsort((pos, depth))
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    n_layers = int(depth.max()) + 1
    layer_start = np.searchsorted(depth[order], np.arange(n_layers + 1), side="left")
    rows = rank[terms[:, 0]]
    srt_t = np.lexsort((rank[terms[:, 1]], rows))
    terms = terms[srt_t]
    term_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rank[terms[:, 0]], minlength=n), out=term_ptr[1:])
    divisor = divisor_v[order]
    mrows = rank[earlier[:, 0]]
    earlier = earlier[np.lexsort((rank[earlier[:, 1]], mrows))]
    mean_ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rank[earlier[:, 0]], minlength=n), out=mean_ptr[1:])
    return Stencils(
        order=order,
        rank=rank,
        layer_start=layer_start.astype(np.int64),
        term_ptr=term_ptr,
        term_row=rank[terms[:, 1]].astype(np.int64),
        term_weight=terms[:, 2].astype(np.int64),
        divisor=divisor.astype(np.int64),
        mean_ptr=mean_ptr,
        mean_row=rank[earlier[:, 1]].astype(np.int64),
        mean_div=np.diff(mean_ptr),
    )


NO_PREDICTION_LAYERS = 32
"""Without prediction, rows are split in this many runs so that the models still adapt."""


def _no_prediction(n: int) -> Stencils:
    block = max(1, -(-n // NO_PREDICTION_LAYERS))
    return Stencils(
        order=np.arange(n, dtype=np.int64),
        rank=np.arange(n, dtype=np.int64),
        layer_start=np.append(np.arange(0, n, block), n).astype(np.int64),
        term_ptr=np.zeros(n + 1, dtype=np.int64),
        term_row=np.zeros(0, dtype=np.int64),
        term_weight=np.zeros(0, dtype=np.int64),
        divisor=np.zeros(n, dtype=np.int64),
        mean_ptr=np.zeros(n + 1, dtype=np.int64),
        mean_row=np.zeros(0, dtype=np.int64),
        mean_div=np.zeros(n, dtype=np.int64),
    )


def _segment_sums(values: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Sum of `values[ptr[i]:ptr[i+1]]` for each i (empty segments give 0), along axis 0."""
    csum = np.zeros((len(values) + 1,) + values.shape[1:], dtype=values.dtype)
    np.cumsum(values, axis=0, out=csum[1:])
    return csum[ptr[1:]] - csum[ptr[:-1]]


def _rounded_mean(total: np.ndarray, divisor: np.ndarray) -> np.ndarray:
    """`floor((2 total + n) / (2 n))` row-wise; 0 where n == 0."""
    nd = np.maximum(divisor, 1)[:, None]
    pred = (2 * total + nd) // (2 * nd)
    pred[divisor == 0] = 0
    return pred


def _predict(
    rows: np.ndarray, st: Stencils, i0: int, i1: int, predictor: int
) -> np.ndarray:
    """Integer predictions of rows i0..i1 from `rows` (their terms must be filled in)."""
    m0, m1 = int(st.mean_ptr[i0]), int(st.mean_ptr[i1])
    n_mean = st.mean_div[i0:i1]
    if predictor == Predictor.MEAN:
        s_mean = _segment_sums(rows[st.mean_row[m0:m1]], st.mean_ptr[i0 : i1 + 1] - m0)
        return _rounded_mean(s_mean, n_mean)
    t0, t1 = int(st.term_ptr[i0]), int(st.term_ptr[i1])
    gathered = rows[st.term_row[t0:t1]] * st.term_weight[t0:t1, None]
    s_par = _segment_sums(gathered, st.term_ptr[i0 : i1 + 1] - t0)
    n_par = st.divisor[i0:i1]
    if predictor == Predictor.PARALLELOGRAM:
        return _rounded_mean(s_par, n_par)
    s_mean = _segment_sums(rows[st.mean_row[m0:m1]], st.mean_ptr[i0 : i1 + 1] - m0)
    # the mean of the two rounded-free predictions, rounded half up, where both exist
    a = np.maximum(n_par, 1)[:, None]
    b = np.maximum(n_mean, 1)[:, None]
    both = (2 * (s_par * b + s_mean * a) + 2 * a * b) // (4 * a * b)
    only_mean = _rounded_mean(s_mean, n_mean)
    pred = np.where(((n_par > 0) & (n_mean > 0))[:, None], both, _rounded_mean(s_par, n_par))
    return np.where(((n_par == 0) & (n_mean > 0))[:, None], only_mean, pred)


COLUMN_BLOCK = 24
"""Columns predicted together by the whole-array (encoder) paths: bounds their memory."""


def to_residuals(rows: np.ndarray, st: Stencils, predictor: int = 0) -> np.ndarray:
    """Prediction residuals of `(V, C)` int64 coefficients given in processing order, with a
    `Predictor` (PARALLELOGRAM, BLEND or MEAN)."""
    out = np.empty_like(rows)
    for c0 in range(0, rows.shape[1], COLUMN_BLOCK):
        block = rows[:, c0 : c0 + COLUMN_BLOCK]
        out[:, c0 : c0 + COLUMN_BLOCK] = block - _predict(block, st, 0, st.vertices, predictor)
    return out


def order0_bits(values: np.ndarray) -> float:
    """Order-0 entropy (bits) of integer columns grouped by coordinate (column % 3); values
    beyond +-64 are charged an Elias-gamma-like escape. A cheap rate estimate."""
    total = 0.0
    for c in range(min(3, values.shape[1])):
        raw = values[:, c::3].ravel()
        big = np.abs(raw) > 64
        total += float((2.0 * np.log2(np.abs(raw[big])) + 1.0).sum())
        counts = np.bincount(np.clip(raw, -65, 65) + 65, minlength=131)
        counts = counts[counts > 0]
        total -= float((counts * np.log2(counts / counts.sum())).sum())
    return total


def _column_bits(values: np.ndarray) -> np.ndarray:
    """Order-0 entropy (bits) of each integer column, escape-charged beyond +-64."""
    out = np.zeros(values.shape[1])
    for j in range(values.shape[1]):
        out[j] = order0_bits(values[:, j : j + 1])
    return out


def best_residuals(rows: np.ndarray, st: Stencils) -> tuple[np.ndarray, int]:
    """Residuals under whichever `Predictor` has the lowest order-0 entropy over the whole
    block; returns (residuals, predictor)."""
    if not st.mean_row.size or not rows.size:
        return to_residuals(rows, st), Predictor.PARALLELOGRAM
    options = [to_residuals(rows, st, p) for p in Predictor]
    best = int(np.argmin([order0_bits(r) for r in options]))
    return options[best], best


def column_residuals(rows: np.ndarray, st: Stencils) -> tuple[np.ndarray, np.ndarray]:
    """Residuals with the best `Predictor` per column; returns (residuals, predictors)."""
    if not st.mean_row.size or not rows.size:
        return to_residuals(rows, st), np.zeros(rows.shape[1], dtype=np.int64)
    options = np.stack([to_residuals(rows, st, p) for p in Predictor])  # (3, V, C)
    choice = np.argmin(np.stack([_column_bits(r) for r in options]), axis=0)
    return options[choice, :, np.arange(rows.shape[1])].T.copy(), choice.astype(np.int64)


def from_column_residuals(
    residuals: np.ndarray, st: Stencils, predictors: np.ndarray
) -> np.ndarray:
    """Inverse of `column_residuals`."""
    rows = np.zeros_like(residuals)
    for p in Predictor:
        cols = np.flatnonzero(predictors == p)
        if len(cols):
            rows[:, cols] = from_residuals(residuals[:, cols], st, p)
    return rows


def from_residuals(residuals: np.ndarray, st: Stencils, predictor: int = 0) -> np.ndarray:
    """Inverse of `to_residuals`: one vectorised step per layer."""
    rows = np.zeros_like(residuals)
    ls = st.layer_start
    for k in range(st.layers):
        i0, i1 = int(ls[k]), int(ls[k + 1])
        rows[i0:i1] = residuals[i0:i1] + _predict(rows, st, i0, i1, predictor)
    return rows


def float_residuals(rows: np.ndarray, st: Stencils) -> np.ndarray:
    """Unquantized prediction residuals `(V, C)` float64 (for rate estimation)."""
    out = np.empty(rows.shape, dtype=np.float64)
    for c0 in range(0, rows.shape[1], COLUMN_BLOCK):
        block = rows[:, c0 : c0 + COLUMN_BLOCK]
        gathered = block[st.term_row] * st.term_weight[:, None]
        total = _segment_sums(gathered, st.term_ptr)
        out[:, c0 : c0 + COLUMN_BLOCK] = block - total / np.maximum(st.divisor, 1)[:, None]
    return out
