"""Shared checks for the raw point caches (PC2, MDD): sizes before reading, finite values."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from codec.animation import Animation
from codec.errors import InputError
from codec.io.limits import Limits


def file_size(path: Path, limits: Limits) -> int:
    """Size of `path` in bytes, refusing files above `limits.max_file_bytes`."""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if size > limits.max_file_bytes:
        raise InputError(f"{path}: {size} bytes exceeds the limit of {limits.max_file_bytes}")
    return size


def check_counts(path: Path, frames: int, points: int, limits: Limits) -> None:
    """Frame and point counts from a header must be positive and within the limits."""
    if frames < 1 or points < 1:
        raise InputError(f"{path}: header gives {frames} frames and {points} points")
    if frames > limits.max_frames:
        raise InputError(f"{path}: {frames} frames exceeds the limit of {limits.max_frames}")
    if frames * points * 12 > limits.max_position_bytes:
        raise InputError(f"{path}: {frames} x {points} points exceeds the position-size limit")


def read_floats(path: Path, offset: int, count: int, dtype: str) -> np.ndarray:
    """`count` floats of `dtype` from byte `offset`, as float32 (the size is checked before)."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            a = np.fromfile(f, dtype=np.dtype(dtype), count=count)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if len(a) != count:
        raise InputError(f"{path}: truncated at byte offset {offset + 4 * len(a)}")
    with np.errstate(invalid="ignore"):  # a signalling NaN: kept as NaN, checked by the caller
        return a.astype(np.float32)


def check_finite(path: Path, positions: np.ndarray, data_offset: int) -> None:
    """Reject NaN/inf, naming the frame, vertex and byte offset of the first one."""
    bad = ~np.isfinite(positions)
    if bad.any():
        t, v, c = (int(x) for x in np.argwhere(bad)[0])
        off = data_offset + 4 * ((t * positions.shape[1] + v) * 3 + c)
        raise InputError(f"{path}: non-finite coordinate at frame {t}, vertex {v} "
                         f"(byte offset {off})")


def with_mesh(path: Path, positions: np.ndarray, mesh: Animation, fps: float) -> Animation:
    """Attach a connectivity mesh's faces and UVs to cached positions (vertex counts match)."""
    if mesh.vertices != positions.shape[1]:
        raise InputError(f"{path}: cache has {positions.shape[1]} points but the mesh "
                         f"{mesh.name or ''} has {mesh.vertices} vertices")
    anim = Animation(positions, mesh.faces, fps, mesh.uvs, mesh.uv_indices, path.stem)
    anim.validate(str(path))
    return anim
