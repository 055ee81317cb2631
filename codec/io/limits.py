"""Resource limits every reader enforces on untrusted input (overridable per call)."""

from __future__ import annotations

from dataclasses import dataclass

MAX_ZIP_ENTRIES = 20_000
"""Most entries a .zip (or .npz) may list in its central directory."""

MAX_UNCOMPRESSED_BYTES = 2 * 1024**3
"""Most bytes all entries of a .zip (or .npz) may declare uncompressed, and may really inflate
to while read, in total."""

MAX_COMPRESSION_RATIO = 200
"""Highest inflated/compressed ratio of a zip member (checked once it passes 16 MiB): OBJ text
deflates 3-10:1, a bomb of repeated lines or zeros 1000:1 and far more."""

MAX_VERTICES = 10_000_000
"""Most vertices one frame (an OBJ file, a glTF scene, a cache record) may have."""

MAX_FACES = 20_000_000
"""Most faces one mesh may have."""

MAX_CORNERS = 60_000_000
"""Most face corners (indices) one mesh may have, all faces together."""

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
    max_compression_ratio: float = MAX_COMPRESSION_RATIO
    max_vertices: int = MAX_VERTICES
    max_faces: int = MAX_FACES
    max_corners: int = MAX_CORNERS
    max_json_bytes: int = MAX_JSON_BYTES
    max_file_bytes: int = MAX_FILE_BYTES
    max_gltf_items: int = MAX_GLTF_ITEMS
    max_decoded_bytes: int = MAX_DECODED_BYTES
    max_frames: int = MAX_FRAMES
    max_position_bytes: int = MAX_POSITION_BYTES


DEFAULT_LIMITS = Limits()
