"""Distortion and rate metrics for mesh animations.

Every distortion function takes `original` and `decoded` vertex positions of shape
`(T frames, V vertices, 3)` (any float dtype; computed in float64) and raises ValueError on a
shape mismatch. Rates are in bits per vertex per frame (bpvf).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bpvf", "kg_error", "max_error", "rmse", "sted"]


def _pair(original: np.ndarray, decoded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate two position arrays and return them as float64 `(T, V, 3)`."""
    a = np.asarray(original, dtype=np.float64)
    b = np.asarray(decoded, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"original positions must be (frames, vertices, 3), got {a.shape}")
    if b.shape != a.shape:
        raise ValueError(f"decoded positions {b.shape} do not match original {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"positions must have at least one frame and vertex, got {a.shape}")
    return a, b


def kg_error(
    original: np.ndarray, decoded: np.ndarray, *, extent: float | None = None
) -> float:
    """Karni-Gotsman error in percent.

    `100 * ||A - A~||_F / ||A - E(A)||_F` over the `(T, 3V)` matrices, where `E(A)` repeats each
    frame's centroid (per frame, per coordinate mean over the V vertices). Returns 0.0 for
    identical inputs and `inf` if `original` has no spatial extent but `decoded` differs.
    `extent`: `||A - E(A)||_F` if already known (repeated evaluations against one original).
    """
    a, b = _pair(original, decoded)
    d = (a - b).ravel()
    num = float(np.sqrt(d @ d))
    if extent is None:
        c = (a - a.mean(axis=1, keepdims=True)).ravel()
        extent = float(np.sqrt(c @ c))
    den = float(extent)
    if num == 0.0:
        return 0.0
    if den == 0.0:
        return float("inf")
    return 100.0 * num / den


def bbox_diagonal(positions: np.ndarray) -> float:
    """Length of the axis-aligned bounding-box diagonal of frame 0 of `(T, V, 3)` positions."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[0] < 1 or p.shape[1] < 1:
        raise ValueError(f"positions must be non-empty (frames, vertices, 3), got {p.shape}")
    return float(np.linalg.norm(p[0].max(axis=0) - p[0].min(axis=0)))


def rmse(original: np.ndarray, decoded: np.ndarray, *, relative: bool = True) -> float:
    """Root mean square of the per-vertex Euclidean error over all T*V vertex-frames.

    `sqrt(mean_{t,v} ||a_tv - b_tv||^2)`, in the file's units; with `relative=True` divided by
    the bounding-box diagonal of the original's first frame (a unitless fraction, not percent).
    A zero diagonal with non-zero error gives `inf`.
    """
    a, b = _pair(original, decoded)
    err = float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=2))))
    if not relative or err == 0.0:
        return err
    diag = bbox_diagonal(a)
    return err / diag if diag > 0.0 else float("inf")


def max_error(original: np.ndarray, decoded: np.ndarray) -> float:
    """Largest absolute per-coordinate error `max |a - b|`, in the file's units."""
    a, b = _pair(original, decoded)
    return float(np.max(np.abs(a - b)))


def bpvf(n_bytes: int, frames: int, vertices: int) -> float:
    """Rate in bits per vertex per frame: `8 * n_bytes / (frames * vertices)`."""
    if frames <= 0 or vertices <= 0:
        raise ValueError(f"frames and vertices must be positive, got {frames}, {vertices}")
    if n_bytes < 0:
        raise ValueError(f"n_bytes must be non-negative, got {n_bytes}")
    return 8.0 * n_bytes / (frames * vertices)


def _edges(triangles: np.ndarray, vertices: int) -> np.ndarray:
    """Unique undirected edges `(E, 2)` int64 of `(F, 3)` triangles, validated against V."""
    tri = np.asarray(triangles, dtype=np.int64)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must be (F, 3), got {tri.shape}")
    if tri.size and (tri.min() < 0 or tri.max() >= vertices):
        raise ValueError(f"a triangle index lies outside [0, {vertices})")
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def sted(
    original: np.ndarray,
    decoded: np.ndarray,
    triangles: np.ndarray,
    *,
    window: int = 1,
    speed: float = 1.0,
) -> tuple[float, float, float]:
    """Spatio-temporal edge difference, a simplified variant of Vasa & Skala (2011); unitless.

    Spatial part: RMS over frames and unique edges of the relative edge-length change
    `(l~ - l) / l` (zero-length original edges skipped). Unlike the published STED_s it does
    not subtract the local mean, so a uniform scaling is penalised. Temporal part: RMS over
    vertices and frame pairs `(t, t + window)` of the relative change of the temporal edge
    length `sqrt(|dx|^2 + (speed * dt)^2)`, with positions divided by the frame-0 bbox
    diagonal and `dt = window / T`. `triangles` is `(F, 3)` int.
    Returns `(spatial, temporal, hypot(spatial, temporal))`.
    """
    a, b = _pair(original, decoded)
    t_count, v_count, _ = a.shape
    edges = _edges(triangles, v_count)
    if len(edges):
        la = np.linalg.norm(a[:, edges[:, 0]] - a[:, edges[:, 1]], axis=2)
        lb = np.linalg.norm(b[:, edges[:, 0]] - b[:, edges[:, 1]], axis=2)
        ok = la > 0
        s = float(np.sqrt(np.mean(((lb[ok] - la[ok]) / la[ok]) ** 2))) if ok.any() else 0.0
    else:
        s = 0.0
    if t_count <= window:
        return s, 0.0, s
    diag = bbox_diagonal(a)
    scale = 1.0 / diag if diag > 0 else 1.0
    dt = speed * window / t_count
    da = np.linalg.norm(a[window:] - a[:-window], axis=2) * scale
    db = np.linalg.norm(b[window:] - b[:-window], axis=2) * scale
    ta = np.sqrt(da**2 + dt**2)
    tb = np.sqrt(db**2 + dt**2)
    t_err = float(np.sqrt(np.mean(((tb - ta) / ta) ** 2)))
    return s, t_err, float(np.hypot(s, t_err))
