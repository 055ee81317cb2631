"""Linear-blend skinning on the CPU, vectorised over vertices and chunks of frames."""

from __future__ import annotations

import numpy as np

CHUNK_ELEMENTS = 1 << 20
"""Frames are processed in chunks of about this many `(frame, vertex, influence)` products."""


def skin(
    rest: np.ndarray, joints: np.ndarray, weights: np.ndarray, joint_matrices: np.ndarray
) -> np.ndarray:
    """Skinned positions `(T, V, 3)` float32.

    rest: `(T, V, 3)` or `(V, 3)` positions before skinning (after morphing);
    joints: `(V, K)` int indices into the skin's joints; weights: `(V, K)` float (normalised
    here; a vertex whose weights sum to 0 follows joint matrix 0 with weight 1);
    joint_matrices: `(T, J, 4, 4)` = world(joint) @ inverseBind for each frame.
    """
    nt = joint_matrices.shape[0]
    v, k = joints.shape
    w = weights.astype(np.float64)
    total = w.sum(axis=1, keepdims=True)
    w = np.where(total > 0, w / np.where(total > 0, total, 1.0), 0.0)
    w[total[:, 0] <= 0, 0] = 1.0
    out = np.empty((nt, v, 3), dtype=np.float32)
    step = max(1, CHUNK_ELEMENTS // max(1, v * k))
    mats = joint_matrices[:, :, :3, :].astype(np.float64)  # (T, J, 3, 4)
    for a in range(0, nt, step):
        b = min(nt, a + step)
        m = mats[a:b][:, joints]  # (t, V, K, 3, 4)
        blend = np.einsum("vk,tvkij->tvij", w, m)  # (t, V, 3, 4)
        p = rest[a:b] if rest.ndim == 3 else rest[None]
        p = np.asarray(p, dtype=np.float64)
        out[a:b] = np.einsum("tvij,tvj->tvi", blend[..., :3], np.broadcast_to(p, (b - a, v, 3))) \
            + blend[..., 3]
    return out
