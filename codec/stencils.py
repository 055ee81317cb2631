"""Prediction stencils of a mesh: which earlier vertices predict each vertex, in layers.

Every vertex gets a *stencil* computed from the connectivity alone (so the decoder rebuilds it):
vertices are grouped in breadth-first layers from one seed per connected component (a central
vertex, found by a double sweep), and a vertex is predicted only from vertices of earlier layers:
- by the rounded mean of its parallelogram predictions `a + b - c` (a triangle `(v, a, b)` whose
  edge `(a, b)` is shared with a triangle `(a, b, c)`, all of `a, b, c` in earlier layers);
- otherwise by the rounded mean of its earlier-layer neighbours;
- otherwise (layer 0, isolated vertices) by 0.
Polygons are fan-triangulated for this purpose only. `codec/prediction.py` applies them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from codec.animation import Faces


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
