"""meshwave codec: temporal-wavelet compression of mesh animations (no web code here)."""

from codec.animation import Animation, Faces
from codec.errors import FormatError, InputError, MeshwaveError

__all__ = ["Animation", "Faces", "FormatError", "InputError", "MeshwaveError"]
