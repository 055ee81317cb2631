"""Readers and writers for the animation files people have (OBJ sequences, .npz, glTF/GLB,
PC2/MDD point caches). Every reader returns a `codec.Animation`; every error is an
`InputError` naming the file and the problem."""

from codec.io.limits import (
    DEFAULT_LIMITS,
    MAX_FILE_BYTES,
    MAX_FRAMES,
    MAX_GLTF_ITEMS,
    MAX_JSON_BYTES,
    MAX_POSITION_BYTES,
    MAX_UNCOMPRESSED_BYTES,
    MAX_ZIP_ENTRIES,
    Limits,
)
from codec.io.obj_sequence import natural_key, read_obj_frames
from codec.io.registry import convert, output_format, read_animation, sniff_format, write_animation

__all__ = [
    "DEFAULT_LIMITS",
    "MAX_FILE_BYTES",
    "MAX_FRAMES",
    "MAX_GLTF_ITEMS",
    "MAX_JSON_BYTES",
    "MAX_POSITION_BYTES",
    "MAX_UNCOMPRESSED_BYTES",
    "MAX_ZIP_ENTRIES",
    "Limits",
    "convert",
    "natural_key",
    "output_format",
    "read_animation",
    "read_obj_frames",
    "sniff_format",
    "write_animation",
]
