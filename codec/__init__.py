"""meshwave codec: temporal-wavelet compression of mesh animations (no web code here).

The names below are loaded on first use (PEP 562), so `import codec.errors` (the command
line's parser) does not import numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from codec.animation import Animation, Faces
    from codec.errors import FormatError, InputError, MeshwaveError

__all__ = ["Animation", "Faces", "FormatError", "InputError", "MeshwaveError"]

_HOME = {"Animation": "codec.animation", "Faces": "codec.animation",
         "FormatError": "codec.errors", "InputError": "codec.errors",
         "MeshwaveError": "codec.errors"}


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'codec' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(home), name)
    globals()[name] = value
    return value
