"""codec/jit.py: the lazy kernel decorator and the warm-up."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numba
import numpy as np

from codec import jit

ROOT = Path(__file__).resolve().parents[1]


def test_kernel_compiles_without_a_cache_location(monkeypatch):
    """Where numba finds no writable cache location it raises at decoration time; the codec
    must still import and run (compiled in memory)."""
    real = numba.njit

    def njit(*args, **kwargs):
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)

    def total(x):
        s = 0
        for v in x:
            s += v
        return s

    compiled = jit.kernel(total)
    assert "not loaded yet" in repr(compiled)
    assert compiled(np.arange(10)) == 45
    assert isinstance(compiled.dispatcher(), numba.core.registry.CPUDispatcher)
    assert compiled.signatures  # the dispatcher's attributes pass through


def _inner(x):
    return x * 2


def _outer(x):
    return _inner(x) + 1


def test_a_kernel_calling_a_kernel_compiles(monkeypatch):
    inner, outer = jit.kernel(_inner), jit.kernel(_outer)
    monkeypatch.setitem(globals(), "_inner", inner)  # as a module's decorated kernels are
    assert outer(20) == 41
    assert isinstance(globals()["_inner"], numba.core.registry.CPUDispatcher)


def test_importing_the_decoder_loads_no_numba():
    code = ("import sys, codec.decoder, codec.coder, codec.io; "
            "print(sorted(m for m in ('numba', 'llvmlite') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True, timeout=120)
    assert out.stdout.strip() == "[]"


def test_warm_up_runs():
    jit.warm_up()  # compiles or loads every kernel: must not raise
