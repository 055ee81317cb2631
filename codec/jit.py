"""The codec's compiled (numba) kernels: loaded only when used, and a warm-up for processes that
must not pay for them later.

`@kernel` leaves the function a plain Python object until its first call: importing the codec
imports neither numba nor LLVM, so commands that run no kernel (`meshwave --help`, `info`,
`convert`) start in a fraction of the time. The first call makes the numba dispatcher
(nopython, GIL released) and puts it in place of every lazy kernel named in the function's
module, so kernels calling kernels compile as before. Kernels compile on their first call
with a given signature and are cached on disk (`cache=True`: next to the source, or in
`NUMBA_CACHE_DIR`), so only the first process after an install compiles (tens of seconds);
later processes load the cache (a fraction of a second). `warm_up()` makes that happen now,
e.g. before a test session or a server starts its worker processes.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])

_LOCK = threading.RLock()


def _compile(fn: Callable[..., Any]) -> Any:
    import numba

    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(nogil=True)(fn)


class LazyKernel:
    """A kernel not yet handed to numba: calling it (or `dispatcher()`) does that once."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.py_func = fn
        self.__name__ = getattr(fn, "__name__", "kernel")
        self.__qualname__ = getattr(fn, "__qualname__", self.__name__)
        self.__module__ = getattr(fn, "__module__", __name__)
        self.__doc__ = fn.__doc__
        self.__wrapped__ = fn
        self._compiled: Any = None

    def dispatcher(self) -> Any:
        """The numba dispatcher (made on first use; the lazy kernels in this function's module
        are replaced by their dispatchers so that numba can type calls between kernels)."""
        if self._compiled is None:
            with _LOCK:
                if self._compiled is None:
                    compiled = _compile(self.py_func)
                    self._compiled = compiled
                    namespace = getattr(self.py_func, "__globals__", {})
                    for name, value in list(namespace.items()):
                        if isinstance(value, LazyKernel):
                            namespace[name] = value.dispatcher()
        return self._compiled

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.dispatcher()(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:  # signatures, overloads, ...: the dispatcher's
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.dispatcher(), name)

    def __repr__(self) -> str:
        state = "compiled" if self._compiled is not None else "not loaded yet"
        return f"<kernel {self.__module__}.{self.__qualname__} ({state})>"


def kernel(fn: F) -> F:
    """Compile `fn` with numba (nopython, GIL released) on its first call, cached on disk when
    a cache location is writable; without one (read-only install, no writable home or
    NUMBA_CACHE_DIR) it still compiles, only in memory, instead of failing."""
    return cast(F, LazyKernel(fn))


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the encoder and the decoder by coding
    a tiny animation in each mode that reaches a distinct kernel signature."""
    from codec import segments
    from codec.coder import decode, encode
    from codec.sample import sample_animation

    anim = sample_animation(frames=9, rings=5, segments=6)
    for kwargs in ({"kg": 1.0}, {"bpvf": 30.0}, {"kg": 1.0, "spatial": False}):
        decode(encode(anim, **kwargs))  # type: ignore[arg-type]
    # the quality layers' kernels (codec/layers.py: the default stream's segments)
    segments.decode(segments.encode(anim, kg=0.1))


def warm_encoder() -> None:
    """Load the kernels of the default (layered) encoder, at any rate target, for a process
    about to fork encoding workers (codec/segments.py): one tiny segmented encode, about the
    cost of the loading itself (`warm_up` covers the decoder and every mode, ~2x the CPU)."""
    from codec import segments
    from codec.sample import sample_animation

    segments.encode(sample_animation(frames=9, rings=5, segments=6), kg=0.1)
