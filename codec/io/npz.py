"""`.npz` animations: `positions (T, V, 3)` and faces, read and written with numpy.

Keys: `positions` (float, `(T, V, 3)`); faces as `faces` (`(F, k)` int, k >= 3) or the flat
polygon layout `face_indices` + `face_sizes`; optional `fps` (scalar), `uvs` `(Vt, 2)` and
`uv_indices` (one per face corner). Every array header is checked against the archive's declared
sizes before anything is allocated; pickled objects are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from codec.animation import Animation, Faces
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits
from codec.io.obj_sequence import DEFAULT_FPS


def read_npz(
    path: str | Path, *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS
) -> Animation:
    """Read an `.npz` animation; `fps` overrides a stored one (default 30). Members stream
    with bounded memory (`codec.io.frames.NpzSource`)."""
    from codec.io.frames import NpzSource

    with NpzSource(path, fps=fps, limits=limits) as src:
        return src.animation()


def animation_parts(
    data: dict[str, np.ndarray], src: str, vertices: int
) -> tuple[Faces, float, np.ndarray | None, np.ndarray | None]:
    """(faces, stored fps or 30, uvs, uv_indices) from an npz's small arrays, checked."""
    if "face_indices" in data and "face_sizes" in data:
        fi, fs = data["face_indices"], data["face_sizes"]
        if fi.ndim != 1 or fs.ndim != 1 or not (_is_int(fi) and _is_int(fs)):
            raise InputError(f"{src}: face_indices and face_sizes must be 1-D integer arrays")
        faces = Faces(fi.astype(np.int64), fs.astype(np.int64))
    elif "faces" in data:
        f = data["faces"]
        if f.ndim != 2 or f.shape[1] < 3 or not _is_int(f):
            raise InputError(f"{src}: faces must be an (F, k>=3) integer array, got "
                             f"{f.dtype} {f.shape}")
        faces = Faces(f.reshape(-1).astype(np.int64), np.full(len(f), f.shape[1], np.int64))
    else:
        raise InputError(f"{src}: no faces (need 'faces' or 'face_indices' + 'face_sizes')")
    fps = DEFAULT_FPS
    if "fps" in data:
        a = data["fps"]
        if a.size != 1 or not np.issubdtype(a.dtype, np.number):
            raise InputError(f"{src}: fps must be a number")
        fps = float(a.reshape(-1)[0])
    uvs = uv_idx = None
    if "uvs" in data and "uv_indices" in data:
        uvs, uv_idx = data["uvs"], data["uv_indices"]
        if uvs.ndim != 2 or uvs.shape[1] != 2 or not np.issubdtype(uvs.dtype, np.floating):
            raise InputError(f"{src}: uvs must be float (Vt, 2)")
        if (uv_idx.shape != faces.indices.shape or not _is_int(uv_idx)
                or (len(uv_idx) and (uv_idx.min() < 0 or uv_idx.max() >= len(uvs)))):
            raise InputError(f"{src}: uv_indices must be one index into uvs per face corner")
        uvs, uv_idx = uvs.astype(np.float32), uv_idx.astype(np.int64)
    if int(faces.sizes.sum()) != len(faces.indices):
        raise InputError(f"{src}: face sizes do not match the index count")
    if len(faces.indices) and (int(faces.indices.min()) < 0
                               or int(faces.indices.max()) >= vertices):
        raise InputError(f"{src}: a face index lies outside [0, {vertices})")
    return faces, fps, uvs, uv_idx


def _is_int(a: np.ndarray) -> bool:
    return bool(np.issubdtype(a.dtype, np.integer))


def write_npz(anim: Animation, path: str | Path) -> None:
    """Write `positions` (float32), faces (`faces` (F, 3) if all triangles, else the flat
    `face_indices` + `face_sizes`), `fps`, and `uvs` + `uv_indices` when present (deflated;
    the incremental writer of `codec.io.frames.open_writer` with every frame at once)."""
    from codec.io.frames import NpzWriter

    with NpzWriter(Path(path), anim.faces, anim.vertices, float(anim.fps), anim.uvs,
                   anim.uv_indices, anim.frames) as w:
        w.write(np.asarray(anim.positions))
