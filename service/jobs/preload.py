"""Imported by the worker forkserver before it forks any worker: loads the codec's compiled
kernels once (`codec.jit.warm_up`), so that every encoding worker inherits them instead of
loading (or, right after an install, compiling) them again. In the forkserver it also asks the
kernel to kill it when the server dies (`die_with_parent`) and ignores SIGTERM/SIGINT (so do
the workers it forks: only their supervisor stops them)."""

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
    import signal

    from service.jobs.worker import die_with_parent

    die_with_parent()
    # the forkserver and the encoders it forks (which inherit this) ignore SIGTERM and SIGINT:
    # a stop that signals the whole process tree or group (systemd's control-group stop,
    # Ctrl-C in a terminal, `docker stop` behind an init) must not kill running jobs while
    # their supervisor lets them finish within the grace period; the supervisor stops them
    # with SIGKILL, and they die with it (PR_SET_PDEATHSIG)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

_t0 = time.monotonic()
try:
    warm_up()
except Exception:  # a failed warm-up only costs the workers time; never the forkserver
    _log.exception("codec kernel warm-up failed")
else:
    _seconds = time.monotonic() - _t0
    if _seconds > 5.0:  # the first run after an install compiles them (cached from now on)
        _log.warning("compiled the codec's kernels in %.0f s (once per install)", _seconds)
