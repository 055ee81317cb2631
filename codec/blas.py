"""One BLAS thread while encoding, so that the stream's bytes do not depend on the machine's
thread settings.

A multithreaded BLAS splits reductions (dot products, the Householder updates of the
eigensolvers) differently for different thread counts; the last bits of the float results
change, and with them a rounding in the rate searches or a quantization index: the same input
gave 54 694 bytes with one thread and 54 710 with two. Inside `single_threaded_blas()` every
BLAS library loaded in the process (numpy's, scipy's) runs on one thread.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from threadpoolctl import ThreadpoolController

_lock = threading.Lock()
_depth = 0
_saved: Any = None  # the controller's limiter while any caller is inside
_controller: ThreadpoolController | None = None


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit every loaded BLAS to one thread for the duration (re-entrant and safe across
    threads: the limit is process-wide, set by the first caller in and lifted by the last out).
    """
    global _depth, _saved, _controller
    with _lock:
        if _depth == 0:
            if _controller is None:
                # scipy bundles its own OpenBLAS, loaded with scipy.linalg (imported lazily
                # by codec/basis.py): load it first, the controller sees the libraries loaded
                import scipy.linalg  # noqa: F401

                _controller = ThreadpoolController()
            _saved = _controller.limit(limits=1, user_api="blas")
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                _saved.restore_original_limits()
                _saved = None
