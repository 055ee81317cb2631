"""The job queue (service/jobs/queue.py) and the job lease in the metadata store: the SQLite
queue of the embedded default, and Dramatiq over the real Redis and RabbitMQ servers (each
test its own queue name, removed after; skipped without a server, failing when CI=true)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.jobs.queue import (
    DramatiqQueue,
    SQLiteQueue,
    holder_gone,
    worker_identity,
)
from service.jobs.spec import EncodeParams, JobResult
from service.storage.meta import AnimationRecord
from service.storage.sql import SQLiteMetadataStore
from tests.test_queue_workers import broker_url, drop_queue, ready_messages

pytestmark = pytest.mark.filterwarnings(
    "ignore:BlockingConnection is deprecated:DeprecationWarning"
)


def _dead_identity() -> str:
    """The identity of a process of this machine that has ended."""
    out = subprocess.run(
        [sys.executable, "-c", "from service.jobs.queue import worker_identity as w; print(w())"],
        capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": os.getcwd()},
    )  # fmt: skip
    return out.stdout.strip()


def test_sqlite_queue_order_leases_and_dead_holders(tmp_path: Path) -> None:
    q = SQLiteQueue(tmp_path / "q.sqlite3")
    q.init()
    for job in ("a", "b", "c"):
        q.enqueue(job)
    q.enqueue("a")  # one message per job
    me = worker_identity()
    first = q.claim(me, lease_s=30)
    assert first is not None and first.job_id == "a" and not first.redelivered
    second = q.claim(me, lease_s=30)
    assert second is not None and second.job_id == "b"
    # another live worker does not get leased messages
    assert [q.claim("elsewhere:1:1", 30), q.claim("elsewhere:1:1", 30)][1] is None
    q.complete(first)
    q.release(second)  # given back: delivered again at once, same token
    again = q.claim("other-host:7:7", lease_s=30)
    assert again is not None and again.job_id == "b" and again.token == second.token
    assert again.redelivered
    # a lease whose time has passed lapses
    q2 = SQLiteQueue(tmp_path / "q2.sqlite3")
    q2.init()
    q2.enqueue("x")
    c = q2.claim("other-host:9:9", lease_s=0.2)
    assert c is not None and q2.claim(me, 30) is None
    time.sleep(0.3)
    late = q2.claim(me, 30)
    assert late is not None and late.job_id == "x" and late.token == c.token
    q2.complete(c)  # the old holder's completion does not drop the new holder's message
    q2.heartbeat(c, 3600)  # nor does its heartbeat extend the new holder's lease
    q2.release(late)
    assert q2.claim("third:1:1", 30) is not None
    # a lease held by an ended process of this machine lapses at once
    q3 = SQLiteQueue(tmp_path / "q3.sqlite3")
    q3.init()
    q3.enqueue("y")
    dead = _dead_identity()
    assert holder_gone(dead) and not holder_gone(me) and not holder_gone("other-host:1:1")
    assert q3.claim(dead, lease_s=3600) is not None
    taken = q3.claim(me, lease_s=30)
    assert taken is not None and taken.job_id == "y"


def test_sqlite_queue_takes_over_jobs_of_a_data_dir_from_before(tmp_path: Path) -> None:
    """A data directory made before the queue existed: its queued and running jobs get a
    message each when the queue table is created."""
    store = SQLiteMetadataStore(tmp_path / "m.sqlite3")
    store.init()
    for i, status in enumerate(("queued", "running", "done", "failed")):
        store.create(AnimationRecord(id=f"r{i}", owner="o", public=False, params={},
                                     inputs=[], status=status, created_at=100.0 + i))  # fmt: skip
    store.close()
    q = SQLiteQueue(tmp_path / "m.sqlite3")
    q.init()
    got = [c.job_id for c in iter(lambda: q.claim("w:1:1", 30), None)]
    assert got == ["r0", "r1"]


def test_store_lease_redelivery_duplicate_and_renew(tmp_path: Path) -> None:
    store = SQLiteMetadataStore(tmp_path / "m.sqlite3")
    store.init()
    store.create(AnimationRecord(id="j", owner="o", public=False, params={}, inputs=[]))
    rec = store.start("j", "w1", "msg-1", lease_s=30)
    assert rec is not None and rec.attempts == 1 and rec.status == "running"
    assert store.start("j", "w2", "msg-2", 30) is None  # a duplicate message: no-op
    assert store.renew("j", "w1", "msg-1", 30)
    again = store.start("j", "w2", "msg-1", 30)  # the same message redelivered: taken over
    assert again is not None and again.attempts == 2 and again.lease_holder == "w2"
    assert not store.renew("j", "w1", "msg-1", 30)  # the first holder must stop
    assert store.start("j", "w3", "msg-3", lease_s=30) is None
    rec3 = store.get("j")
    assert rec3 is not None and rec3.lease_holder == "w2"
    # a lapsed lease is taken over by any message
    assert store.renew("j", "w2", "msg-1", -1)
    late = store.start("j", "w3", "msg-3", 30)
    assert late is not None and late.attempts == 3
    assert store.finish("j", {"ok": 1})
    assert store.start("j", "w4", "msg-3", 30) is None  # done: nothing to do
    store.delete("j")
    assert store.start("j", "w4", "msg-4", 30) is None and not store.renew("j", "w3", "msg-3", 30)


def test_typed_params_and_results() -> None:
    p = EncodeParams.from_dict({"kg": 0.5, "levels": 3})
    assert p.kg == 0.5 and p.levels == 3 and p.scheme == "4,2" and p.bpvf is None
    assert p.to_dict() == {"kg": 0.5, "scheme": "4,2", "levels": 3}
    with pytest.raises(ValueError, match="unknown encoder parameter"):
        EncodeParams.from_dict({"kgg": 1})
    d = {
        "vertices": 3, "faces": 1, "frames": 2, "fps": 30.0, "bytes": 99, "bpvf": 1.5,
        "kg": None, "sha256": "ab", "scheme": "4,2", "levels": 1,
        "level_info": [{"index": 0, "offset": 0, "length": 9, "frames": 1, "sha256": "cd"}],
        "head": {"offset": 0, "length": 5, "sha256": "ef"},
        "segments": [{"index": 0, "first": 0, "frames": 2, "basis": True,
                      "units": [{"level": 0, "offset": 5, "length": 4, "frames": 1,
                                 "sha256": "01"}]}],
        "segment_frames": None,
    }  # fmt: skip
    r = JobResult.from_dict(d)
    assert r.segments[0].units[0].length == 4 and r.head.length == 5
    assert JobResult.from_dict(r.to_dict()) == r  # what the record stores reads back
    assert {k: v for k, v in r.to_dict().items() if k != "segments"} == {
        k: v for k, v in d.items() if k != "segments"
    }


@pytest.fixture(params=["redis", "amqp"])
def broker(request: pytest.FixtureRequest) -> Iterator[tuple[str, str]]:
    url = broker_url(request.param)
    name = f"mw-test-{uuid.uuid4().hex[:10]}"
    try:
        yield url, name
    finally:
        drop_queue(url, name)


def _claim(q: DramatiqQueue, timeout: float = 10.0) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = q.claim("w", 30)
        if c is not None:
            return c
    raise TimeoutError("no message")


def test_dramatiq_queue_ack_after_processing_and_redelivery(broker: tuple[str, str]) -> None:
    """A message is delivered to one consumer; not acknowledged, it comes back when that
    consumer's connection is gone (RabbitMQ at once; Redis once its heartbeat is older than
    the lease); acknowledged, it is gone for good."""
    url, name = broker
    lease = 2.0
    producer = DramatiqQueue(url, name, lease)
    a = DramatiqQueue(url, name, lease)
    b = DramatiqQueue(url, name, lease)
    try:
        producer.enqueue("job-1")
        got = _claim(a)
        assert got.job_id == "job-1"  # type: ignore[attr-defined]
        assert b.claim("w", 30) is None  # delivered once
        a_token = got.token  # type: ignore[attr-defined]
        a.close()  # the consumer dies without acknowledging
        again = _claim(b, timeout=30)
        assert again.job_id == "job-1" and again.token == a_token  # type: ignore[attr-defined]
        b.complete(again)  # type: ignore[arg-type]
        time.sleep(lease + 1)
        for _ in range(20):
            assert b.claim("w", 30) is None
        assert ready_messages(url, name) == 0
        # two messages of one job are two tokens (a duplicate, not a redelivery)
        producer.enqueue("job-2")
        producer.enqueue("job-2")
        m1 = _claim(b)
        b.complete(m1)  # type: ignore[arg-type]
        m2 = _claim(b)  # (prefetch 1: the next one once the first is acknowledged)
        assert m1.job_id == m2.job_id == "job-2"  # type: ignore[attr-defined]
        assert m1.token != m2.token  # type: ignore[attr-defined]
        b.complete(m2)  # type: ignore[arg-type]
        assert producer.usable()
    finally:
        for q in (producer, a, b):
            q.close()
