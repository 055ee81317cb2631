"""Imported by the worker forkserver before it forks any worker: loads the codec's compiled
kernels once (`codec.jit.warm_up`), so that every encoding worker inherits them instead of
loading (or, right after an install, compiling) them again."""

from __future__ import annotations

import logging
import time

from codec.jit import warm_up

_log = logging.getLogger("meshwave.jobs")

_t0 = time.monotonic()
try:
    warm_up()
except Exception:  # a failed warm-up only costs the workers time; never the forkserver
    _log.exception("codec kernel warm-up failed")
else:
    _seconds = time.monotonic() - _t0
    if _seconds > 5.0:  # the first run after an install compiles them (cached from now on)
        _log.warning("compiled the codec's kernels in %.0f s (once per install)", _seconds)
