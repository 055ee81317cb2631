"""build_stencils against a frozen copy of its first implementation (docs/format.md §6.4).

The stencils decide the bitstream, so any faster implementation must give exactly the same
arrays on every input: `_reference_build_stencils` below is the scipy/numpy version as it stood
before the numba kernels (commit 8166656's codec/stencils.py), kept verbatim as the oracle.
"""

from __future__ import annotations

import re
from dataclasses import fields

import numpy as np
import pytest
from scipy import sparse

from codec.animation import Faces
from codec.io.obj import parse_obj
from codec.stencils import Stencils, build_stencils
from tests.conftest import (
    disconnected_animation,
    grid_animation,
    need_data,
    permuted,
    polygon_animation,
    regular_grid,
    tube,
)

# ------------------------------------------------------------------------------ frozen reference


def _ref_edges(tri: np.ndarray) -> np.ndarray:
    """Undirected unique edges `(E, 2)` (min, max) of a triangle array."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    if not len(e):
        return e.reshape(0, 2)
    n = int(e.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def _ref_distances(adj: sparse.csr_matrix, seeds: np.ndarray) -> np.ndarray:
    """Hop distance to the nearest seed (-1 where unreachable)."""
    d = sparse.csgraph.dijkstra(adj, directed=False, indices=seeds, unweighted=True, min_only=True)
    out = np.where(np.isfinite(d), d, -1).astype(np.int64)
    return out


def _ref_farthest(dist: np.ndarray, comp: np.ndarray, ncomp: int) -> np.ndarray:
    """Per component, the vertex farthest from the seeds (lowest id on ties)."""
    n = len(dist)
    key = dist * (n + 1) + (n - np.arange(n))
    far = np.full(ncomp, -1, dtype=np.int64)
    np.maximum.at(far, comp, key)
    return np.asarray(n - far % (n + 1), dtype=np.int64)


def _ref_central_seeds(adj: sparse.csr_matrix, n: int) -> np.ndarray:
    """One central vertex per connected component (double-sweep approximation), sorted."""
    ncomp, comp = sparse.csgraph.connected_components(adj, directed=False)
    first = np.full(ncomp, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n))
    end_a = _ref_farthest(_ref_distances(adj, first), comp, ncomp)
    dist_a = _ref_distances(adj, end_a)
    end_b = _ref_farthest(dist_a, comp, ncomp)
    dist_b = _ref_distances(adj, end_b)
    ecc = np.maximum(dist_a, dist_b)
    key = ecc * (n + 1) + np.arange(n)
    best = np.full(ncomp, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(best, comp, key)
    return np.sort(best % (n + 1))


def _ref_bfs_order(adj: sparse.csr_matrix, seeds: np.ndarray, n: int) -> np.ndarray:
    """Breadth-first order from a virtual root adjacent to every seed (seeds by increasing id,
    neighbours by increasing id): one linear-time pass over all components."""
    coo = adj.tocoo()
    rows = np.concatenate([coo.row, np.full(len(seeds), n), seeds])
    cols = np.concatenate([coo.col, seeds, np.full(len(seeds), n)])
    big = sparse.coo_matrix(
        (np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n + 1, n + 1)
    ).tocsr()
    big.sort_indices()
    order = sparse.csgraph.breadth_first_order(big, n, directed=False, return_predecessors=False)
    order = order[order != n].astype(np.int64)
    if len(order) != n:  # every vertex is in a component with a seed; guard anyway
        seen = np.zeros(n, dtype=bool)
        seen[order] = True
        order = np.concatenate([order, np.flatnonzero(~seen)])
    return order


_REF_DEPTH_BLOCK = 512
"""Rows relaxed together when computing dependency depths."""


def _ref_depths(term_ptr: np.ndarray, term_row: np.ndarray) -> np.ndarray:
    """Dependency depth of each row, rows given in a topological order (terms point back):
    0 without terms, else 1 + the largest depth of its terms. Blocks of rows are relaxed
    together until stable (chains inside a block are short)."""
    n = len(term_ptr) - 1
    depth = np.zeros(n, dtype=np.int64)
    counts = np.diff(term_ptr)
    owner = np.repeat(np.arange(n), counts)
    for b0 in range(0, n, _REF_DEPTH_BLOCK):
        b1 = min(n, b0 + _REF_DEPTH_BLOCK)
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


def _reference_build_stencils(faces: Faces, n_vertices: int, *, spatial: bool = True) -> Stencils:
    """The prediction structure of a mesh; `spatial=False` gives no prediction at all."""
    n = int(n_vertices)
    if not spatial or faces.count == 0 or n == 0:
        return _ref_no_prediction(n)
    tri = faces.triangulate().astype(np.int64)
    edges = _ref_edges(tri)
    if len(edges) == 0:
        return _ref_no_prediction(n)
    adj = sparse.coo_matrix(
        (np.ones(2 * len(edges), dtype=np.int8), (edges.ravel(), edges[:, ::-1].ravel())),
        shape=(n, n),
    ).tocsr()
    seeds = _ref_central_seeds(adj, n)
    bfs = _ref_bfs_order(adj, seeds, n)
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
    depth = _ref_depths(bptr, pos[tb[:, 1]])[pos]  # per vertex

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


def _ref_no_prediction(n: int) -> Stencils:
    block = max(1, -(-n // 32))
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


# ------------------------------------------------------------------------------ meshes


def _random_mesh(seed: int) -> tuple[Faces, int]:
    """A random polygon soup on V vertices: several patches with shared and non-manifold edges,
    degenerate faces (repeated corners), quads and n-gons, unreferenced vertices, ids shuffled."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 300))
    faces: list[list[int]] = []
    kind = seed % 4
    for _ in range(int(rng.integers(1, 3 * n))):
        if kind == 0:  # soup: anything goes
            size = int(rng.choice([3, 3, 3, 4, 5, 6, 8]))
            faces.append(rng.integers(0, n, size).tolist())
        else:  # local faces (a band of nearby ids), so that components form and grow
            size = int(rng.choice([3, 3, 3, 3, 4, 4, 5, 7]) if kind != 1 else 3)
            base = int(rng.integers(0, n))
            span = int(rng.integers(2, 8))
            faces.append([(base + int(rng.integers(0, span))) % n for _ in range(size)])
    if kind == 2 and faces:  # a fan of many triangles on one edge (> 8 partners)
        a, b = faces[0][0], faces[0][1]
        faces += [[a, b, int(c)] for c in rng.integers(0, n, 12)]
    if kind == 3:  # exact duplicates and reversed copies
        faces += [f[::-1] for f in faces[: len(faces) // 3]] + faces[: len(faces) // 4]
    perm = rng.permutation(n)
    extra = int(rng.integers(0, 5))  # unreferenced vertices beyond the faces' ids
    return Faces.from_lists([perm[f].tolist() for f in faces]), n + extra


def _generated() -> dict[str, tuple[Faces, int, bool]]:
    out: dict[str, tuple[Faces, int, bool]] = {}
    anims = {
        "grid": grid_animation(frames=1),
        "grid-triangles": grid_animation(13, 7, frames=1, polygons=False),
        "grid-isolated": grid_animation(9, 11, frames=1, isolated=3),
        "grid-large": grid_animation(70, 60, frames=1),  # several depth blocks of 512 rows
        "polygons": polygon_animation(frames=1),
        "two-tubes": disconnected_animation(frames=1),
        "tube": tube(1),
        "tube-long": tube(1, rings=200, segments=9),  # long dependency chains
        "tube-permuted": permuted(tube(1, rings=30, segments=11), seed=4),
        "grid-permuted": permuted(grid_animation(20, 17, frames=1, isolated=4), seed=1),
    }
    for name, a in anims.items():
        out[name] = (a.faces, a.vertices, True)
    t = tube(1, rings=5, segments=7)
    out["tube-iid"] = (t.faces, t.vertices, False)
    out["regular-grid"] = (regular_grid(8, 6), 48, True)
    out["single-triangle+isolated"] = (Faces.from_lists([[2, 0, 1]]), 6, True)
    out["no-faces"] = (Faces.from_lists([]), 5, True)
    out["no-vertices"] = (Faces.from_lists([]), 0, True)
    out["only-degenerate"] = (Faces.from_lists([[1, 1, 1], [2, 2, 2, 2]]), 4, True)
    out["degenerate-nonmanifold"] = (
        Faces.from_lists([[0, 1, 1, 2], [0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 2, 2], [4, 5, 6]]),
        8,
        True,
    )
    out["edge-with-12-triangles"] = (Faces.from_lists([[0, 1, k] for k in range(2, 14)]), 15, True)
    out["degenerate-out-of-range"] = (Faces.from_lists([[0, 1, 2], [9, 9, 9], [1, 3, 2]]), 4, True)
    out["isolated-first"] = (Faces.from_lists([[5, 6, 7], [6, 8, 7], [9, 10, 11]]), 12, True)
    rng = np.random.default_rng(0)  # a dense soup: hundreds of tuples and edges per vertex
    soup = [rng.integers(0, 12, int(rng.choice([3, 4, 5]))).tolist() for _ in range(400)]
    out["dense-soup"] = (Faces.from_lists(soup), 14, True)
    for seed in range(160):
        f, n = _random_mesh(seed)
        out[f"random-{seed}"] = (f, n, True)
    return out


MESHES = _generated()
REAL = (
    "horse-gallop",
    "samba",
    "chicken-crossing",
    "horse-collapse",
    "elastic-cow",
    "walking-cat",
)


def _first_frame_faces(seq: str) -> tuple[Faces, int]:
    """Faces and vertex count of a real sequence's first OBJ frame (natural order)."""
    folder = need_data(seq)

    def natural(p):
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]

    first = sorted(folder.glob("*.obj"), key=natural)[0]
    mesh = parse_obj(first.read_bytes(), str(first), want_uvs=False)
    return mesh.faces, len(mesh.positions)


def _assert_same(got: Stencils, want: Stencils) -> None:
    for f in fields(Stencils):
        a, b = getattr(got, f.name), getattr(want, f.name)
        assert a.dtype == np.int64, f"{f.name}: dtype {a.dtype}"
        assert a.shape == b.shape, f"{f.name}: shape {a.shape} != {b.shape}"
        assert np.array_equal(a, b), f"{f.name} differs at {np.flatnonzero(a != b)[:10]}"


# ------------------------------------------------------------------------------ tests


@pytest.mark.parametrize("name", sorted(MESHES))
def test_same_as_reference(name: str) -> None:
    faces, n, spatial = MESHES[name]
    _assert_same(
        build_stencils(faces, n, spatial=spatial),
        _reference_build_stencils(faces, n, spatial=spatial),
    )


@pytest.mark.parametrize("seq", REAL)
def test_same_as_reference_real(seq: str) -> None:
    """Real connectivity (first frame of each sequence in DATA_DIR); skips when it is absent."""
    faces, n = _first_frame_faces(seq)
    _assert_same(build_stencils(faces, n), _reference_build_stencils(faces, n))


@pytest.mark.parametrize("faces", [[[0, 1, 2], [1, 9, 2]], [[0, 1, 2], [1, 2, -1]], [[1, 1, 7]]])
def test_vertex_out_of_range(faces: list[list[int]]) -> None:
    """An edge with a vertex outside [0, V) is a ValueError, as it was (scipy's)."""
    for build in (build_stencils, _reference_build_stencils):
        with pytest.raises(ValueError):
            build(Faces.from_lists(faces), 5)
