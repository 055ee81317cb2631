"""The codec's compiled (numba) kernels: warm-up for processes that must not pay for it later.

Kernels compile on their first call and are cached on disk (`cache=True`: next to the source,
or in `NUMBA_CACHE_DIR`), so only the first process after an install compiles (tens of
seconds); later processes load the cache (a fraction of a second). `warm_up()` makes that
happen now, e.g. before a test session or a server starts its worker processes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])


def kernel(fn: F) -> F:
    """Compile `fn` with numba (nopython, GIL released), cached on disk when a cache location
    is writable; without one (read-only install, no writable home or NUMBA_CACHE_DIR) it still
    compiles, only in memory, instead of failing at import."""
    try:
        compiled: Any = numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        compiled = numba.njit(nogil=True)(fn)
    return compiled  # type: ignore[no-any-return]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the encoder and the decoder by coding
    a tiny animation in each mode that reaches a distinct kernel signature."""
    from codec.coder import decode, encode
    from codec.sample import sample_animation

    anim = sample_animation(frames=9, rings=5, segments=6)
    for kwargs in ({"kg": 1.0}, {"bpvf": 24.0}, {"kg": 1.0, "spatial": False}):
        decode(encode(anim, **kwargs))  # type: ignore[arg-type]
