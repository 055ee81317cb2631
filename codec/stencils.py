"""Prediction stencils of a mesh: which earlier vertices predict each vertex, in layers.

Every vertex gets a *stencil* computed from the connectivity alone (so the decoder rebuilds it):
vertices are grouped in breadth-first layers from one seed per connected component (a central
vertex, found by a double sweep), and a vertex is predicted only from vertices of earlier layers:
- by the rounded mean of its parallelogram predictions `a + b - c` (a triangle `(v, a, b)` whose
  edge `(a, b)` is shared with a triangle `(a, b, c)`, all of `a, b, c` in earlier layers);
- otherwise by the rounded mean of its earlier-layer neighbours;
- otherwise (layer 0, isolated vertices) by 0.
Polygons are fan-triangulated for this purpose only. `codec/prediction.py` applies them.

docs/format.md §6.4 is normative: the arrays decide the bitstream. They are built by numba
kernels over CSR arrays in time linear in the mesh size (plus small per-vertex sorts), each
kernel naming the step of §6.4 it implements; tests/test_stencils.py checks them against the
original scipy/numpy implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from codec.animation import Faces
from codec.jit import kernel


@dataclass(frozen=True)
class Stencils:
    """Prediction structure of a mesh.

    order: `(V,)` vertex ids in processing order (layer by layer, visiting order within one).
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


MAX_PARTNERS = 8
"""Corners per edge that serve as parallelogram partners (the first ones in corner order)."""


@kernel
def _sort_run(a: np.ndarray, s: int, e: int) -> None:
    """Sort `a[s:e]` in place (insertion sort for the usual short runs)."""
    if e - s > 32:
        a[s:e].sort()
        return
    for i in range(s + 1, e):
        x = a[i]
        j = i
        while j > s and a[j - 1] > x:
            a[j] = a[j - 1]
            j -= 1
        a[j] = x


@kernel
def _edges(tri: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """The undirected edges `{a, b}` (a != b) of the triangles `(F, 3)`, sorted by
    `(min, max)` and without duplicates: `lo (E,)`, `hi (E,)`, and `tedge (F, 3)`, the id of
    edge `(tri[t, k], tri[t, (k + 1) % 3])` (-1 if both ends are equal). False if an edge has a
    vertex outside `[0, n)` (then nothing else is meaningful)."""
    f = tri.shape[0]
    tedge = np.full((f, 3), -1, np.int64)
    cnt = np.zeros(n + 1, np.int64)
    for t in range(f):
        for k in range(3):
            a, b = tri[t, k], tri[t, (k + 1) % 3]
            if a != b:
                if a < 0 or b < 0 or a >= n or b >= n:
                    return cnt[:0], cnt[:0], tedge, False
                cnt[min(a, b) + 1] += 1
    for v in range(n):
        cnt[v + 1] += cnt[v]
    far = np.empty(cnt[n], np.int64)  # the larger end, by the smaller end
    origin = np.empty(cnt[n], np.int64)  # 3 t + k
    fill = cnt[:-1].copy()
    for t in range(f):
        for k in range(3):
            a, b = tri[t, k], tri[t, (k + 1) % 3]
            if a != b:
                i = fill[min(a, b)]
                far[i] = max(a, b)
                origin[i] = 3 * t + k
                fill[min(a, b)] = i + 1
    lo = np.empty(cnt[n], np.int64)
    hi = np.empty(cnt[n], np.int64)
    flat = tedge.reshape(-1)
    m = 0
    for v in range(n):
        s, e = cnt[v], cnt[v + 1]
        if e - s > 32:
            o = np.argsort(far[s:e])
            far[s:e], origin[s:e] = far[s:e][o], origin[s:e][o]
        else:  # insertion sort: a vertex has a few edges
            for i in range(s + 1, e):
                x, y = far[i], origin[i]
                j = i
                while j > s and far[j - 1] > x:
                    far[j], origin[j] = far[j - 1], origin[j - 1]
                    j -= 1
                far[j], origin[j] = x, y
        for i in range(s, e):
            if i == s or far[i] != far[i - 1]:
                lo[m], hi[m] = v, far[i]
                m += 1
            flat[origin[i]] = m - 1
    return lo[:m].copy(), hi[:m].copy(), tedge, True


@kernel
def _adjacency(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Neighbour lists of the sorted unique edges: CSR `ptr (n + 1,)`, `nbr (2E,)`, each row
    increasing (filling in edge order puts a row's smaller neighbours first, both runs
    increasing)."""
    ptr = np.zeros(n + 1, np.int64)
    for e in range(len(lo)):
        ptr[lo[e] + 1] += 1
        ptr[hi[e] + 1] += 1
    for v in range(n):
        ptr[v + 1] += ptr[v]
    nbr = np.empty(ptr[n], np.int64)
    fill = ptr[:-1].copy()
    for e in range(len(lo)):
        a, b = lo[e], hi[e]
        nbr[fill[a]] = b
        fill[a] += 1
        nbr[fill[b]] = a
        fill[b] += 1
    return ptr, nbr


@kernel
def _bfs(
    ptr: np.ndarray, nbr: np.ndarray, dist: np.ndarray, queue: np.ndarray, head: int, tail: int
) -> int:
    """Run a FIFO breadth-first search until its queue `queue[head:tail]` is empty: each
    unvisited neighbour (`dist == -1`, neighbours in row order) gets `dist + 1` and is
    appended. Returns the new tail. `queue` has a spare slot: appends are branch-free (the
    slot is written every time, the tail advances only for a new vertex)."""
    while head < tail:
        v = queue[head]
        head += 1
        d = dist[v] + 1
        for j in range(ptr[v], ptr[v + 1]):
            u = nbr[j]
            du = dist[u]
            fresh = du < 0
            queue[tail] = u
            dist[u] = d if fresh else du
            tail += fresh
    return tail


@kernel
def _distances(
    ptr: np.ndarray, nbr: np.ndarray, sources: np.ndarray, dist: np.ndarray, queue: np.ndarray
) -> None:
    """Hop distance to the nearest of `sources` (distinct) into `dist (V,)`, -1 where
    unreachable; `queue (V + 1,)` is scratch."""
    dist[:] = -1
    for i in range(len(sources)):
        dist[sources[i]] = 0
        queue[i] = sources[i]
    _bfs(ptr, nbr, dist, queue, 0, len(sources))


@kernel
def _farthest(dist: np.ndarray, comp: np.ndarray, ncomp: int) -> np.ndarray:
    """Per component, the vertex farthest from the sources (lowest id on ties)."""
    far = np.full(ncomp, -1, np.int64)
    best = np.full(ncomp, -1, np.int64)
    for v in range(len(dist)):
        c = comp[v]
        if dist[v] > best[c]:
            best[c] = dist[v]
            far[c] = v
    return far


@kernel
def _central_seeds(ptr: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """One central vertex per connected component (double sweep, §6.4 step 3), increasing."""
    n = len(ptr) - 1
    comp = np.empty(n, np.int64)
    dist = np.full(n, -1, np.int64)  # from each component's lowest id
    queue = np.empty(n + 1, np.int64)
    ncomp = 0
    tail = 0
    for f in range(n):  # components in order of their lowest id
        if dist[f] >= 0:
            continue
        head = tail
        dist[f] = 0
        queue[tail] = f
        tail = _bfs(ptr, nbr, dist, queue, head, tail + 1)
        for i in range(head, tail):
            comp[queue[i]] = ncomp
        ncomp += 1
    end_a = _farthest(dist, comp, ncomp)
    dist_a = np.empty(n, np.int64)
    _distances(ptr, nbr, end_a, dist_a, queue)
    end_b = _farthest(dist_a, comp, ncomp)
    _distances(ptr, nbr, end_b, dist, queue)
    seeds = np.full(ncomp, -1, np.int64)
    best = np.empty(ncomp, np.int64)
    for v in range(n):
        c = comp[v]
        ecc = max(dist_a[v], dist[v])
        if seeds[c] < 0 or ecc < best[c]:
            best[c] = ecc
            seeds[c] = v
    seeds.sort()
    return seeds


@kernel
def _visit_order(ptr: np.ndarray, nbr: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """`pos (V,)`: place of each vertex in the breadth-first order from a virtual root whose
    neighbours are the seeds (FIFO, neighbours in increasing id; §6.4 step 4)."""
    n = len(ptr) - 1
    dist = np.full(n, -1, np.int64)
    queue = np.empty(n + 1, np.int64)
    for i in range(len(seeds)):
        dist[seeds[i]] = 0
        queue[i] = seeds[i]
    _bfs(ptr, nbr, dist, queue, 0, len(seeds))
    pos = np.empty(n, np.int64)
    pos[queue[:n]] = np.arange(n)
    return pos


@kernel
def _row_less(x: np.ndarray, i: int, j: int) -> bool:
    """Row i of `x (K, 3)` before row j, lexicographically."""
    for c in range(3):
        if x[i, c] != x[j, c]:
            return x[i, c] < x[j, c]
    return False


@kernel
def _unique_rows(x: np.ndarray, s: int, e: int) -> int:
    """Sort the rows `x[s:e]` of `x (K, 3)` lexicographically in place and drop repeats;
    returns the new end."""
    if e - s <= 32:  # insertion sort: the usual few tuples per vertex
        for i in range(s + 1, e):
            j = i
            while j > s and _row_less(x, j, j - 1):
                for c in range(3):
                    x[j, c], x[j - 1, c] = x[j - 1, c], x[j, c]
                j -= 1
    else:  # stable sorts by the last column, then the middle, then the first
        o = np.argsort(x[s:e, 2], kind="mergesort")
        o = o[np.argsort(x[s:e, 1][o], kind="mergesort")]
        o = o[np.argsort(x[s:e, 0][o], kind="mergesort")]
        x[s:e] = x[s:e][o]
    out = s
    for i in range(s, e):
        if i == s or _row_less(x, out - 1, i):
            for c in range(3):
                x[out, c] = x[i, c]
            out += 1
    return out


@kernel
def _parallelograms(
    tri: np.ndarray, tedge: np.ndarray, n_edges: int, pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's distinct tuples `(v, a, b, c)` (§6.4 step 5): CSR by v, `tptr (V + 1,)`
    and `cab (P, 3)` holding `(c, a, b)`, each row sorted."""
    n = len(pos)
    good = np.empty(tri.shape[0], np.int64)  # triangles without a repeated vertex
    m = 0
    for t in range(tri.shape[0]):
        x, y, z = tri[t, 0], tri[t, 1], tri[t, 2]
        if x != y and y != z and x != z:
            good[m] = t
            m += 1
    # Partners: the vertices of each edge's first corners, corners in §6.4 order (rotation r
    # of every good triangle, r = 0, 1, 2); corner (v, a, b) = rotation r is opposite the
    # triangle's edge (r + 1) % 3.
    eptr = np.zeros(n_edges + 1, np.int64)
    for r in range(3):
        for i in range(m):
            e = tedge[good[i], (r + 1) % 3]
            if eptr[e + 1] < MAX_PARTNERS:
                eptr[e + 1] += 1
    for e in range(n_edges):
        eptr[e + 1] += eptr[e]
    partner = np.empty(eptr[-1], np.int64)
    efill = eptr[:-1].copy()
    for r in range(3):
        for i in range(m):
            t = good[i]
            e = tedge[t, (r + 1) % 3]
            if efill[e] < eptr[e + 1]:
                partner[efill[e]] = tri[t, r]
                efill[e] += 1
    # Only the corner at a triangle's last-visited vertex has a and b earlier: its rotation,
    # and room for its tuples (partner list + 1 spare row for branch-free appends) at v.
    last = np.empty(m, np.int64)
    room = np.zeros(n + 1, np.int64)
    for i in range(m):
        t = good[i]
        r = 0
        if pos[tri[t, 1]] > pos[tri[t, r]]:
            r = 1
        if pos[tri[t, 2]] > pos[tri[t, r]]:
            r = 2
        last[i] = r
        e = tedge[t, (r + 1) % 3]
        room[tri[t, r] + 1] += eptr[e + 1] - eptr[e]
    for v in range(n):
        room[v + 1] += room[v] + (room[v + 1] > 0)
    cab = np.empty((room[n] + 1, 3), np.int64)
    fill = room[:-1].copy()
    for i in range(m):
        t, r = good[i], last[i]
        v, a, b = tri[t, r], tri[t, (r + 1) % 3], tri[t, (r + 2) % 3]
        pv = pos[v]
        e = tedge[t, (r + 1) % 3]
        q = fill[v]
        for j in range(eptr[e], eptr[e + 1]):
            c = partner[j]
            cab[q, 0], cab[q, 1], cab[q, 2] = c, a, b
            q += (c != v) & (pos[c] < pv)
        fill[v] = q
    tptr = np.zeros(n + 1, np.int64)
    out = 0
    for v in range(n):  # sort and deduplicate each vertex's tuples, compact in place
        stop = _unique_rows(cab, room[v], fill[v])
        for i in range(room[v], stop):
            for c in range(3):
                cab[out, c] = cab[i, c]
            out += 1
        tptr[v + 1] = out
    return tptr, cab[:out].copy()


@kernel
def _layers(
    ptr: np.ndarray, nbr: np.ndarray, pos: np.ndarray, tptr: np.ndarray, cab: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dependency depths (§6.4 step 7) in one pass over the visiting order: `order (V,)`
    sorted by `(depth, pos)`, `rank (V,)`, `layer_start (L + 1,)`; and each vertex's earlier
    neighbours, CSR in visiting order: `eptr (V + 1,)`, `earlier (E,)` (one end per edge)."""
    n = len(ptr) - 1
    bfs = np.empty(n, np.int64)
    bfs[pos] = np.arange(n)
    depth = np.zeros(n, np.int64)
    eptr = np.zeros(n + 1, np.int64)
    earlier = np.empty(len(nbr) // 2 + 1, np.int64)  # + 1: branch-free appends
    q = 0
    top = 0
    for i in range(n):  # dependencies come earlier in this order
        v = bfs[i]
        d = -1
        for j in range(ptr[v], ptr[v + 1]):  # mean terms and fallback terms
            u = nbr[j]
            before = pos[u] < i
            earlier[q] = u
            q += before
            du = depth[u]
            d = du if before & (du > d) else d
        eptr[i + 1] = q
        for j in range(tptr[v], tptr[v + 1]):  # a and b are neighbours; c may not be
            d = max(d, depth[cab[j, 0]])
        depth[v] = d + 1
        top = max(top, d + 1)
    layer_start = np.zeros(top + 2, np.int64)
    for v in range(n):
        layer_start[depth[v] + 1] += 1
    for d in range(top + 1):
        layer_start[d + 1] += layer_start[d]
    fill = layer_start[:-1].copy()
    order = np.empty(n, np.int64)
    rank = np.empty(n, np.int64)
    for v in bfs:  # counting sort by depth, stable in pos
        i = fill[depth[v]]
        order[i] = v
        rank[v] = i
        fill[depth[v]] = i + 1
    return order, rank, layer_start, eptr, earlier[:q]


@kernel
def _rows(
    order: np.ndarray,
    rank: np.ndarray,
    pos: np.ndarray,
    eptr: np.ndarray,
    earlier: np.ndarray,
    tptr: np.ndarray,
    cab: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Rows in processing order (§6.4 steps 5, 6, 8): `term_ptr (V + 1,)`, `term_row`,
    `term_weight`, `divisor (V,)`, `mean_ptr (V + 1,)`, `mean_row`, `mean_div (V,)`;
    a row's terms by increasing rank, `+1` before `-1` on a tie."""
    n = len(order)
    term_ptr = np.zeros(n + 1, np.int64)
    mean_ptr = np.zeros(n + 1, np.int64)
    divisor = np.empty(n, np.int64)
    mean_div = np.empty(n, np.int64)
    for i in range(n):
        v = order[i]
        ne = eptr[pos[v] + 1] - eptr[pos[v]]
        nt = tptr[v + 1] - tptr[v]
        mean_div[i] = ne
        divisor[i] = nt if nt else ne
        term_ptr[i + 1] = term_ptr[i] + (3 * nt if nt else ne)
        mean_ptr[i + 1] = mean_ptr[i] + ne
    key = np.empty(term_ptr[n], np.int64)  # 2 * rank, + 1 for a -1 weight
    mean_row = np.empty(mean_ptr[n], np.int64)
    for i in range(n):
        v = order[i]
        q = mean_ptr[i]
        for j in range(eptr[pos[v]], eptr[pos[v] + 1]):
            mean_row[q] = rank[earlier[j]]
            q += 1
        _sort_run(mean_row, mean_ptr[i], q)
        q = term_ptr[i]
        if tptr[v + 1] > tptr[v]:
            for j in range(tptr[v], tptr[v + 1]):
                key[q] = 2 * rank[cab[j, 1]]
                key[q + 1] = 2 * rank[cab[j, 2]]
                key[q + 2] = 2 * rank[cab[j, 0]] + 1
                q += 3
            _sort_run(key, term_ptr[i], q)
        else:  # the mean terms, already sorted
            for j in range(mean_ptr[i], mean_ptr[i + 1]):
                key[q] = 2 * mean_row[j]
                q += 1
    term_row = key >> 1
    term_weight = 1 - 2 * (key & 1)
    return term_ptr, term_row, term_weight, divisor, mean_ptr, mean_row, mean_div


@kernel
def _stencil_arrays(tri: np.ndarray, n: int) -> tuple[int, tuple[np.ndarray, ...]]:
    """Steps 2-8 of §6.4 on the triangles `(F, 3)`: status 0 and the ten Stencils arrays in
    field order; status 1 if an edge has a vertex outside `[0, n)`, 2 without edges (then
    the arrays are empty)."""
    lo, hi, tedge, ok = _edges(tri, n)
    if not ok or len(lo) == 0:
        e = np.zeros(0, np.int64)
        return (1 if not ok else 2), (e, e, e, e, e, e, e, e, e, e)
    ptr, nbr = _adjacency(lo, hi, n)
    pos = _visit_order(ptr, nbr, _central_seeds(ptr, nbr))
    tptr, cab = _parallelograms(tri, tedge, len(lo), pos)
    order, rank, layer_start, eptr, earlier = _layers(ptr, nbr, pos, tptr, cab)
    term_ptr, term_row, term_weight, divisor, mean_ptr, mean_row, mean_div = _rows(
        order, rank, pos, eptr, earlier, tptr, cab
    )
    return 0, (
        order,
        rank,
        layer_start,
        term_ptr,
        term_row,
        term_weight,
        divisor,
        mean_ptr,
        mean_row,
        mean_div,
    )


def build_stencils(faces: Faces, n_vertices: int, *, spatial: bool = True) -> Stencils:
    """The prediction structure of a mesh (docs/format.md §6.4); `spatial=False` gives no
    prediction at all. Raises ValueError if an edge has a vertex outside `[0, n_vertices)`."""
    n = int(n_vertices)
    if not spatial or faces.count == 0 or n == 0:
        return _no_prediction(n)
    tri = np.ascontiguousarray(faces.triangulate(), dtype=np.int64)
    status, arrays = _stencil_arrays(tri, n)
    if status == 1:
        raise ValueError(f"a face has a vertex outside [0, {n})")
    if status == 2:
        return _no_prediction(n)
    return Stencils(*arrays)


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
