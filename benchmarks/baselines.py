"""Baseline mesh-animation coders, every byte counted, each with a real decoder.

Every baseline returns `(n_bytes, decoded)` where `decoded` is `(T, V, 3)` float32 decoded
from the very bytes that were counted. Each stream holds a small header (uvarints T and V,
parameters), the connectivity (`codec.connectivity.encode_connectivity` when importable, else
xz preset 9 of the int32 face arrays; see `connectivity_method()`), and all side info.

* PCA (Alexa & Mueller 2000; Karni & Gotsman 2004; with the basis prediction of Vasa & Skala's
  Coddyac 2007 as an option) -- `pca_baseline(anim, kg_target)` runs the joint parameter search.
* temporal delta + xz / + zstd -- `delta_baseline(anim, rel_step, compressor)`.
* Draco per frame (DracoPy, compression level 10) -- `draco_baseline(anim, eff_bits)`.

`bisect_to_kg(fn, anim, kg_target, lo, hi)` finds the smallest stream with KG <= target for a
one-parameter coder whose quality grows with the parameter.
"""

from __future__ import annotations

import lzma
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import zstandard
from scipy.sparse.csgraph import breadth_first_order

from benchmarks.entropy import (
    ZSTD_LEVEL,
    Method,
    pack_ints,
    read_uvarint,
    unpack_ints,
    write_uvarint,
    xz_compress,
)
from codec.animation import Animation, Faces
from codec.metrics import kg_error

Coder = Callable[[Animation, float], tuple[int, np.ndarray]]


# ====================================================================== common container
def connectivity_method() -> str:
    """Which connectivity coder the baselines use: 'codec.connectivity' or 'xz'."""
    try:
        from codec.connectivity import encode_connectivity  # noqa: F401
    except ImportError:
        return "xz"
    return "codec.connectivity"


_FACE_CACHE: dict[tuple[int, int], tuple[Faces, bytes]] = {}


def encode_faces(faces: Faces, vertices: int) -> bytes:
    """Connectivity bytes: codec.connectivity (with uvarint F and corner count) if importable,
    else xz -9 of the int32 arrays. Memoised per Faces object (searches re-encode it often)."""
    key = (id(faces), vertices)
    hit = _FACE_CACHE.get(key)
    if hit is not None and hit[0] is faces:
        return hit[1]
    data = _encode_faces(faces, vertices)
    _FACE_CACHE[key] = (faces, data)
    return data


def _encode_faces(faces: Faces, vertices: int) -> bytes:
    if connectivity_method() == "codec.connectivity":
        from codec.connectivity import encode_connectivity

        head = bytearray(b"\x01")
        write_uvarint(head, faces.count)
        write_uvarint(head, len(faces.indices))
        return bytes(head) + bytes(encode_connectivity(faces, vertices))
    head = bytearray()
    write_uvarint(head, faces.count)
    tri = bool(faces.is_triangles)
    head.append(1 if tri else 0)
    raw = faces.indices.astype("<i4").tobytes()
    if not tri:
        raw = faces.sizes.astype("<i4").tobytes() + raw
    return b"\x00" + bytes(head) + lzma.compress(raw, preset=9)


def decode_faces(data: bytes | memoryview, vertices: int) -> Faces:
    """Inverse of `encode_faces`."""
    buf = memoryview(data)
    if buf[0] == 1:
        from codec.connectivity import decode_connectivity

        nf, pos = read_uvarint(buf, 1)
        nc, pos = read_uvarint(buf, pos)
        out: Faces = decode_connectivity(bytes(buf[pos:]), vertices, nf, nc)
        return out
    n, pos = read_uvarint(buf, 1)
    tri = buf[pos] == 1
    raw = lzma.decompress(bytes(buf[pos + 1 :]))
    arr = np.frombuffer(raw, dtype="<i4").astype(np.int64)
    if tri:
        return Faces(arr, np.full(n, 3, dtype=np.int64))
    return Faces(arr[n:], arr[:n])


def _container(anim: Animation, tag: bytes, body: bytes) -> bytes:
    """tag (2 B) | uvarint T | uvarint V | uvarint len(conn) | conn | body."""
    out = bytearray(tag)
    write_uvarint(out, anim.frames)
    write_uvarint(out, anim.vertices)
    conn = encode_faces(anim.faces, anim.vertices)
    write_uvarint(out, len(conn))
    return bytes(out) + conn + body


def _open_container(data: bytes) -> tuple[bytes, int, int, Faces, memoryview]:
    buf = memoryview(data)
    tag = bytes(buf[:2])
    t, pos = read_uvarint(buf, 2)
    v, pos = read_uvarint(buf, pos)
    n, pos = read_uvarint(buf, pos)
    faces = decode_faces(buf[pos : pos + n], v)
    return tag, t, v, faces, buf[pos + n :]


# ====================================================================== search helper
@dataclass
class Point:
    """One evaluated operating point of a coder."""

    param: float
    n_bytes: int
    kg: float


@dataclass
class SearchResult:
    """Outcome of `bisect_to_kg`: the best feasible point (or None) and every evaluation."""

    best: Point | None
    evaluated: list[Point] = field(default_factory=list)
    decoded: np.ndarray | None = None


def bisect_to_kg(
    fn: Coder,
    anim: Animation,
    kg_target: float,
    lo: float,
    hi: float,
    *,
    integer: bool = False,
    log: bool = True,
    scan: int = 7,
    iters: int = 10,
    rel_tol: float = 0.003,
    distortion: Callable[[Animation, float], float] | None = None,
    memo: dict[float, tuple[Point, np.ndarray | None]] | None = None,
) -> SearchResult:
    """Smallest `fn(anim, p)` stream with KG <= `kg_target`, p in [lo, hi].

    Quality must grow (KG fall) with p, but only roughly: the range is first scanned at `scan`
    points, then every infeasible->feasible transition of the scan is bisected (`iters` steps,
    or until KG is within `rel_tol` of the target). If `distortion(anim, p) -> KG %` is given
    it is used for the search and `fn` is called only on the final candidates (for coders
    whose size falls monotonically with p). `memo` (param -> (point, decoded)) carries
    full evaluations across calls on the same animation and coder, e.g. several targets.
    Returns all evaluations for R-D plots.
    """
    res = SearchResult(None)
    cache: dict[float, Point] = {}
    decoded: dict[float, np.ndarray] = {}

    def ev(p: float, full: bool) -> Point:
        if integer:
            p = float(round(p))
        if p in cache and (cache[p].n_bytes >= 0 or not full):
            return cache[p]
        if memo is not None and p in memo:
            pt, dec0 = memo[p]
            if dec0 is not None:
                decoded[p] = dec0
            cache[p] = pt
            return pt
        if distortion is not None and not full:
            pt = Point(p, -1, float(distortion(anim, p)))
        else:
            n, dec = fn(anim, p)
            pt = Point(p, n, kg_error(anim.positions, dec))
            decoded[p] = dec
            res.evaluated.append(pt)
            if memo is not None:
                memo[p] = (pt, dec)
        cache[p] = pt
        return pt

    if log:
        grid = np.exp(np.linspace(math.log(lo), math.log(hi), scan))
    else:
        grid = np.linspace(lo, hi, scan)
    if integer:
        grid = np.unique(np.round(grid))
    pts = [ev(float(p), distortion is None) for p in grid]
    finals: list[float] = [pts[i].param for i in range(len(pts)) if pts[i].kg <= kg_target]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        if a.kg > kg_target >= b.kg:
            x0, x1 = a.param, b.param
            for _ in range(iters):
                if integer and x1 - x0 <= 1:
                    break
                xm = math.sqrt(x0 * x1) if log and not integer else 0.5 * (x0 + x1)
                pm = ev(xm, distortion is None)
                if pm.kg <= kg_target:
                    x1 = pm.param
                    if kg_target - pm.kg <= rel_tol * kg_target:
                        break
                else:
                    x0 = pm.param
            finals.append(x1)
    feas: list[Point] = []
    for p in sorted(set(finals)):
        pt = ev(p, True)
        if pt.kg <= kg_target:
            feas.append(pt)
    if distortion is not None and len(feas) > 1:
        # size is monotone in p for these coders: the smallest feasible p suffices
        feas = [min(feas, key=lambda q: q.param)]
    if feas:
        res.best = min(feas, key=lambda q: q.n_bytes)
        res.decoded = decoded[res.best.param]
    return res


# ====================================================================== PCA
@dataclass(frozen=True)
class PCAParams:
    """PCA operating point.

    layout: 'T3V' (rows = frames, basis vectors of length 3V) or '3TV' (rows = frame x coord,
    basis vectors of length V). center: remove the per-frame centroid first (coded as three
    coefficient series on a fixed constant basis). K: components. q_coef: coefficient step;
    q_basis: basis step before scaling, basis vector k uses step q_basis / s_k**beta (s_k its
    singular value). spatial: predict basis ints from already-decoded mesh neighbours.
    """

    layout: str = "T3V"
    center: bool = True
    K: int = 16
    q_coef: float = 1e-3
    q_basis: float = 1e-3
    beta: float = 1.0
    spatial: bool = True


_LAYOUTS = ("T3V", "3TV")


def _to_matrix(a: np.ndarray, layout: str) -> np.ndarray:
    t, v, _ = a.shape
    if layout == "T3V":
        return a.reshape(t, 3 * v)
    return a.transpose(0, 2, 1).reshape(3 * t, v)


def _from_matrix(m: np.ndarray, layout: str, t: int, v: int) -> np.ndarray:
    if layout == "T3V":
        return m.reshape(t, v, 3)
    return m.reshape(t, 3, v).transpose(0, 2, 1)


@dataclass
class _Traversal:
    """BFS vertex order and, per vertex, the neighbours that come earlier in that order."""

    order: np.ndarray
    earlier: sp.csr_matrix  # (V, V) 0/1, row i: earlier neighbours of i
    counts: np.ndarray  # (V,) number of earlier neighbours


def _traversal(faces: Faces, v: int) -> _Traversal:
    tri = faces.triangulate()
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(v, v)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.int64).tocsr()
    rank = np.full(v, -1, dtype=np.int64)
    order: list[np.ndarray] = []
    n = 0
    for s in range(v):
        if rank[s] >= 0:
            continue
        comp = breadth_first_order(adj, s, directed=False, return_predecessors=False)
        rank[comp] = np.arange(n, n + len(comp))
        n += len(comp)
        order.append(comp)
    ordr = np.concatenate(order)
    coo = adj.tocoo()
    keep = rank[coo.col] < rank[coo.row]
    earlier = sp.csr_matrix(
        (np.ones(int(keep.sum()), dtype=np.int64), (coo.row[keep], coo.col[keep])), shape=(v, v)
    )
    return _Traversal(ordr, earlier, np.asarray(earlier.sum(axis=1)).ravel())


def _nbr_pred(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Rounded (half up) mean of earlier neighbours, 0 where there are none. sums (V, C)."""
    c = np.maximum(counts, 1)[:, None]
    pred = np.floor_divide(2 * sums + c, 2 * c)
    pred[counts == 0] = 0
    return pred


def _spatial_residual(q: np.ndarray, tr: _Traversal) -> np.ndarray:
    """Residual of ints `q` (V, C) against the neighbour-mean prediction."""
    return q - _nbr_pred(tr.earlier @ q, tr.counts)


def _spatial_restore(r: np.ndarray, tr: _Traversal) -> np.ndarray:
    """Inverse of `_spatial_residual` (sequential over the BFS order, vectorised over C)."""
    q = np.zeros_like(r)
    ip, ix = tr.earlier.indptr, tr.earlier.indices
    for i in tr.order:
        nb = ix[ip[i] : ip[i + 1]]
        if len(nb):
            s = q[nb].sum(axis=0)
            c = len(nb)
            q[i] = r[i] + (2 * s + c) // (2 * c)
        else:
            q[i] = r[i]
    return q


def _temporal_residual(x: np.ndarray, order: int) -> np.ndarray:
    """Integer linear prediction along axis 0: order 0 (none), 1 (previous), 2 (linear)."""
    r = x.copy()
    if order >= 1 and len(x) > 1:
        r[1:] = x[1:] - x[:-1]
    if order >= 2 and len(x) > 2:
        r[2:] = x[2:] - 2 * x[1:-1] + x[:-2]
    return r


def _temporal_restore(r: np.ndarray, order: int) -> np.ndarray:
    x = r.copy()
    if order == 0 or len(x) < 2:
        return x
    x[1] = r[1] + x[0]
    for t in range(2, len(x)):
        x[t] = r[t] + (x[t - 1] if order == 1 else 2 * x[t - 1] - x[t - 2])
    return x


def _best_temporal(series: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column of `series` (T, n) the prediction order (0..2) with least L1 residual."""
    res = np.stack([_temporal_residual(series, o) for o in range(3)])  # (3, T, n)
    orders = np.argmin(np.abs(res).sum(axis=1), axis=0)
    return orders, res[orders, :, np.arange(series.shape[1])].T


def _pack_orders(orders: np.ndarray) -> bytes:
    """2 bits per entry."""
    o = np.zeros(4 * ((len(orders) + 3) // 4), dtype=np.uint8)
    o[: len(orders)] = orders
    o4 = o.reshape(-1, 4)
    return bytes((o4[:, 0] | (o4[:, 1] << 2) | (o4[:, 2] << 4) | (o4[:, 3] << 6)).astype(np.uint8))


def _unpack_orders(buf: bytes | memoryview, n: int) -> np.ndarray:
    b = np.frombuffer(bytes(buf), dtype=np.uint8)
    o = np.stack([(b >> s) & 3 for s in (0, 2, 4, 6)], axis=1).ravel()
    return o[:n].astype(np.int64)


class PCAModel:
    """SVD of one animation in one layout, reused across parameter points of a search."""

    def __init__(self, anim: Animation, layout: str, center: bool) -> None:
        if layout not in _LAYOUTS:
            raise ValueError(f"layout must be one of {_LAYOUTS}")
        self.anim = anim
        self.layout = layout
        self.center = center
        self.a = np.asarray(anim.positions, dtype=np.float64)
        t, v, _ = self.a.shape
        self.t, self.v = t, v
        self.g = self.a.mean(axis=1)  # (T, 3) centroids
        self.den = float(np.sqrt(np.sum((self.a - self.g[:, None, :]) ** 2)))
        self.amat = np.ascontiguousarray(_to_matrix(self.a, layout))
        base = self.amat - self._gmat(self.g) if center else self.amat
        _, s, vt = np.linalg.svd(base, full_matrices=False)
        self.s = s
        self.vt = vt
        self.kmax = len(s)
        tail = np.concatenate([np.cumsum((s**2)[::-1])[::-1], [0.0]])
        self.trunc_kg = 100 * np.sqrt(tail) / self.den  # KG of keeping K comps, exactly

    def _gmat(self, g: np.ndarray) -> np.ndarray:
        """Centroids `(T, 3)` broadcast to the matrix layout."""
        if self.layout == "T3V":
            return np.tile(g, (1, self.v))
        return g.reshape(-1, 1)

    def _solve(self, p: PCAParams) -> tuple[dict[str, np.ndarray], float]:
        """Integers at operating point `p` (closed loop) and the squared error ||A - A~||^2."""
        v = self.v
        out: dict[str, np.ndarray] = {}
        m = self.amat
        if self.center:
            gq = np.rint(self.g * (math.sqrt(v) / p.q_coef))
            out["centroid"] = gq.astype(np.int64)  # (T, 3)
            m = m - self._gmat(gq * (p.q_coef / math.sqrt(v)))
        k = min(p.K, self.kmax)
        steps = (p.q_basis / np.maximum(self.s[:k], 1e-300) ** p.beta).astype(np.float32)
        steps = np.maximum(steps, np.float32(1e-30))
        st64 = steps[:, None].astype(np.float64)
        pb = np.rint(self.vt[:k] / st64)
        live = np.any(pb != 0, axis=1)
        pb, steps, st64 = pb[live], steps[live], st64[live]
        b = pb * st64
        m2 = float(np.vdot(m, m))
        if len(b):
            mb = m @ b.T  # (rows, k)
            gram = b @ b.T
            try:
                c = np.linalg.solve(gram, mb.T).T
            except np.linalg.LinAlgError:
                c = np.full(mb.shape, np.nan)
            if not np.all(np.isfinite(c)):  # coarse steps made basis vectors dependent
                c = np.linalg.lstsq(gram, mb.T, rcond=None)[0].T
            pc = np.rint(c / p.q_coef)
            if not np.all(np.abs(pc) < 2**40):  # unusable operating point
                pc = np.zeros_like(pc)
                out["steps"], out["basis"], out["coef"] = steps, pb.astype(np.int64), \
                    pc.astype(np.int64)
                return out, float("inf")
            cq = pc * p.q_coef
            err2 = m2 - 2 * float(np.vdot(cq, mb)) + float(np.vdot(cq.T @ cq, gram))
        else:
            pc = np.zeros((m.shape[0], 0))
            err2 = m2
        out["steps"] = steps
        out["basis"] = pb.astype(np.int64)  # (k, L)
        out["coef"] = pc.astype(np.int64)  # (rows, k)
        return out, max(err2, 0.0)

    def quantize(self, p: PCAParams) -> dict[str, np.ndarray]:
        """Integer representation of the animation at operating point `p` (closed loop)."""
        return self._solve(p)[0]

    def reconstruct(self, q: dict[str, np.ndarray], p: PCAParams) -> np.ndarray:
        return _reconstruct(q, p, self.layout, self.center, self.t, self.v)

    def kg(self, p: PCAParams) -> float:
        """KG % at `p`, from the normal equations (no reconstruction)."""
        return 100 * math.sqrt(self._solve(p)[1]) / self.den


def _reconstruct(
    q: dict[str, np.ndarray], p: PCAParams, layout: str, center: bool, t: int, v: int
) -> np.ndarray:
    b = q["basis"] * q["steps"][:, None].astype(np.float64)
    m = (q["coef"] * p.q_coef) @ b if len(b) else np.zeros((t, 3 * v) if layout == "T3V" else
                                                          (3 * t, v))
    a = _from_matrix(m, layout, t, v)
    if center:
        a = a + (q["centroid"] * (p.q_coef / math.sqrt(v)))[:, None, :]
    return a


def _coef_series(coef: np.ndarray, layout: str, t: int) -> np.ndarray:
    """Coefficient ints as (T, n) time series."""
    if layout == "T3V":
        return coef
    k = coef.shape[1]
    return coef.reshape(t, 3 * k)  # rows (t, c) -> columns (c, k) interleaved per frame


def _basis_channels(basis: np.ndarray, layout: str, v: int) -> np.ndarray:
    """Basis ints as (V, n) per-vertex channels."""
    if layout == "T3V":
        k = basis.shape[0]
        return basis.reshape(k, v, 3).transpose(1, 0, 2).reshape(v, 3 * k)
    return basis.T.copy()


def pca_encode(
    anim: Animation,
    p: PCAParams,
    *,
    model: PCAModel | None = None,
    methods: Sequence[Method] | None = None,
    traversal: _Traversal | None = None,
) -> bytes:
    """Encode `anim` at operating point `p`; the full stream (header, faces, side info)."""
    mdl = model or PCAModel(anim, p.layout, p.center)
    q = mdl.quantize(p)
    t, v = mdl.t, mdl.v
    k = len(q["steps"])
    head = bytearray()
    head.append((_LAYOUTS.index(p.layout)) | (int(p.center) << 1) | (int(p.spatial) << 2))
    write_uvarint(head, k)
    head += struct.pack("<d", p.q_coef)
    head += q["steps"].astype("<f4").tobytes()
    series = [_coef_series(q["coef"], p.layout, t)]
    if p.center:
        series.insert(0, q["centroid"])
    ser = np.concatenate(series, axis=1) if series else np.zeros((t, 0), dtype=np.int64)
    orders, res = _best_temporal(ser)
    head += _pack_orders(orders)
    chans = _basis_channels(q["basis"], p.layout, v)
    if p.spatial and chans.shape[1]:
        tr = traversal or _traversal(anim.faces, v)
        res_s = _spatial_residual(chans, tr)
        use = np.abs(res_s).sum(axis=0) < np.abs(chans).sum(axis=0)  # per channel
        head += _pack_orders(use.astype(np.int64))
        chans = np.where(use[None, :], res_s, chans)
    vectors = [res[:, i] for i in range(res.shape[1])] + [chans[:, j] for j in
                                                          range(chans.shape[1])]
    body = pack_ints(vectors, methods)
    return _container(anim, b"PC", bytes(head) + body)


def pca_decode(data: bytes) -> np.ndarray:
    """Decode a `pca_encode` stream to `(T, V, 3)` float32."""
    tag, t, v, faces, buf = _open_container(data)
    if tag != b"PC":
        raise ValueError("not a PCA stream")
    flags = buf[0]
    layout = _LAYOUTS[flags & 1]
    center = bool(flags & 2)
    spatial = bool(flags & 4)
    k, pos = read_uvarint(buf, 1)
    (q_coef,) = struct.unpack_from("<d", buf, pos)
    pos += 8
    steps = np.frombuffer(bytes(buf[pos : pos + 4 * k]), dtype="<f4").astype(np.float32)
    pos += 4 * k
    n_ser = (3 if center else 0) + (k if layout == "T3V" else 3 * k)
    nb = (n_ser + 3) // 4
    orders = _unpack_orders(buf[pos : pos + nb], n_ser)
    pos += nb
    n_ch = 3 * k if layout == "T3V" else k
    if spatial and n_ch:
        nb = (n_ch + 3) // 4
        use = _unpack_orders(buf[pos : pos + nb], n_ch).astype(bool)
        pos += nb
    vecs = unpack_ints(buf[pos:], [t] * n_ser + [v] * n_ch)
    ser = np.stack([_temporal_restore(vecs[i], int(orders[i])) for i in range(n_ser)], axis=1) \
        if n_ser else np.zeros((t, 0), dtype=np.int64)
    chans = np.stack(vecs[n_ser:], axis=1) if n_ch else np.zeros((v, 0), dtype=np.int64)
    if spatial and n_ch:
        chans[:, use] = _spatial_restore(chans[:, use], _traversal(faces, v))
    q: dict[str, np.ndarray] = {"steps": steps}
    if center:
        q["centroid"] = ser[:, :3]
        ser = ser[:, 3:]
    q["coef"] = ser if layout == "T3V" else ser.reshape(3 * t, k)
    if layout == "T3V":
        q["basis"] = chans.reshape(v, k, 3).transpose(1, 0, 2).reshape(k, 3 * v)
    else:
        q["basis"] = chans.T
    p = PCAParams(layout=layout, center=center, K=k, q_coef=q_coef)
    return _reconstruct(q, p, layout, center, t, v).astype(np.float32)


@dataclass
class PCASearch:
    """Result of `pca_search`."""

    params: PCAParams
    n_bytes: int
    kg: float
    decoded: np.ndarray
    tried: int


def pca_search(
    anim: Animation,
    kg_target: float,
    *,
    layouts: Sequence[str] = _LAYOUTS,
    centers: Sequence[bool] = (True, False),
    ratios: Sequence[float] = (0.5, 0.7, 1.0, 1.4, 2.0),
    betas: Sequence[float] = (1.0,),
    k_factors: Sequence[float] = (1.0, 1.15, 1.3, 1.5, 1.75, 2.0, 2.5, 3.0),
    spatial: bool = True,
    models: dict[tuple[str, bool], PCAModel] | None = None,
    quick: bool = False,
) -> PCASearch:
    """Minimum-size PCA stream with KG <= `kg_target`, jointly over layout, centring, K and the
    two step sizes (bisection on the coefficient step at fixed step ratio). Sizes during the
    search use the Laplace coder only; the final stream takes the best of Laplace/zstd/xz.
    """
    if quick:
        k_factors = (1.0, 1.3, 1.75, 2.5)
        ratios = (0.7, 1.0, 1.4)
    tr = _traversal(anim.faces, anim.vertices) if spatial else None
    best: tuple[int, PCAParams] | None = None
    tried = 0
    for layout in layouts:
        for center in centers:
            key = (layout, center)
            if models is not None and key in models:
                mdl = models[key]
            else:
                mdl = PCAModel(anim, layout, center)
                if models is not None:
                    models[key] = mdl
            feasible_k = np.nonzero(mdl.trunc_kg < 0.92 * kg_target)[0]
            if not len(feasible_k):
                continue
            kmin = max(int(feasible_k[0]), 1)

            def size_at(k: int, ratio: float, beta: float, mdl: PCAModel = mdl,
                        layout: str = layout, center: bool = center) -> tuple[int, PCAParams]:
                nonlocal tried
                base = PCAParams(layout, center, k, 1.0, ratio, beta, spatial)

                def dist(qc: float) -> float:
                    return mdl.kg(PCAParams(layout, center, k, qc, qc * ratio, beta, spatial))

                # Starting guess: the error budget left after truncation, spread evenly
                # over the coded samples (uniform quantization noise q^2 / 12).
                budget = (kg_target / 100 * mdl.den) ** 2 - (mdl.trunc_kg[k] / 100 * mdl.den) ** 2
                n_samples = k * (mdl.vt.shape[1] + _rows(mdl))
                q0 = math.sqrt(12 * max(budget, 1e-30) / max(n_samples, 1))
                qc, n_eval = largest_step_below(dist, kg_target, q0)
                tried += n_eval
                if qc is None:
                    return (1 << 62), base
                prm = PCAParams(layout, center, k, qc, qc * ratio, beta, spatial)
                n = len(pca_encode(anim, prm, model=mdl, methods=[Method.LAPLACE],
                                   traversal=tr))
                return n, prm

            ks = sorted({min(max(int(round(kmin * f)), 1), mdl.kmax) for f in k_factors})
            local: list[tuple[int, PCAParams]] = [size_at(k, 1.0, betas[0]) for k in ks]
            n0, p0 = min(local, key=lambda x: x[0])
            # refine K between the neighbours of the best, then the step ratio and beta
            i = ks.index(p0.K)
            lo_k = ks[i - 1] if i > 0 else p0.K
            hi_k = ks[i + 1] if i + 1 < len(ks) else p0.K
            for k in sorted({(lo_k + p0.K) // 2, (p0.K + hi_k + 1) // 2} - {p0.K}):
                local.append(size_at(k, 1.0, betas[0]))
            n0, p0 = min(local, key=lambda x: x[0])
            for beta in betas:
                for r in ratios:
                    if r == 1.0 and beta == betas[0]:
                        continue
                    local.append(size_at(p0.K, r, beta))
            cand = min(local, key=lambda x: x[0])
            if best is None or cand[0] < best[0]:
                best = cand
    if best is None:
        raise ValueError(f"PCA cannot reach KG {kg_target} % (truncation alone exceeds it)")
    prm = best[1]
    mdl = (models or {}).get((prm.layout, prm.center)) or PCAModel(anim, prm.layout, prm.center)
    data = pca_encode(anim, prm, model=mdl, traversal=tr)
    dec = pca_decode(data)
    return PCASearch(prm, len(data), kg_error(anim.positions, dec), dec, tried)


def _rows(mdl: PCAModel) -> int:
    return mdl.t if mdl.layout == "T3V" else 3 * mdl.t


def largest_step_below(
    dist: Callable[[float], float], target: float, q0: float, *, rel_tol: float = 0.002,
    iters: int = 24,
) -> tuple[float | None, int]:
    """Largest step q with `dist(q) <= target` for a distortion growing (roughly) with q.

    Brackets geometrically from `q0` (factor 2 steps, at most 12 each way), then bisects in
    log q until the distortion is within `rel_tol` of the target. Returns (q or None, calls).
    """
    calls = 0

    def f(q: float) -> float:
        nonlocal calls
        calls += 1
        return dist(q)

    lo = hi = q0
    d = f(q0)
    if d <= target:
        for _ in range(12):
            hi = lo * 2
            if f(hi) > target:
                break
            lo = hi
        else:
            return lo, calls
    else:
        for _ in range(12):
            lo = hi / 2
            if f(lo) <= target:
                break
            hi = lo
        else:
            return None, calls
    best = lo
    for _ in range(iters):
        mid = math.sqrt(lo * hi)
        dm = f(mid)
        if dm <= target:
            lo = best = mid
            if target - dm <= rel_tol * target:
                break
        else:
            hi = mid
    return best, calls


def pca_baseline(anim: Animation, kg_target: float) -> tuple[int, np.ndarray]:
    """PCA at the smallest size reaching KG <= `kg_target` % (joint search)."""
    r = pca_search(anim, kg_target)
    return r.n_bytes, r.decoded


# ====================================================================== temporal delta
_DELTA_COMPRESSORS = ("xz", "zstd")


def _delta_quantize(anim: Animation, rel_step: float) -> tuple[np.ndarray, np.ndarray, float]:
    a = np.asarray(anim.positions, dtype=np.float64)
    lo = a.reshape(-1, 3).min(axis=0).astype(np.float32)
    hi = a.reshape(-1, 3).max(axis=0)
    step = float(rel_step * np.linalg.norm(hi - lo))
    if step <= 0:
        step = 1.0
    qi = np.rint((a - lo.astype(np.float64)) / step).astype(np.int64)
    return qi, lo, step


def delta_distortion(anim: Animation, rel_step: float) -> float:
    """KG % of the delta coder at `rel_step` (no entropy coding needed: it is lossless)."""
    qi, lo, step = _delta_quantize(anim, rel_step)
    return kg_error(anim.positions, qi * step + lo.astype(np.float64))


def _layout_bytes(d: np.ndarray, dtype: str, order: str, byteplanes: bool) -> bytes:
    if order == "tvc":
        x = d
    elif order == "tcv":
        x = d.transpose(0, 2, 1)
    else:  # "ctv"
        x = d.transpose(2, 0, 1)
    arr = np.ascontiguousarray(x).astype(dtype)
    if byteplanes:
        return arr.view(np.uint8).reshape(-1, arr.dtype.itemsize).T.tobytes()
    return arr.tobytes()


_DELTA_LAYOUTS = [(dt, o, bp) for dt in ("<i2", "<i4") for o in ("tvc", "tcv", "ctv")
                  for bp in (False, True)]


_DELTA_RANK: dict[tuple[int, str], tuple[Animation, list[int]]] = {}


def delta_encode(anim: Animation, rel_step: float, compressor: str = "xz",
                 layout: int | None = None, exhaustive: bool = False) -> bytes:
    """Temporal delta coder: uniform quantization (step = rel_step x bbox diagonal of all
    frames), frame 0 raw ints, later frames minus the previous quantized frame; the int array
    laid out as int16/int32 x {tvc, tcv, ctv} x {plain, byte planes}, compressed by xz
    (preset 9 | extreme) or zstd (19); the smallest is kept (1 layout byte in the stream).

    The first call for an animation tries all 12 layouts and remembers their ranking; later
    calls try the best 3 of that ranking (plus any that the dtype now requires), unless
    `exhaustive` or a fixed `layout` is given."""
    if compressor not in _DELTA_COMPRESSORS:
        raise ValueError(f"compressor must be one of {_DELTA_COMPRESSORS}")
    qi, lo, step = _delta_quantize(anim, rel_step)
    d = qi.copy()
    d[1:] = qi[1:] - qi[:-1]
    best: bytes | None = None
    key = (id(anim), compressor)
    hit = _DELTA_RANK.get(key)
    ranked = hit[1] if hit is not None and hit[0] is anim and not exhaustive else None
    if layout is not None:
        cands: list[int] = [layout]
    elif ranked is not None:
        fits16 = d.min() >= -32768 and d.max() <= 32767
        cands = [li for li in ranked if fits16 or _DELTA_LAYOUTS[li][0] == "<i4"][:3]
    else:
        cands = list(range(len(_DELTA_LAYOUTS)))
    sizes: dict[int, int] = {}
    for li in cands:
        dt, order, bp = _DELTA_LAYOUTS[li]
        info = np.iinfo(np.dtype(dt))
        if d.min() < info.min or d.max() > info.max:
            continue
        raw = _layout_bytes(d, dt, order, bp)
        comp = xz_compress(raw) if compressor == "xz" else \
            zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(raw)
        body = bytes([li]) + struct.pack("<d", step) + lo.astype("<f4").tobytes() + comp
        sizes[li] = len(body)
        if best is None or len(body) < len(best):
            best = body
    if best is None:
        raise ValueError("quantized deltas overflow int32")
    if layout is None and ranked is None:
        _DELTA_RANK[key] = (anim, sorted(sizes, key=lambda li: sizes[li]))
    tag = b"DX" if compressor == "xz" else b"DZ"
    return _container(anim, tag, best)


def delta_decode(data: bytes) -> np.ndarray:
    """Decode a `delta_encode` stream to `(T, V, 3)` float32."""
    tag, t, v, _faces, buf = _open_container(data)
    li = buf[0]
    dt, order, bp = _DELTA_LAYOUTS[li]
    (step,) = struct.unpack_from("<d", buf, 1)
    lo = np.frombuffer(bytes(buf[9:21]), dtype="<f4").astype(np.float64)
    body = bytes(buf[21:])
    raw = lzma.decompress(body) if tag == b"DX" else zstandard.ZstdDecompressor().decompress(
        body, max_output_size=t * v * 3 * 4)
    item = np.dtype(dt).itemsize
    if bp:
        raw = np.frombuffer(raw, dtype=np.uint8).reshape(item, -1).T.tobytes()
    arr = np.frombuffer(raw, dtype=dt).astype(np.int64)
    if order == "tvc":
        d = arr.reshape(t, v, 3)
    elif order == "tcv":
        d = arr.reshape(t, 3, v).transpose(0, 2, 1)
    else:
        d = arr.reshape(3, t, v).transpose(1, 2, 0)
    qi = np.cumsum(d, axis=0)
    return (qi * step + lo).astype(np.float32)


def delta_best_layout(anim: Animation, compressor: str) -> int | None:
    """Best layout index found so far for `anim` and `compressor` (None before any encode)."""
    hit = _DELTA_RANK.get((id(anim), compressor))
    return hit[1][0] if hit is not None and hit[0] is anim else None


def delta_baseline(anim: Animation, rel_step: float, compressor: str = "xz") -> tuple[int,
                                                                                     np.ndarray]:
    """(bytes, decoded) of the temporal delta coder (see `delta_encode`)."""
    data = delta_encode(anim, rel_step, compressor)
    return len(data), delta_decode(data)


# ====================================================================== Draco per frame
@dataclass
class DracoStats:
    """How the decoded Draco vertices were matched back to the input order."""

    matched_by_ids: int = 0
    matched_by_nearest: int = 0


DRACO_STATS = DracoStats()


def _draco_frame_params(p: np.ndarray, eff_bits: float) -> tuple[int, float, np.ndarray]:
    bits = int(math.ceil(eff_bits - 1e-9))
    bits = min(max(bits, 1), 30)
    origin = p.min(axis=0)
    rng = float((p.max(axis=0) - origin).max())
    rng = rng if rng > 0 else 1.0
    return bits, rng * 2.0 ** (bits - eff_bits), origin


def draco_encode(anim: Animation, eff_bits: float) -> list[bytes]:
    """One Draco mesh per frame, compression level 10, edgebreaker (vertex order not kept).

    `eff_bits` is a continuous quality: quantization_bits = ceil(eff_bits) and the
    quantization range is the frame's largest bbox side x 2**(bits - eff_bits), so the step is
    (side / 2**eff_bits) up to Draco's (2**bits - 1) convention. Every frame carries its own
    connectivity, as a per-frame Draco stream does.
    """
    import DracoPy

    tri = anim.faces.triangulate().astype(np.uint32)
    out = []
    for p in np.asarray(anim.positions, dtype=np.float32):
        bits, rng, origin = _draco_frame_params(p, eff_bits)
        out.append(DracoPy.encode(p, tri, quantization_bits=bits, compression_level=10,
                                  quantization_range=rng, quantization_origin=origin))
    return out


def _draco_match(anim: Animation, frame: int, pts: np.ndarray, eff_bits: float) -> np.ndarray:
    """Decoded Draco points `pts` put back into input vertex order.

    The frame is re-encoded with a uint32 generic attribute holding the input vertex id (not
    counted in the size); Draco's position quantization does not depend on the attributes, so
    if that decode covers every id and has the same set of distinct points, the ids give the
    exact decoded position of every input vertex. Otherwise (never seen on the test data)
    each input vertex takes the nearest decoded point.
    """
    import DracoPy
    from scipy.spatial import cKDTree

    p = np.asarray(anim.positions[frame], dtype=np.float32)
    v = len(p)
    bits, rng, origin = _draco_frame_params(p, eff_bits)
    tri = anim.faces.triangulate().astype(np.uint32)
    ids = np.arange(v, dtype=np.uint32)[:, None]
    buf = DracoPy.encode(p, tri, quantization_bits=bits, compression_level=10,
                         quantization_range=rng, quantization_origin=origin,
                         generic_attributes={0: ids})
    m = DracoPy.decode(buf)
    pid = np.asarray(m.get_attribute_by_unique_id(0)["data"]).ravel().astype(np.int64)
    p2 = np.asarray(m.points, dtype=np.float32)

    covered = len(pid) == len(p2) and np.array_equal(np.unique(pid), np.arange(v))
    if covered and np.array_equal(np.unique(p2, axis=0), np.unique(pts, axis=0)):
        # Same set of quantized positions (Draco may split a vertex: duplicates share an id).
        out = np.empty((v, 3), dtype=np.float32)
        out[pid] = p2
        DRACO_STATS.matched_by_ids += 1
        return out
    DRACO_STATS.matched_by_nearest += 1
    _, j = cKDTree(pts).query(p)
    return pts[j]


def draco_decode(anim: Animation, frames: list[bytes], eff_bits: float) -> np.ndarray:
    """Decode per-frame Draco streams and restore the input vertex order (see `_draco_match`)."""
    import DracoPy

    out = np.empty(anim.positions.shape, dtype=np.float32)
    for i, buf in enumerate(frames):
        pts = np.asarray(DracoPy.decode(buf).points, dtype=np.float32)
        out[i] = _draco_match(anim, i, pts, eff_bits)
    return out


def draco_baseline(anim: Animation, eff_bits: float) -> tuple[int, np.ndarray]:
    """(bytes, decoded) of Draco per frame: sum of frame streams + 4-byte length per frame."""
    frames = draco_encode(anim, eff_bits)
    n = sum(len(f) for f in frames) + 4 * len(frames) + 8
    return n, draco_decode(anim, frames, eff_bits)


def time_call(fn: Callable[[], object], repeat: int = 1) -> float:
    """Best wall time in seconds of `repeat` calls."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
