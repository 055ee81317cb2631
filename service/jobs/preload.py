"""Imported by the worker forkserver before it forks any worker: loads the codec's compiled
kernels once (`codec.jit.warm_up`), so that every encoding worker inherits them instead of
loading (or, right after an install, compiling) them again. In the forkserver it also asks the
kernel to kill it when the server dies (`die_with_parent`)."""

from __future__ import annotations

import logging
import time

from codec.jit import warm_up

_log = logging.getLogger("meshwave.jobs")


def _in_forkserver() -> bool:
    try:
        with open("/proc/self/cmdline", "rb") as fh:
            return b"multiprocessing.forkserver" in fh.read()
    except OSError:
        return False


if _in_forkserver():  # (not a process that merely imports this module): die with the server
    from service.jobs.worker import die_with_parent

    die_with_parent()

_t0 = time.monotonic()
try:
    warm_up()
except Exception:  # a failed warm-up only costs the workers time; never the forkserver
    _log.exception("codec kernel warm-up failed")
else:
    _seconds = time.monotonic() - _t0
    if _seconds > 5.0:  # the first run after an install compiles them (cached from now on)
        _log.warning("compiled the codec's kernels in %.0f s (once per install)", _seconds)
