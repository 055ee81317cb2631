"""A short soak (benchmarks/bench_soak.py, 18 s of workload, its first 6 s a warm-up) against a
real server process: uploads, progressive fetches by three clients, deletes and bad requests.
No 5xx, no transport error, no unexpected answer; the API process's open files back at their
post-warm-up count once the clients have gone; its RSS growth after warm-up under a bound."""

from __future__ import annotations

from pathlib import Path

from benchmarks.bench_soak import run_soak, write_outputs
from tests.service_helpers import needs_codec

pytestmark = needs_codec

SECONDS = 18.0
CACHE_MB = 4.0
RSS_BOUND = int((2 * CACHE_MB + 24) * (1 << 20))
"""API RSS growth allowed after warm-up: twice the stream cache (4 MiB here; the records'
cache is count-bounded and small for these animations) plus 24 MiB of allocator and
import slack. The 20-minute soak grew far less (service/README.md)."""


def test_short_soak(tmp_path: Path) -> None:
    res = run_soak(
        SECONDS, fetchers=3, sample_s=1.0, warmup_s=6.0, cache_mb=CACHE_MB, think_s=0.005,
        work=tmp_path / "work",
    )  # fmt: skip
    summary = write_outputs(res, tmp_path / "out", RSS_BOUND)
    assert res.requests > 200, summary  # the workload ran
    assert res.uploads >= 1 and res.by_kind.get("bad", 0) > 20, summary
    assert res.fives() == 0, summary
    assert not res.counts.get("err"), summary
    assert not res.unexpected, summary
    assert res.end.api_fds <= res.baseline.api_fds + 2, summary
    assert max(s.api_fds for s in res.samples) > res.baseline.api_fds, summary  # sampled live
    assert res.rss_growth() < RSS_BOUND, summary
    assert res.problems(RSS_BOUND) == [], summary
