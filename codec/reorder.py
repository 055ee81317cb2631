"""`--reorder`: renumber vertices and reorder faces into TRAVERSAL's canonical form, so that
connectivity costs what a canonical-order coder reaches (docs/format.md §7.6); the input
order is not kept (no permutation is stored).

Canonical face i is input face `order[i]` rotated left by `rot[i]` (winding kept); vertices
are numbered by first appearance in those faces, unused vertices after them in input order.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from codec.animation import Animation, Faces
from codec.connectivity_traversal import canonical_order


@dataclass(frozen=True)
class Reordering:
    """A renumbering: `vertex_order` `(V,)` (new vertex i is input vertex vertex_order[i]),
    the reordered faces and `corner_source` `(C,)` (new corner c is input corner
    corner_source[c], for per-corner data such as UV indices)."""

    vertex_order: np.ndarray
    faces: Faces
    corner_source: np.ndarray


def reorder_faces(faces: Faces, n_vertices: int) -> Reordering | None:
    """The canonical renumbering of `faces` over `n_vertices`, or None when TRAVERSAL does
    not apply to the mesh (a face repeats a vertex or a directed half-edge is in two faces,
    or there are no faces)."""
    got = canonical_order(faces, n_vertices)
    if got is None:
        return None
    order, rot, label = got
    sizes = np.asarray(faces.sizes, dtype=np.int64)[order]
    offs = faces.offsets
    # corner j of canonical face i is input corner offs[order[i]] + (j + rot[i]) mod k
    new_offs = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=new_offs[1:])
    face_of = np.repeat(np.arange(len(sizes)), sizes)
    j = np.arange(int(new_offs[-1])) - new_offs[face_of]
    k = sizes[face_of]
    src = offs[order][face_of] + (j + rot[face_of]) % k
    label = label.copy()
    unused = np.flatnonzero(label < 0)
    label[unused] = int(label.max()) + 1 + np.arange(len(unused))
    vertex_order = np.empty(n_vertices, dtype=np.int64)
    vertex_order[label] = np.arange(n_vertices)
    idx = label[np.asarray(faces.indices, dtype=np.int64)[src]]
    return Reordering(vertex_order, Faces(idx, sizes), src)


def reorder_animation(anim: Animation) -> Animation:
    """`anim` with vertices renumbered and faces reordered into canonical form (positions
    `(frames, vertices, 3)` and UV indices permuted alike); unchanged when TRAVERSAL does not
    apply."""
    got = reorder_faces(anim.faces, anim.positions.shape[1])
    if got is None:
        return anim
    uv = None if anim.uv_indices is None else np.asarray(anim.uv_indices)[got.corner_source]
    return replace(
        anim,
        positions=np.ascontiguousarray(anim.positions[:, got.vertex_order]),
        faces=got.faces,
        uv_indices=uv,
    )


class FacesSource:
    """A frame source with the same frames and other faces (`read` passes through)."""

    def __init__(self, source: Any, faces: Faces) -> None:
        self._source = source
        self._faces = faces

    @property
    def frames(self) -> int:
        return int(self._source.frames)

    @property
    def vertices(self) -> int:
        return int(self._source.vertices)

    @property
    def faces(self) -> Faces:
        return self._faces

    @property
    def fps(self) -> float:
        return float(self._source.fps)

    def read(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self._source.read(start, stop))

    def close(self) -> None:
        close = getattr(self._source, "close", None)
        if close is not None:
            close()


class ReorderedSource(FacesSource):
    """A frame source (codec/segments.py FrameSource) seen in canonical order: `faces`
    reordered, every `read(start, stop)` `(frames, V, 3)` with its vertices permuted."""

    def __init__(self, source: Any, reordering: Reordering) -> None:
        super().__init__(source, reordering.faces)
        self._order = reordering.vertex_order

    def read(self, start: int, stop: int) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(self._source.read(start, stop))[:, self._order])


def reordered(source: Any) -> Any:
    """`source` (an Animation or a FrameSource) in canonical order, or itself when
    TRAVERSAL does not apply to its mesh."""
    if isinstance(source, Animation):
        return reorder_animation(source)
    got = reorder_faces(source.faces, int(source.vertices))
    return source if got is None else ReorderedSource(source, got)


def coded_faces(payload: bytes, faces: Faces, source: Any) -> tuple[Faces, Any]:
    """The faces a decoder gets from CONNECTIVITY `payload` and `source` seen with them: for a
    LABELLED payload (docs/format.md 7.7) the input's faces in the traversal's order (the
    encoder codes the geometry against those), otherwise `faces` and `source` unchanged."""
    from codec.connectivity import decode_connectivity
    from codec.format import ConnectivityMethod

    if not payload or payload[0] != ConnectivityMethod.LABELLED:
        return faces, source
    out = decode_connectivity(payload, int(source.vertices), faces.count, len(faces.indices))
    return out, FacesSource(source, out)
