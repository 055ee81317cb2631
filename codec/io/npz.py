"""`.npz` animations: `positions (T, V, 3)` and faces, read and written with numpy.

Keys: `positions` (float, `(T, V, 3)`); faces as `faces` (`(F, k)` int, k >= 3) or the flat
polygon layout `face_indices` + `face_sizes`; optional `fps` (scalar), `uvs` `(Vt, 2)` and
`uv_indices` (one per face corner). Every array header is checked against the archive's declared
sizes before anything is allocated; pickled objects are refused.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from codec.animation import Animation, Faces
from codec.errors import InputError
from codec.io.limits import DEFAULT_LIMITS, Limits
from codec.io.obj_sequence import DEFAULT_FPS
from codec.io.zip_archive import open_zip


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, src: str) -> np.ndarray:
    where = f"{src}: array {info.filename!r}"
    try:
        with zf.open(info) as fp:
            version = np.lib.format.read_magic(fp)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
            if dtype.hasobject:
                raise InputError(f"{where}: object arrays are not allowed")
            nbytes = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
            if nbytes > info.file_size:
                raise InputError(
                    f"{where}: header claims {nbytes} bytes but the entry holds {info.file_size}"
                )
        with zf.open(info) as fp:
            return np.lib.format.read_array(fp, allow_pickle=False)
    except InputError:
        raise
    except Exception as e:  # numpy raises ValueError/OSError/EOFError on corrupt members
        raise InputError(f"{where}: unreadable ({type(e).__name__}: {e})") from None


def read_npz(
    path: str | Path, *, fps: float | None = None, limits: Limits = DEFAULT_LIMITS
) -> Animation:
    """Read an `.npz` animation; `fps` overrides a stored one (default 30)."""
    p = Path(path)
    src = str(p)
    with open_zip(p, limits) as zf:
        arrays = {
            i.filename[:-4]: i for i in zf.infolist() if i.filename.endswith(".npy")
        }
        if "positions" not in arrays:
            raise InputError(f"{src}: no 'positions' array (keys: {sorted(arrays)})")
        data = {k: _read_member(zf, arrays[k], src) for k in
                ("positions", "faces", "face_indices", "face_sizes", "fps", "uvs", "uv_indices")
                if k in arrays}
    pos = data["positions"]
    if pos.ndim != 3 or pos.shape[2] != 3 or not np.issubdtype(pos.dtype, np.floating):
        raise InputError(f"{src}: positions must be float (T, V, 3), got {pos.dtype} {pos.shape}")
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
    if fps is None:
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
    anim = Animation(pos.astype(np.float32, copy=False), faces, float(fps), uvs, uv_idx, p.stem)
    anim.validate(src)
    return anim


def _is_int(a: np.ndarray) -> bool:
    return bool(np.issubdtype(a.dtype, np.integer))


def write_npz(anim: Animation, path: str | Path) -> None:
    """Write `positions` (float32), faces (`faces` (F, 3) if all triangles, else the flat
    `face_indices` + `face_sizes`), `fps`, and `uvs` + `uv_indices` when present (compressed)."""
    out: dict[str, np.ndarray] = {
        "positions": np.asarray(anim.positions, dtype=np.float32),
        "fps": np.array(anim.fps, dtype=np.float64),
    }
    if anim.faces.is_triangles:
        out["faces"] = anim.faces.indices.reshape(-1, 3).astype(np.int64)
    else:
        out["face_indices"] = anim.faces.indices.astype(np.int64)
        out["face_sizes"] = anim.faces.sizes.astype(np.int64)
    if anim.uvs is not None and anim.uv_indices is not None:
        out["uvs"] = np.asarray(anim.uvs, dtype=np.float32)
        out["uv_indices"] = np.asarray(anim.uv_indices, dtype=np.int64)
    with open(path, "wb") as f:
        np.savez_compressed(f, **out)  # type: ignore[arg-type]
