"""Resource limits every reader enforces on untrusted input (overridable per call)."""

from __future__ import annotations

from dataclasses import dataclass

MAX_ZIP_ENTRIES = 20_000
"""Most entries a .zip (or .npz) may list in its central directory."""

MAX_UNCOMPRESSED_BYTES = 2 * 1024**3
"""Most bytes all entries of a .zip (or .npz) may declare uncompressed, in total."""

MAX_JSON_BYTES = 64 * 1024**2
"""Largest glTF JSON document (the .gltf file or the GLB JSON chunk), in bytes."""

MAX_FILE_BYTES = 4 * 1024**3
"""Largest single input file (an OBJ frame, a GLB, a buffer, a point cache), in bytes."""

MAX_GLTF_ITEMS = 100_000
"""Most entries any top-level glTF array (nodes, accessors, meshes, ...) may have."""

MAX_DECODED_BYTES = 4 * 1024**3
"""Most bytes a glTF's accessors (and morph-target arrays) may decode to, in total."""

MAX_FRAMES = 200_000
"""Most frames a reader will produce (glTF sampling at a given fps, point-cache headers)."""

MAX_POSITION_BYTES = 8 * 1024**3
"""Largest decoded `(T, V, 3)` float32 position array, in bytes."""


@dataclass(frozen=True)
class Limits:
    """Per-call limits; the defaults are the module constants above."""

    max_zip_entries: int = MAX_ZIP_ENTRIES
    max_uncompressed_bytes: int = MAX_UNCOMPRESSED_BYTES
    max_json_bytes: int = MAX_JSON_BYTES
    max_file_bytes: int = MAX_FILE_BYTES
    max_gltf_items: int = MAX_GLTF_ITEMS
    max_decoded_bytes: int = MAX_DECODED_BYTES
    max_frames: int = MAX_FRAMES
    max_position_bytes: int = MAX_POSITION_BYTES


DEFAULT_LIMITS = Limits()
