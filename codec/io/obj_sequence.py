"""OBJ sequences: a folder, a .zip or a list of OBJ files, one frame per file, natural order."""

from __future__ import annotations

import re
import zipfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from codec.animation import Animation, Faces
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits
from codec.io.obj import format_faces, format_uvs, format_vertices

Chunks = Callable[[], Iterable[bytes]]
"""Starts a stream of one OBJ file's bytes (called again to re-read it)."""

DEFAULT_FPS = 30.0
"""Frame rate given to OBJ sequences, which store none, unless the caller passes `fps`."""

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple[tuple[int, int | str], ...]:
    """Sort key putting `frame2` before `frame10` (digit runs compare as numbers)."""
    parts = _DIGITS.split(name)
    key: list[tuple[int, int | str]] = []
    for i, part in enumerate(parts):
        key.append((1, int(part)) if i % 2 else (0, part.lower()))
    return (*key, (2, name))


def _first_face_difference(a: Faces, b: Faces) -> str:
    off_a, off_b = a.offsets, b.offsets
    n = min(a.count, b.count)
    same_size = a.sizes[:n] == b.sizes[:n]
    if not same_size.all():
        i = int(np.argmin(same_size))
        return f"face {i} has {int(b.sizes[i])} corners, {int(a.sizes[i])} in the first frame"
    m = int(off_a[n])
    diff = np.flatnonzero(a.indices[:m] != b.indices[:m])
    if len(diff):
        i = int(np.searchsorted(off_a, diff[0], side="right") - 1)
        fa = (a.indices[off_a[i] : off_a[i + 1]] + 1).tolist()
        fb = (b.indices[off_b[i] : off_b[i + 1]] + 1).tolist()
        return f"face {i} is {fb}, {fa} in the first frame (1-based)"
    return f"{b.count} faces, {a.count} in the first frame"


def file_chunks(path: Path, limits: Limits = DEFAULT_LIMITS,
                chunk: int = 1 << 20) -> Chunks:
    """An opener of `path`'s bytes in pieces of `chunk` (size checked against the limit)."""

    def chunks() -> Iterable[bytes]:
        try:
            size = path.stat().st_size
            if size > limits.max_file_bytes:
                raise InputError(f"{path}: {size} bytes exceeds the limit of "
                                 f"{limits.max_file_bytes} bytes (limit max_file_bytes)")
            with open(path, "rb") as f:
                while piece := f.read(chunk):
                    yield piece
        except OSError as e:
            raise InputError(f"{path}: cannot read ({e.strerror or e})") from None

    return chunks


def read_obj_frames(
    paths: Sequence[str | Path], *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS
) -> Animation:
    """Several OBJ files (e.g. uploaded), one frame each, sorted naturally by file name.

    Every frame must have the first frame's vertex count and faces (the error names the first
    frame that differs); UVs are taken from the first frame. Positions are float32 `(T, V, 3)`.
    """
    from codec.io.frames import open_obj_files

    with open_obj_files(paths, fps=fps, limits=limits) as src:
        return src.animation()


def read_obj_folder(
    folder: str | Path, *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS
) -> Animation:
    """Every `*.obj` file directly inside `folder`, natural order (other files ignored)."""
    from codec.io.frames import open_obj_folder

    with open_obj_folder(folder, fps=fps, limits=limits) as src:
        return src.animation()


def read_obj_zip(
    path: str | Path, *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS
) -> Animation:
    """Every `.obj` entry of a zip archive, natural order of entry paths (see `open_zip`)."""
    from codec.io.frames import open_obj_zip

    with open_obj_zip(path, fps=fps, limits=limits) as src:
        return src.animation()


def frame_names(count: int, stem: str = "frame") -> list[str]:
    """`stem_0001.obj` ... (zero-padded to at least 4 digits, 1-based)."""
    width = max(4, len(str(count)))
    return [f"{stem}_{k + 1:0{width}d}.obj" for k in range(count)]


def frame_tail(faces: Faces, uvs: np.ndarray | None, uv_indices: np.ndarray | None) -> bytes:
    """The text every frame's OBJ file ends with: the UVs (when both arrays are given) and faces."""
    has_uv = uvs is not None and uv_indices is not None
    return (format_uvs(uvs) if has_uv else b"") + format_faces(  # type: ignore[arg-type]
        faces, uv_indices if has_uv else None
    )


def obj_frame_bytes(anim: Animation) -> Iterable[bytes]:
    """The text of each frame's OBJ file (faces and UVs formatted once)."""
    tail = frame_tail(anim.faces, anim.uvs, anim.uv_indices)
    pos = np.asarray(anim.positions)
    for t in range(anim.frames):
        yield format_vertices(pos[t]) + tail


def write_obj_folder(anim: Animation, folder: str | Path) -> None:
    """Write one `frame_NNNN.obj` per frame into `folder` (created if needed).

    Refuses a folder that already holds other `.obj` files, which would mix into the sequence.
    """
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    names = frame_names(anim.frames)
    ours = set(names)
    others = sorted(p.name for p in d.glob("*.obj") if p.name not in ours)
    if others:
        raise InputError(f"{d}: folder already holds other .obj files ({others[0]}, ...)")
    for name, text in zip(names, obj_frame_bytes(anim), strict=True):
        (d / name).write_bytes(text)


def write_obj_zip(anim: Animation, path: str | Path) -> None:
    """Write a zip archive of `frame_NNNN.obj` entries (deflate-compressed)."""
    names = frame_names(anim.frames)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
        for name, text in zip(names, obj_frame_bytes(anim), strict=True):
            zf.writestr(name, text)
