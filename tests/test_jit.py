"""codec/jit.py: the kernel decorator and the warm-up."""

from __future__ import annotations

import numba
import numpy as np

from codec import jit


def test_kernel_compiles_without_a_cache_location(monkeypatch):
    """Where numba finds no writable cache location it raises at decoration time; the codec
    must still import and run (compiled in memory)."""
    real = numba.njit

    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x'")
        return real(*args, **kwargs)

    monkeypatch.setattr(jit.numba, "njit", njit)

    def total(x):
        s = 0
        for v in x:
            s += v
        return s

    compiled = jit.kernel(total)
    assert compiled(np.arange(10)) == 45
    assert isinstance(compiled, numba.core.registry.CPUDispatcher)


def test_warm_up_runs():
    jit.warm_up()  # compiles or loads every kernel: must not raise
