"""The animation object every reader returns and every writer and the codec take."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from codec.errors import InputError


@dataclass(frozen=True)
class Faces:
    """Polygon faces in a flat layout (triangles, quads and n-gons mixed).

    `indices` is `(sum(sizes),)` int64 of 0-based vertex indices, face after face, each face's
    corners in winding order; `sizes` is `(F,)` int64, the corner count of each face (>= 3).
    """

    indices: np.ndarray
    sizes: np.ndarray

    @classmethod
    def from_triangles(cls, triangles: np.ndarray) -> Faces:
        """Faces from an `(F, 3)` integer array."""
        tri = np.asarray(triangles, dtype=np.int64)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise ValueError(f"triangles must be (F, 3), got {tri.shape}")
        return cls(tri.reshape(-1).copy(), np.full(len(tri), 3, dtype=np.int64))

    @classmethod
    def from_lists(cls, faces: list[list[int]] | list[tuple[int, ...]]) -> Faces:
        """Faces from a list of per-face vertex index lists."""
        sizes = np.array([len(f) for f in faces], dtype=np.int64)
        flat = [i for f in faces for i in f]
        return cls(np.array(flat, dtype=np.int64), sizes)

    @property
    def count(self) -> int:
        """Number of faces F."""
        return int(len(self.sizes))

    @property
    def offsets(self) -> np.ndarray:
        """`(F + 1,)` start of each face in `indices`, then the total corner count."""
        out = np.zeros(len(self.sizes) + 1, dtype=np.int64)
        np.cumsum(self.sizes, out=out[1:])
        return out

    @property
    def is_triangles(self) -> bool:
        return bool(np.all(self.sizes == 3))

    def as_lists(self) -> list[list[int]]:
        """Per-face vertex index lists."""
        off = self.offsets
        return [self.indices[off[i] : off[i + 1]].tolist() for i in range(self.count)]

    def triangulate(self) -> np.ndarray:
        """`(n, 3)` int64 fan triangulation (corner 0 with each later edge), face order kept."""
        if self.is_triangles:
            return self.indices.reshape(-1, 3)
        off = self.offsets
        ntri = self.sizes - 2
        face_of_tri = np.repeat(np.arange(self.count), ntri)
        k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
        start = off[:-1][face_of_tri]
        return np.stack(
            [self.indices[start], self.indices[start + k + 1], self.indices[start + k + 2]], axis=1
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Faces):
            return NotImplemented
        return np.array_equal(self.sizes, other.sizes) and np.array_equal(
            self.indices, other.indices
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass
class Animation:
    """A mesh animation: one connectivity, moving vertex positions.

    positions: `(T frames, V vertices, 3)` float32 (or float64), in the file's units.
    faces: the polygon faces, shared by every frame.
    fps: frames per second.
    uvs: optional static texture coordinates `(Vt, 2)`; uv_indices: `(sum(sizes),)` indices
    into `uvs`, one per face corner (OBJ `v/vt`), or None.
    """

    positions: np.ndarray
    faces: Faces
    fps: float = 30.0
    uvs: np.ndarray | None = None
    uv_indices: np.ndarray | None = None
    name: str = field(default="")

    @property
    def frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def vertices(self) -> int:
        return int(self.positions.shape[1])

    def validate(self, source: str = "animation") -> None:
        """Raise InputError naming the problem if the animation is unusable."""
        p = self.positions
        if p.ndim != 3 or p.shape[2] != 3:
            raise InputError(f"{source}: positions must be (frames, vertices, 3), got {p.shape}")
        if p.shape[0] < 1:
            raise InputError(f"{source}: no frames")
        if p.shape[1] < 1:
            raise InputError(f"{source}: empty mesh (no vertices)")
        if not np.issubdtype(p.dtype, np.floating):
            raise InputError(f"{source}: positions must be floating point, got {p.dtype}")
        bad = ~np.isfinite(p)
        if bad.any():
            t, v, _ = np.argwhere(bad)[0]
            raise InputError(f"{source}: non-finite coordinate at frame {t}, vertex {v}")
        f = self.faces
        if len(f.sizes) and int(f.sizes.min()) < 3:
            raise InputError(f"{source}: face {int(np.argmin(f.sizes))} has fewer than 3 corners")
        if int(f.sizes.sum()) != len(f.indices):
            raise InputError(f"{source}: face sizes do not match the index count")
        if len(f.indices) and (int(f.indices.min()) < 0 or int(f.indices.max()) >= p.shape[1]):
            raise InputError(f"{source}: a face index lies outside [0, {p.shape[1]})")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputError(f"{source}: fps must be positive, got {self.fps}")
