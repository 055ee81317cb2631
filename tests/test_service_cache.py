"""The in-memory cache of finished animations and the lock-free metadata reads: bounds,
invalidation on delete (also against a request racing the delete), and that a read does not
wait for a writer."""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.cache import StreamCache
from service.storage.meta import AnimationRecord, SQLiteMetadataStore
from tests.service_helpers import (
    Server,
    grid_animation,
    needs_codec,
    obj_frames,
    running_server,
    upload,
    wait_job,
)


def _rec(anim_id: str, status: str = "done") -> AnimationRecord:
    return AnimationRecord(
        id=anim_id, owner="k", public=False, params={}, inputs=[], status=status, result={}
    )


def test_only_finished_records_are_cached() -> None:
    cache = StreamCache()
    for status in ("queued", "running"):
        cache.put_record(_rec("a", status), cache.epoch())
        assert cache.record("a") is None
    for status in ("done", "failed"):
        rec = _rec(status, status)
        cache.put_record(rec, cache.epoch())
        assert cache.record(status) is rec


def test_records_bounded_lru() -> None:
    cache = StreamCache(max_records=2)
    for i in range(3):
        cache.put_record(_rec(f"a{i}"), cache.epoch())
        cache.record("a0")  # keep a0 recently used
    assert cache.record("a0") is not None and cache.record("a2") is not None
    assert cache.record("a1") is None


def test_levels_bounded_by_bytes() -> None:
    cache = StreamCache(max_level_bytes=400)
    for k in range(5):
        cache.put_level("a", k, bytes(100), cache.epoch())
    assert cache.stats()["level_bytes"] <= 400
    assert cache.level("a", 0) is None and cache.level("a", 4) == bytes(100)
    cache.put_level("a", 9, bytes(101), cache.epoch())  # > a quarter of the budget: not kept
    assert cache.level("a", 9) is None
    assert StreamCache(max_level_bytes=0).stats()["levels"] == 0


def test_invalidate_and_stale_puts_dropped() -> None:
    cache = StreamCache()
    rec = _rec("a")
    cache.put_record(rec, cache.epoch())
    cache.put_level("a", 0, b"x", cache.epoch())
    assert cache.derived(rec, "status", lambda: b"{}") == b"{}"
    assert cache.derived(rec, "status", lambda: b"other") == b"{}"  # built once
    seen = cache.epoch()  # a request reads the store / blob before the delete ...
    cache.invalidate("a")
    assert cache.record("a") is None and cache.level("a", 0) is None
    cache.put_record(rec, seen)  # ... and stores what it read after: dropped
    cache.put_level("a", 0, b"x", seen)
    assert cache.record("a") is None and cache.level("a", 0) is None
    assert cache.stats() == {"records": 0, "levels": 0, "level_bytes": 0}


def test_store_read_does_not_wait_for_a_writer(tmp_path: Path) -> None:
    store = SQLiteMetadataStore(tmp_path / "m.sqlite3")
    store.init()
    store.create(_rec("a0", "queued"))
    other = sqlite3.connect(tmp_path / "m.sqlite3", isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another writer holds the write lock
    try:
        t0 = time.monotonic()
        got = store.get("a0")
        assert got is not None and got.status == "queued"
        assert store.count_active("k") == 1
        assert store.page(0, 10)[1] == 1
        assert time.monotonic() - t0 < 5.0  # was: waited for the lock (timeout 30 s)
    finally:
        other.execute("ROLLBACK")
        other.close()
    store.start("a0", "w", "m0", 30.0)  # writes are seen by the next read at once
    assert store.get("a0").status == "running"  # type: ignore[union-attr]
    store.close()


# -- live server ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(
        tmp_path_factory.mktemp("cache") / "data", api_keys="cache-test-key-1"
    ) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client(key="cache-test-key-1") as c:
        yield c


@needs_codec
def test_streamed_then_deleted_answers_404(srv: Server, client: httpx.Client) -> None:
    aid = upload(client, obj_frames(grid_animation(nx=5, ny=5, frames=6)), levels=1).json()["id"]
    assert wait_job(client, aid)["status"] == "done"
    man = client.get(f"/v1/animations/{aid}/manifest")
    assert man.status_code == 200 and man.headers["content-type"] == "application/json"
    first = [client.get(lv["url"]) for lv in man.json()["levels"]]
    again = [client.get(lv["url"]) for lv in man.json()["levels"]]  # from the cache
    for a, b, lv in zip(first, again, man.json()["levels"], strict=True):
        assert a.status_code == b.status_code == 200 and a.content == b.content
        assert int(b.headers["content-length"]) == lv["length"] == len(b.content)
        assert a.headers["etag"] == b.headers["etag"]
    assert client.get(f"/v1/animations/{aid}/manifest").content == man.content
    assert client.delete(f"/v1/animations/{aid}").status_code == 204
    for path in ("", "/manifest", "/levels/0", "/levels/1", "/bitstream"):
        r = client.get(f"/v1/animations/{aid}{path}")
        assert r.status_code == 404, path
        assert r.headers["content-type"] == "application/problem+json"


@needs_codec
def test_concurrent_reads_during_delete(srv: Server, client: httpx.Client) -> None:
    """Readers hammering an animation while it is deleted: each answer is 200 or 404 (never
    500), and afterwards only 404 (nothing deleted comes back from the cache)."""
    aid = upload(client, obj_frames(grid_animation(nx=5, ny=5, frames=6)), levels=1).json()["id"]
    assert wait_job(client, aid)["status"] == "done"
    urls = [f"/v1/animations/{aid}{p}" for p in ("", "/manifest", "/levels/0", "/levels/1")]
    stop = threading.Event()
    codes: list[int] = []

    def reader() -> None:
        with srv.client(key="cache-test-key-1") as c:
            while not stop.is_set():
                for url in urls:
                    codes.append(c.get(url).status_code)

    threads = [threading.Thread(target=reader) for _ in range(3)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    assert client.delete(f"/v1/animations/{aid}").status_code == 204
    time.sleep(0.3)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert set(codes) <= {200, 404} and 404 in codes, sorted(set(codes))
    after: list[Any] = [client.get(url).status_code for url in urls]
    assert after == [404] * len(urls)
