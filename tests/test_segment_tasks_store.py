"""The metadata store's side of segment tasks (service/storage/sql.py), on SQLite and on a
real PostgreSQL (its own database): a split recorded once, task leases and takeover, a
task done once however often it is reported, the last segments finishing together in
separate connections (as separate worker processes do) with exactly one seeing the count
complete, the assemble refused before every segment is stored, and nothing left after a
delete."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.storage.meta import ASSEMBLE, AnimationRecord
from service.storage.sql import SQLMetadataStore, open_metadata_store
from tests.pg_helpers import fresh_database


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'm.sqlite3'}"
    else:
        with fresh_database() as pg:
            yield pg


def _split_job(store: SQLMetadataStore, anim_id: str, total: int) -> None:
    store.create(AnimationRecord(id=anim_id, owner="k", public=False, params={"kg": 0.5},
                                 inputs=[]))  # fmt: skip
    assert store.start(anim_id, "w0", "job-msg", 30.0) is not None
    assert store.split(anim_id, "w0", "job-msg", total, {"kg_targets": [0.25]}, {})
    store.split_enqueued(anim_id)


def test_split_tasks_done_once_and_leases(url: str, tmp_path: Path) -> None:
    store = open_metadata_store(url, tmp_path / "unused")
    try:
        store.create(AnimationRecord(id="a", owner="k", public=False, params={}, inputs=[]))
        assert store.start("a", "w0", "job-msg", 30.0) is not None
        assert not store.split("a", "w1", "other-msg", 3, None, {})  # not the job's holder
        assert store.split("a", "w0", "job-msg", 3, {"kg_targets": [0.25]}, {0: (10, "ab")})
        # the job message delivered again before the split was enqueued: split again, the
        # segment already done stays done
        assert store.start("a", "w0", "job-msg", 30.0) is not None
        assert store.split("a", "w0", "job-msg", 3, {"kg_targets": [0.25]}, {})
        plan = store.segment_plan("a")
        assert plan is not None and plan.total == 3 and plan.hint == {"kg_targets": [0.25]}
        assert [plan.tasks[i].status for i in (0, 1, 2, ASSEMBLE)] == [
            "done", "queued", "queued", "queued"]  # fmt: skip
        assert plan.tasks[0].sha256 == "ab"
        store.split_enqueued("a")
        assert store.start("a", "w0", "job-msg", 30.0) is None  # a stale job message
        rec = store.get("a")
        assert rec is not None and (rec.segments_done, rec.segments_total) == (1, 3)

        assert store.start_task("a", 0, "w1", "m0", 30.0) is None  # done already
        assert store.start_task("a", ASSEMBLE, "w1", "ma", 30.0) is None  # too early
        t1 = store.start_task("a", 1, "w1", "m1", 0.2)
        assert t1 is not None and t1.attempts == 1
        assert store.start_task("a", 1, "w2", "m1-dup", 30.0) is None  # a duplicate, live lease
        assert store.renew_task("a", 1, "w1", "m1", 0.2)
        time.sleep(0.3)  # w1's lease lapses: taken over (its worker was killed)
        t1b = store.start_task("a", 1, "w2", "m1", 30.0)
        assert t1b is not None and t1b.attempts == 2
        assert not store.renew_task("a", 1, "w1", "m1", 30.0)
        assert store.task_done("a", 1, "w1", "m1", 5, "cd")[0] == "taken"
        assert store.task_done("a", 1, "w2", "m1", 5, "cd") == ("ok", 2, 3)
        assert store.task_done("a", 1, "w2", "m1", 5, "cd")[0] == "taken"  # reported twice
        rec = store.get("a")
        assert rec is not None and rec.segments_done == 2 and 0.05 < rec.progress < 0.9

        assert store.start_task("a", 2, "w1", "m2", 30.0) is not None
        store.release_task("a", 2, "w1", "m2")  # a graceful stop: the message goes back
        assert store.start_task("a", 2, "w2", "m2", 30.0) is not None
        assert store.task_done("a", 2, "w2", "m2", 7, "ef") == ("ok", 3, 3)
        assembling = store.start_task("a", ASSEMBLE, "w1", "ma", 30.0)
        assert assembling is not None and assembling.attempts == 1

        assert store.delete("a")
        assert store.segment_plan("a") is None
        assert store.task_done("a", 2, "w2", "m2", 7, "ef")[0] == "gone"
        assert store.start_task("a", 1, "w2", "m1", 30.0) is None
    finally:
        store.close()


@pytest.mark.parametrize("rounds", [6])
def test_last_segments_together_one_assembles(url: str, tmp_path: Path, rounds: int) -> None:
    """Every segment of a job finishing at the same moment, each in its own connection:
    exactly one sees done == total, every time."""
    total = 4
    stores = [open_metadata_store(url, tmp_path / "unused") for _ in range(total)]
    try:
        for r in range(rounds):
            aid = f"job{r}"
            _split_job(stores[0], aid, total)
            for i in range(total):
                assert stores[i].start_task(aid, i, f"w{i}", f"m{i}", 30.0) is not None
            gate = threading.Barrier(total)
            results: list[tuple[str, int, int]] = []

            def finish(i: int, aid: str = aid, gate: threading.Barrier = gate,
                       results: list[tuple[str, int, int]] = results) -> None:  # fmt: skip
                gate.wait()
                results.append(stores[i].task_done(aid, i, f"w{i}", f"m{i}", 1, "x"))

            threads = [threading.Thread(target=finish, args=(i,)) for i in range(total)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert sorted(n for _, n, _ in results) == [1, 2, 3, 4], results
            assert [s for s, n, t in results if n == t] == ["ok"], results
    finally:
        for s in stores:
            s.close()
