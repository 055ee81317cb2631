"""PC2 point caches (little-endian): a 32-byte header then float32 `(T, V, 3)` positions.

Header: `b"POINTCACHE2\\0"`, int32 version (1), int32 points, float32 start frame, float32
sample rate (frames between samples), int32 samples. The file carries no faces (pass a mesh)
and no frame rate (pass `fps`, default 30).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from codec.animation import Animation
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits
from codec.io.obj_sequence import DEFAULT_FPS
from codec.io.point_cache import check_counts, check_finite, file_size, read_floats, with_mesh

MAGIC = b"POINTCACHE2\x00"
HEADER = struct.Struct("<12siiffi")


def pc2_layout(p: Path, limits: Limits) -> tuple[int, int]:
    """(samples T, points V) of the PC2 file `p`, its header and size checked (the positions
    start at byte `HEADER.size`, little-endian float32)."""
    size = file_size(p, limits)
    with open(p, "rb") as f:
        head = f.read(HEADER.size)
    if len(head) < HEADER.size:
        raise InputError(f"{p}: truncated PC2 header ({len(head)} of 32 bytes)")
    magic, version, points, _start, _rate, samples = HEADER.unpack(head)
    if magic != MAGIC:
        raise InputError(f"{p}: not a PC2 file (bad signature at byte offset 0)")
    if version != 1:
        raise InputError(f"{p}: unsupported PC2 version {version} (byte offset 12)")
    check_counts(p, samples, points, limits)
    expected = HEADER.size + 12 * points * samples
    if size != expected:
        raise InputError(f"{p}: header gives {samples} samples x {points} points = {expected} "
                         f"bytes, but the file has {size}")
    return samples, points


def read_pc2_positions(path: str | Path, limits: Limits = DEFAULT_LIMITS) -> np.ndarray:
    """The `(T, V, 3)` float32 positions of a PC2 file, header and size checked first."""
    p = Path(path)
    samples, points = pc2_layout(p, limits)
    pos = read_floats(p, HEADER.size, samples * points * 3, "<f4").reshape(samples, points, 3)
    check_finite(p, pos, HEADER.size)
    return pos


def read_pc2(
    path: str | Path, mesh: Animation, *, fps: float | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> Animation:
    """A PC2 cache with the faces (and UVs) of `mesh`; their vertex counts must match."""
    pos = read_pc2_positions(path, limits)
    return with_mesh(Path(path), pos, mesh, float(fps) if fps is not None else DEFAULT_FPS)


def write_pc2(anim: Animation, path: str | Path) -> None:
    """Write the positions as PC2 (start frame 0, sample rate 1); faces are not stored."""
    pos = np.ascontiguousarray(anim.positions, dtype="<f4")
    with open(path, "wb") as f:
        f.write(HEADER.pack(MAGIC, 1, anim.vertices, 0.0, 1.0, anim.frames))
        f.write(pos.tobytes())
