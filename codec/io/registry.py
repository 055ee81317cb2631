"""Choosing a reader or writer: by extension first, then by sniffing the content."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from codec.animation import Animation
from codec.errors import InputError
from codec.io.frames import open_frames, probe
from codec.io.limits import DEFAULT_LIMITS, Limits

__all__ = ["READ_FORMATS", "WRITE_FORMATS", "check_request", "convert", "mesh_format",
           "open_frames", "output_format", "probe", "read_animation", "sniff_format",
           "write_animation"]

READ_FORMATS = ("obj-folder", "obj-zip", "obj", "npz", "gltf", "glb", "pc2", "mdd")
WRITE_FORMATS = ("obj-folder", "obj-zip", "npz", "glb", "gltf", "pc2", "mdd")

_EXTENSIONS = {
    ".zip": "obj-zip",
    ".npz": "npz",
    ".obj": "obj",
    ".gltf": "gltf",
    ".glb": "glb",
    ".pc2": "pc2",
    ".mdd": "mdd",
}


def sniff_format(path: str | Path) -> str:
    """The input format of `path`: extension first, then magic bytes / structure."""
    p = Path(path)
    if p.is_dir():
        return "obj-folder"
    ext = _EXTENSIONS.get(p.suffix.lower())
    if ext is not None:
        return ext
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(64)
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror or e})") from None
    if head[:4] == b"glTF":
        return "glb"
    if head[:12] == b"POINTCACHE2\x00":
        return "pc2"
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return _sniff_zip(p)
    if head.lstrip()[:1] == b"{":
        return "gltf"
    if len(head) >= 8:
        frames = int.from_bytes(head[0:4], "big")
        verts = int.from_bytes(head[4:8], "big")
        if frames > 0 and verts > 0 and 8 + 4 * frames + 12 * frames * verts == size:
            return "mdd"
    text = head.lstrip()
    if text[:2] in (b"v ", b"# ", b"o ", b"g ", b"vt", b"vn", b"mt") or text[:1] == b"#":
        return "obj"
    raise InputError(f"{p}: unknown animation format (extension {p.suffix!r}, content not "
                     "recognised)")


def _sniff_zip(p: Path) -> str:
    from codec.io.zip_archive import open_zip

    with open_zip(p) as zf:
        names = zf.namelist()
    if names and all(n.endswith(".npy") for n in names):
        return "npz"
    return "obj-zip"


def _reader(fmt: str) -> Callable[..., Animation]:
    if fmt == "obj-folder":
        from codec.io.obj_sequence import read_obj_folder

        return read_obj_folder
    if fmt == "obj-zip":
        from codec.io.obj_sequence import read_obj_zip

        return read_obj_zip
    if fmt == "obj":
        from codec.io.obj_sequence import read_obj_frames

        return lambda path, **kw: read_obj_frames([path], **kw)
    if fmt == "npz":
        from codec.io.npz import read_npz

        return read_npz
    if fmt in ("gltf", "glb"):
        from codec.io.gltf import read_gltf

        return read_gltf
    if fmt in ("pc2", "mdd"):
        return lambda path, *, mesh, **kw: _read_cache(fmt, path, mesh, **kw)
    raise InputError(f"reading {fmt} is not supported")


def mesh_format(mesh: str | Path) -> tuple[Path, str]:
    """(path, format) of the connectivity mesh of a PC2/MDD cache: OBJ, glTF/GLB or .npz."""
    mp = Path(mesh)
    if not mp.exists():
        raise InputError(f"{mp}: no such mesh file")
    mfmt = sniff_format(mp)
    if mfmt not in ("obj", "gltf", "glb", "npz", "obj-folder", "obj-zip"):
        raise InputError(f"{mp}: the connectivity mesh must be OBJ, glTF/GLB or .npz")
    return mp, mfmt


def check_request(path: str | Path, *, fps: float | None, mesh: str | Path | None,
                  limits: Limits | None) -> tuple[Path, str, Limits]:
    """(path, format, limits) of a read request, checked: the input exists, `fps` is positive,
    a separate `mesh` is given exactly for the PC2/MDD point caches."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder")
    if fps is not None and not (fps > 0 and fps < 1e6):
        raise InputError(f"{p}: fps must be positive, got {fps}")
    fmt = sniff_format(p)
    if fmt in ("pc2", "mdd"):
        if mesh is None:
            raise InputError(f"{p}: a {fmt.upper()} point cache needs a mesh (OBJ or glTF) for "
                             "the faces")
    elif mesh is not None:
        raise InputError(f"{p}: a separate mesh is only used with PC2/MDD point caches")
    return p, fmt, limits or DEFAULT_LIMITS


def _read_cache(fmt: str, path: Path, mesh: str | Path, *, fps: float | None,
                limits: Limits) -> Animation:
    mp, mfmt = mesh_format(mesh)
    connectivity = _reader(mfmt)(mp, fps=None, limits=limits)
    if fmt == "pc2":
        from codec.io.pc2 import read_pc2

        return read_pc2(path, connectivity, fps=fps, limits=limits)
    from codec.io.mdd import read_mdd

    return read_mdd(path, connectivity, fps=fps, limits=limits)


def read_animation(
    path: str | Path,
    *,
    fps: float | None = None,
    mesh: str | Path | None = None,
    limits: Limits | None = None,
) -> Animation:
    """Read any supported animation: an OBJ folder, .zip of OBJ, single .obj, .npz, .gltf,
    .glb, .pc2 or .mdd (the point caches need `mesh`, an OBJ or glTF giving the faces).

    `fps` overrides (or, for glTF, sets the sampling rate); positions come back float32
    `(T, V, 3)`. Every error is an InputError naming the file and the problem.
    """
    p, fmt, lim = check_request(path, fps=fps, mesh=mesh, limits=limits)
    kwargs: dict[str, object] = {"fps": fps, "limits": lim}
    if mesh is not None:
        kwargs["mesh"] = mesh
    return _reader(fmt)(p, **kwargs)


def output_format(path: str | Path) -> str:
    """The output format chosen by `path`: no extension or a trailing `/` = OBJ folder."""
    s = str(path)
    p = Path(s)
    if s.endswith(("/", "\\")) or p.suffix == "" or p.is_dir():
        return "obj-folder"
    ext = p.suffix.lower()
    fmt = {".zip": "obj-zip", ".npz": "npz", ".glb": "glb", ".gltf": "gltf", ".pc2": "pc2",
           ".mdd": "mdd"}.get(ext)
    if fmt is None:
        raise InputError(f"{p}: cannot write {ext!r} (use a folder, .zip, .npz, .glb, .gltf, "
                         ".pc2 or .mdd)")
    return fmt


def write_animation(anim: Animation, path: str | Path) -> None:
    """Write `anim` in the format chosen by the extension (see `output_format`)."""
    fmt = output_format(path)
    anim.validate(str(path))
    if fmt == "obj-folder":
        from codec.io.obj_sequence import write_obj_folder

        write_obj_folder(anim, path)
    elif fmt == "obj-zip":
        from codec.io.obj_sequence import write_obj_zip

        write_obj_zip(anim, path)
    elif fmt == "npz":
        from codec.io.npz import write_npz

        write_npz(anim, path)
    elif fmt == "pc2":
        from codec.io.pc2 import write_pc2

        write_pc2(anim, path)
    elif fmt == "mdd":
        from codec.io.mdd import write_mdd

        write_mdd(anim, path)
    else:
        from codec.io.gltf import write_gltf

        write_gltf(anim, path)


def convert(
    src: str | Path,
    dst: str | Path,
    *,
    fps: float | None = None,
    mesh: str | Path | None = None,
    limits: Limits | None = None,
) -> Animation:
    """Read `src` and write it to `dst` (formats by extension); returns the animation."""
    anim = read_animation(src, fps=fps, mesh=mesh, limits=limits)
    write_animation(anim, dst)
    return anim

