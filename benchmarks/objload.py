"""Small OBJ-sequence loader for the benchmarks (fallback when `codec.io` has no reader).

Reads a folder of OBJ files (one frame each, natural sort of the names), `v` lines and the
face list (`f a/b/c ...`, 1-based or negative indices) of the first frame. Results are cached
as `.npz` under `$XDG_CACHE_HOME/meshwave-bench` (default `~/.cache`), keyed on file names,
sizes and mtimes, never in the repo.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import numpy as np

from codec.animation import Animation, Faces


def natural_key(name: str) -> list[int | str]:
    """Sort key splitting digit runs into ints: `2.obj` < `10.obj`."""
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", name)]


def frame_files(folder: str | Path) -> list[Path]:
    """The `.obj` files of `folder` in natural order."""
    files = [p for p in Path(folder).iterdir() if p.suffix.lower() == ".obj"]
    return sorted(files, key=lambda p: natural_key(p.name))


def _read_vertices(path: Path) -> np.ndarray:
    """`(V, 3)` float64 from the `v ` lines of one OBJ file."""
    rows = [ln[2:] for ln in path.read_text().splitlines() if ln.startswith("v ")]
    arr = np.array(" ".join(rows).split(), dtype=np.float64)
    return arr.reshape(-1, 3) if arr.size % 3 == 0 else arr.reshape(len(rows), -1)[:, :3]


def _read_faces(path: Path, n_vertices: int) -> Faces:
    faces: list[list[int]] = []
    for ln in path.read_text().splitlines():
        if ln.startswith("f "):
            idx = [int(tok.split("/")[0]) for tok in ln.split()[1:]]
            faces.append([i - 1 if i > 0 else n_vertices + i for i in idx])
    return Faces.from_lists(faces)


def _cache_path(files: list[Path]) -> Path:
    h = hashlib.sha1()
    for f in files:
        st = f.stat()
        h.update(f"{f.resolve()}:{st.st_size}:{st.st_mtime_ns};".encode())
    root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "meshwave-bench"
    return root / f"{h.hexdigest()[:16]}.npz"


def load_sequence(folder: str | Path, *, cache: bool = True) -> Animation:
    """Animation with float32 positions `(T, V, 3)` of an OBJ folder (see module doc)."""
    files = frame_files(folder)
    if not files:
        raise FileNotFoundError(f"no .obj files in {folder}")
    cp = _cache_path(files)
    if cache and cp.exists():
        z = np.load(cp)
        faces = Faces(z["indices"], z["sizes"])
        return Animation(z["positions"], faces, name=Path(folder).name)
    pos = np.stack([_read_vertices(f) for f in files]).astype(np.float32)
    faces = _read_faces(files[0], pos.shape[1])
    if cache:
        cp.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cp, positions=pos, indices=faces.indices, sizes=faces.sizes)
    return Animation(pos, faces, name=Path(folder).name)


def read_animation(folder: str | Path) -> Animation:
    """`codec.io.read_animation(folder)` when that exists, else `load_sequence(folder)`."""
    try:
        from codec.io import read_animation as codec_read  # type: ignore[attr-defined]
    except ImportError:
        return load_sequence(folder)
    anim: Animation = codec_read(folder)
    return anim
