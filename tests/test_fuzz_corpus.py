"""Replay the fuzz corpus (tests/fuzz/corpus/<target>/: every crash found, and the inputs a
campaign kept for their coverage) and the golden streams through their harnesses: each input
returns or raises its decoder's documented error, within a time and an allocation bound."""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import pytest

from tests.fuzz.targets import CORPUS, MAX_LEN, TARGETS, golden_streams, run

MAX_SECONDS = 10.0
"""CPU seconds per input (the fuzzer's own timeout; the inputs take milliseconds)."""
MAX_TRACED_BYTES = 512 << 20
"""Peak traced allocation per input (numpy arrays included) for inputs of <= MAX_LEN bytes."""


def _cases() -> list[tuple[str, Path]]:
    out = []
    for d in sorted(p for p in CORPUS.iterdir() if p.is_dir()):
        out += [(d.name, f) for f in sorted(d.iterdir()) if f.is_file()]
    return out


def test_the_corpus_names_known_targets() -> None:
    dirs = {p.name for p in CORPUS.iterdir() if p.is_dir()}
    assert dirs <= set(TARGETS), dirs - set(TARGETS)
    assert _cases(), "the crash corpus is empty"


@pytest.mark.parametrize("target", sorted({t for t, _ in _cases()}))
def test_corpus_replays_cleanly(target: str) -> None:
    files = [f for t, f in _cases() if t == target]
    run(TARGETS[target], b"")  # the harness's one-time set-up (band: encoding its heads), untimed
    tracemalloc.start()
    try:
        for f in files:
            data = f.read_bytes()
            assert len(data) <= MAX_LEN, f
            tracemalloc.reset_peak()
            t0 = time.process_time()  # CPU time: the machine's load does not count
            run(TARGETS[target], data)
            elapsed = time.process_time() - t0
            peak = tracemalloc.get_traced_memory()[1]
            assert elapsed < MAX_SECONDS, f"{f}: {elapsed:.1f} s of CPU"
            assert peak < MAX_TRACED_BYTES, f"{f}: {peak >> 20} MiB allocated"
    finally:
        tracemalloc.stop()


def test_goldens_decode_through_the_harnesses() -> None:
    """The harnesses themselves work: every golden stream decodes (CRCs unchanged)."""
    from tests.fuzz.targets import fix_crcs

    for data in golden_streams():
        assert fix_crcs(data) == data
        run(TARGETS["mwv"], data)
        run(TARGETS["mwv_units"], data)
