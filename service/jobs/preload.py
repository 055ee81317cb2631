"""Imported by the worker forkserver before it forks any worker: loads the codec's compiled
kernels once (`codec.jit.warm_up`), so that every encoding worker inherits them instead of
loading (or, right after an install, compiling) them again."""

from __future__ import annotations

import logging

from codec.jit import warm_up

try:
    warm_up()
except Exception:  # a failed warm-up only costs the workers time; never the forkserver
    logging.getLogger(__name__).exception("codec kernel warm-up failed")
