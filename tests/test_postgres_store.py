"""The SQL metadata store on PostgreSQL (a real server, each test its own database) and on
SQLite through the same code: job lifecycle, schema migrations, concurrent claims, and a
database that becomes unreachable and comes back (no restart)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.storage.meta import AnimationRecord
from service.storage.sql import (
    SCHEMA_VERSION,
    MetadataUnavailable,
    PostgresMetadataStore,
    SQLMetadataStore,
    open_metadata_store,
)
from tests.pg_helpers import PG_HOST, PG_PORT, TcpProxy, fresh_database, via_proxy


def _rec(i: int, owner: str = "k") -> AnimationRecord:
    return AnimationRecord(
        id=f"a{i}",
        owner=owner,
        public=False,
        params={"kg": 0.5},
        inputs=[{"role": "frame", "key": f"animations/a{i}/upload/f.obj", "filename": "f.obj"}],
        created_at=1000.0 + i,
    )


@pytest.fixture
def pg_url() -> Iterator[str]:
    with fresh_database() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[SQLMetadataStore]:
    if request.param == "sqlite":
        s = open_metadata_store(None, tmp_path / "m.sqlite3")
    else:
        s = open_metadata_store(request.getfixturevalue("pg_url"), tmp_path / "unused")
    assert s.dialect == request.param
    yield s
    s.close()


def test_job_lifecycle(store: SQLMetadataStore) -> None:
    for i in range(3):
        store.create(_rec(i))
    assert store.count_active("k") == 3 and store.count_queued() == 3
    first = store.start("a0", "w1", "m0", 30.0)
    assert first is not None and first.id == "a0" and first.attempts == 1
    assert store.count_queued() == 2
    got = store.get("a0")
    assert got is not None and got.status == "running" and got.params == {"kg": 0.5}
    store.set_progress("a0", 0.5)
    store.set_segments("a0", 1, 4)
    got = store.get("a0")
    assert (
        got is not None
        and got.progress == 0.5
        and (got.segments_done, got.segments_total)
        == (
            1,
            4,
        )
    )
    assert not store.finish("a1", {"x": 1})  # not running: refused
    assert store.finish("a0", {"x": 1, "levels": [1, 2]})
    done = store.get("a0")
    assert done is not None and done.result == {"x": 1, "levels": [1, 2]}
    assert done.created_at == 1000.0 and done.finished_at is not None
    assert abs(done.finished_at - time.time()) < 60  # double precision timestamps
    assert not store.fail("a0", "late")  # done stays done
    items, total = store.page(0, 2)
    assert total == 3 and [r.id for r in items] == ["a2", "a1"]
    store.create(_rec(7, owner="other"))
    assert [r.id for r in store.page(0, 10, "other")[0]] == ["a7"]
    assert store.page(0, 10, "nobody") == ([], 0)
    assert store.delete("a2") and not store.delete("a2")
    assert store.get("a2") is None
    with pytest.raises(Exception):  # noqa: B017 - the engine's own integrity error
        store.create(_rec(1))  # the id exists
    assert store.count_active("k") == 1  # a1 queued (a0 done, a2 deleted)
    assert store.usable()


def test_migrations_run_once_and_are_recorded(pg_url: str, tmp_path: Path) -> None:
    a = PostgresMetadataStore(pg_url)
    a.init()
    assert a.migrate() == SCHEMA_VERSION  # already current: nothing to do
    a.create(_rec(0))
    b = PostgresMetadataStore(pg_url)  # a second replica starting: same schema, same rows
    b.init()
    assert b.get("a0") is not None
    a.close()
    b.close()
    sq = open_metadata_store(f"sqlite:///{tmp_path / 's.sqlite3'}", tmp_path / "unused")
    assert sq.dialect == "sqlite" and sq.migrate() == SCHEMA_VERSION
    sq.close()


def test_concurrent_starts_take_each_job_once(pg_url: str) -> None:
    """Four processes' stores (their own pools) each try to start every job, with their own
    message tokens under live leases: each job is started exactly once (row locks)."""
    setup = PostgresMetadataStore(pg_url)
    setup.init()
    for i in range(30):
        setup.create(_rec(i))
    started: list[tuple[str, str]] = []
    lock = threading.Lock()

    def starter(name: str) -> None:
        s = PostgresMetadataStore(pg_url, max_size=2)
        s.init()
        for i in range(30):
            if s.start(f"a{i}", name, f"{name}-m{i}", 60.0) is not None:
                with lock:
                    started.append((f"a{i}", name))
        s.close()

    threads = [threading.Thread(target=starter, args=(f"w{k}",)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert sorted(a for a, _ in started) == sorted(f"a{i}" for i in range(30))  # each once
    for aid, holder in started:
        rec = setup.get(aid)
        assert rec is not None and rec.attempts == 1 and rec.lease_holder == holder
    assert setup.count_queued() == 0
    setup.close()


def test_unreachable_database_and_recovery(pg_url: str) -> None:
    proxy = TcpProxy(PG_HOST, PG_PORT)
    try:
        s = PostgresMetadataStore(via_proxy(pg_url, proxy))
        s._b.timeout_s = 2.0  # type: ignore[attr-defined]
        s.init()
        s.create(_rec(0))
        proxy.cut()
        t0 = time.monotonic()
        with pytest.raises(MetadataUnavailable):
            s.create(_rec(1))
        with pytest.raises(MetadataUnavailable):
            s.get("a0")
        assert not s.usable()
        assert time.monotonic() - t0 < 15  # bounded waits, no hang
        proxy.restore()
        deadline = time.monotonic() + 15
        while not s.usable():
            assert time.monotonic() < deadline, "the pool did not reconnect"
            time.sleep(0.2)
        s.create(_rec(1))  # the same store object: no restart
        assert [r.id for r in s.page(0, 10)[0]] == ["a1", "a0"]
        s.close()
    finally:
        proxy.close()


def test_leases(store: SQLMetadataStore) -> None:
    store.create(_rec(0))
    first = store.start("a0", "w1", "m1", 30.0)
    assert first is not None and first.status == "running" and first.attempts == 1
    assert store.start("a0", "w2", "m2", 30.0) is None  # a duplicate under a live lease
    assert store.renew("a0", "w1", "m1", 30.0)
    assert not store.renew("a0", "w2", "m1", 30.0)  # not its holder
    again = store.start("a0", "w2", "m1", 0.0)  # the same message redelivered: taken over
    assert again is not None and again.attempts == 2 and again.lease_holder == "w2"
    time.sleep(0.01)
    late = store.start("a0", "w3", "m3", 30.0)  # lapsed lease (0 s): taken over
    assert late is not None and late.attempts == 3
    got = store.get("a0")
    assert got is not None and (got.lease_holder, got.lease_token) == ("w3", "m3")
    assert not store.renew("a0", "w2", "m1", 30.0)  # taken over: the old holder must stop
    assert store.finish("a0", {"ok": True})
    assert store.start("a0", "w4", "m4", 30.0) is None  # finished
