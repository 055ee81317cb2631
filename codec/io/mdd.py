"""MDD point caches (big-endian): int32 frames, int32 points, float32 times, float32 positions.

Times are in seconds; the frame rate is taken from their spacing unless `fps` is given. Some
exporters (Blender) write one extra leading rest-pose frame: it is detected by size and skipped.
The file carries no faces: pass a mesh with the same vertex count.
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

HEADER = struct.Struct(">ii")


def mdd_layout(p: Path, limits: Limits) -> tuple[int, int, int]:
    """(frames T, points V, byte offset of the first position kept) of the MDD file `p`, its
    header and size checked; a leading rest frame is skipped by the offset."""
    size = file_size(p, limits)
    with open(p, "rb") as f:
        head = f.read(HEADER.size)
    if len(head) < HEADER.size:
        raise InputError(f"{p}: truncated MDD header ({len(head)} of 8 bytes)")
    frames, points = HEADER.unpack(head)
    check_counts(p, frames, points, limits)
    data_at = HEADER.size + 4 * frames
    block = 12 * points
    if size == data_at + block * frames:
        skip = 0
    elif size == data_at + block * (frames + 1):
        skip = block  # leading rest frame
    else:
        raise InputError(f"{p}: header gives {frames} frames x {points} points = "
                         f"{data_at + block * frames} bytes, but the file has {size}")
    return frames, points, data_at + skip


def mdd_times(p: Path, frames: int) -> np.ndarray:
    """The `(T,)` stored frame times of the MDD file `p`, seconds, float64."""
    with np.errstate(invalid="ignore"):  # NaN times: fps_from_times falls back to the default
        return read_floats(p, HEADER.size, frames, ">f4").astype(np.float64)


def read_mdd_positions(
    path: str | Path, limits: Limits = DEFAULT_LIMITS
) -> tuple[np.ndarray, np.ndarray]:
    """(`(T, V, 3)` float32 positions, `(T,)` times in seconds) of an MDD file."""
    p = Path(path)
    frames, points, data_at = mdd_layout(p, limits)
    times = mdd_times(p, frames)
    pos = read_floats(p, data_at, frames * points * 3, ">f4").reshape(frames, points, 3)
    check_finite(p, pos, data_at)
    return pos, times


def fps_from_times(times: np.ndarray) -> float:
    """The frame rate (Hz) from the median spacing of `times` (seconds); DEFAULT_FPS if unusable."""
    if len(times) < 2 or not np.isfinite(times).all():
        return DEFAULT_FPS
    dt = float(np.median(np.diff(times)))
    return round(1.0 / dt, 3) if dt > 1e-6 else DEFAULT_FPS


def read_mdd(
    path: str | Path, mesh: Animation, *, fps: float | None = None,
    limits: Limits = DEFAULT_LIMITS,
) -> Animation:
    """An MDD cache with the faces (and UVs) of `mesh`; fps from the stored times by default."""
    pos, times = read_mdd_positions(path, limits)
    rate = float(fps) if fps is not None else fps_from_times(times)
    return with_mesh(Path(path), pos, mesh, rate)


def write_mdd(anim: Animation, path: str | Path) -> None:
    """Write the positions as MDD with times `t / fps` (no rest frame); faces are not stored."""
    pos = np.ascontiguousarray(anim.positions, dtype=">f4")
    times = (np.arange(anim.frames) / anim.fps).astype(">f4")
    with open(path, "wb") as f:
        f.write(HEADER.pack(anim.frames, anim.vertices))
        f.write(times.tobytes())
        f.write(pos.tobytes())
