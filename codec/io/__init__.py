"""Readers and writers for the animation files people have.

Every reader returns a `codec.Animation` (positions `(T, V, 3)` float32, polygon faces, fps,
optional static UVs in OBJ convention: v = 0 at the image bottom); every error is an
`InputError` naming the file and what is wrong (frame, line, entry or byte offset if known).

- `read_animation(path, *, fps=None, mesh=None, limits=None)`: a folder of OBJ frames, a .zip of
  them, a single .obj, .npz, .gltf/.glb (morph, skinned and node animation baked per frame),
  .pc2/.mdd (with `mesh` for the faces). Chosen by extension, then by sniffing the content.
- `read_obj_frames(paths)`: several OBJ files (e.g. uploaded), natural order by file name.
- `write_animation(anim, path)`: folder (no extension or trailing `/`), .zip, .npz, .glb,
  .gltf, .pc2, .mdd, by extension. `convert(src, dst, ...)` reads then writes.
- `open_frames(path, ...)`: a FrameSource reading a frame range at a time (`read(a, b)`);
  `probe(path, ...)`: real frame/vertex/face/corner counts, cheaply; `open_writer(path, ...)`:
  an incremental writer (OBJ folder/zip, PC2). See `codec.io.frames`.
- `Limits` / the `MAX_*` constants bound what untrusted input may make us read or allocate.

OBJ sequences carry no frame rate: `fps` defaults to 30 unless given.
"""

from codec.io.frames import open_writer
from codec.io.limits import (
    DEFAULT_LIMITS,
    MAX_COMPRESSION_RATIO,
    MAX_CORNERS,
    MAX_DECODED_BYTES,
    MAX_FACES,
    MAX_FILE_BYTES,
    MAX_FRAMES,
    MAX_GLTF_ITEMS,
    MAX_JSON_BYTES,
    MAX_POSITION_BYTES,
    MAX_UNCOMPRESSED_BYTES,
    MAX_VERTICES,
    MAX_ZIP_ENTRIES,
    Limits,
)
from codec.io.obj_sequence import natural_key, read_obj_frames
from codec.io.registry import (
    convert,
    open_frames,
    output_format,
    probe,
    read_animation,
    sniff_format,
    write_animation,
)

__all__ = [
    "DEFAULT_LIMITS",
    "MAX_COMPRESSION_RATIO",
    "MAX_CORNERS",
    "MAX_DECODED_BYTES",
    "MAX_FACES",
    "MAX_FILE_BYTES",
    "MAX_FRAMES",
    "MAX_GLTF_ITEMS",
    "MAX_JSON_BYTES",
    "MAX_POSITION_BYTES",
    "MAX_UNCOMPRESSED_BYTES",
    "MAX_VERTICES",
    "MAX_ZIP_ENTRIES",
    "Limits",
    "convert",
    "natural_key",
    "open_frames",
    "open_writer",
    "output_format",
    "probe",
    "read_animation",
    "read_obj_frames",
    "sniff_format",
    "write_animation",
]
