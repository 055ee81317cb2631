"""The job queue: how encoding jobs reach workers, apart from the metadata store.

A job message names an animation (`enqueue(job_id)`); a worker `claim`s one with a lease,
keeps it alive with `heartbeat` while it works, and `complete`s it once the outcome (the
stored stream, or the failure and its reason) is in the metadata store; `release` gives it
back unfinished (a graceful stop). A claim whose worker dies or stalls is delivered again
when its lease lapses: delivery is at least once, and the metadata store's job lease
(`MetadataStore.start`/`renew`, keyed by the claim's `token`) makes the encode happen once.

Two implementations:

* `SQLiteQueue` (the embedded default, `meshwave serve` with no `MESHWAVE_QUEUE_URL`): a
  `job_queue` table in the data directory's SQLite file. A lease lapses when its time has
  passed, or at once when its holder is a process of this machine that has ended (a server
  killed and started again runs the interrupted job without waiting).
* `DramatiqQueue` (`MESHWAVE_QUEUE_URL=redis://...` or `amqp://...`): Dramatiq's Redis or
  RabbitMQ broker, consumed with acknowledgement after processing. Redis: a worker's
  unacknowledged messages go back to the queue once its broker heartbeat is older than the
  lease (Dramatiq's maintenance step); RabbitMQ: when the worker's connection closes or its
  AMQP heartbeats stop.
"""

from __future__ import annotations

import logging
import os
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlsplit

log = logging.getLogger("meshwave.jobs")

ACTOR = "meshwave_encode"
"""Dramatiq actor name of an encoding job message (args: the job id)."""


@dataclass
class Claim:
    """One delivery of a job message to a worker."""

    job_id: str
    token: str
    """The message's identity: the same for every redelivery of one message, different for
    another message of the same job (a duplicate)."""
    redelivered: bool = False
    """Delivered before to a worker that did not complete it (as far as the queue knows)."""
    handle: Any = field(default=None, repr=False)
    """The queue's own message object."""


class JobQueue(Protocol):
    """Delivery of job messages (at least once) to workers."""

    def enqueue(self, job_id: str) -> None:
        """Queue a message for job `job_id`."""
        ...

    def claim(self, worker_id: str, lease_s: float) -> Claim | None:
        """The next job message, leased to `worker_id` for `lease_s` seconds (None: none now;
        may wait briefly)."""
        ...

    def heartbeat(self, claim: Claim, lease_s: float) -> None:
        """Extend the lease of `claim` (call well within `lease_s`)."""
        ...

    def complete(self, claim: Claim) -> None:
        """Done with `claim` (its outcome is stored): it is never delivered again."""
        ...

    def release(self, claim: Claim) -> None:
        """Give `claim` back unfinished: delivered again at once."""
        ...

    def pump(self) -> None:
        """Let the connection do its I/O (heartbeats, acknowledgements); called often."""
        ...

    def usable(self) -> bool: ...

    def close(self) -> None: ...


# -- process identity (which worker holds a lease) ---------------------------------------------


def _start_ticks(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def worker_identity() -> str:
    """`host:pid:start` of this process (start: its start time in clock ticks, so that a
    later process with the same pid is not taken for it)."""
    pid = os.getpid()
    return f"{socket.gethostname()}:{pid}:{_start_ticks(pid) or uuid.uuid4().hex[:8]}"


def holder_gone(holder: str) -> bool:
    """True when `holder` (a `worker_identity`) is a process of this machine that has ended;
    False when it runs, or runs elsewhere (then only its lease tells)."""
    try:
        host, pid, start = holder.rsplit(":", 2)
        if host != socket.gethostname():
            return False
        ticks = _start_ticks(int(pid))
    except ValueError:
        return False
    if ticks is None:
        return True
    if not start.isdigit():
        return False
    return ticks != start


# -- the embedded default -----------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS job_queue (
    job_id TEXT PRIMARY KEY,
    token TEXT NOT NULL,
    enqueued_at REAL NOT NULL,
    holder TEXT,
    lease_until REAL,
    deliveries INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS job_queue_order ON job_queue (enqueued_at, job_id);
"""


class SQLiteQueue:
    """Job messages in a table of a SQLite file (one message per job: enqueueing a job twice
    queues it once). Safe to share between threads and between processes of one machine."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None

    def init(self) -> None:
        """Create the table; a data directory from before the queue gets a message for each
        job its metadata has queued or running."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        with conn:
            fresh = not conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'job_queue'"
            ).fetchall()
            conn.executescript(_SCHEMA)
            has_meta = conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'animations'"
            ).fetchall()
            if fresh and has_meta:
                rows = conn.execute(
                    "SELECT id, created_at FROM animations WHERE status IN ('queued', 'running')"
                ).fetchall()
                conn.executemany(
                    "INSERT OR IGNORE INTO job_queue (job_id, token, enqueued_at) VALUES (?, ?, ?)",
                    [(r[0], uuid.uuid4().hex, r[1]) for r in rows],
                )
        self._conn = conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._conn is None:
                raise RuntimeError("job queue is not initialised")
            conn = self._conn
            try:
                conn.execute("BEGIN IMMEDIATE")
                yield conn
                conn.commit()
            except BaseException:
                conn.rollback()
                raise

    def enqueue(self, job_id: str) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR IGNORE INTO job_queue (job_id, token, enqueued_at) VALUES (?, ?, ?)",
                (job_id, uuid.uuid4().hex, time.time()),
            )

    def claim(self, worker_id: str, lease_s: float) -> Claim | None:
        now = time.time()
        with self._tx() as c:
            rows = c.execute(
                "SELECT job_id, token, holder, lease_until, deliveries FROM job_queue "
                "ORDER BY enqueued_at, job_id"
            ).fetchall()
            for job_id, token, holder, until, deliveries in rows:
                if holder is not None and until is not None and until >= now:
                    if holder == worker_id or not holder_gone(holder):
                        continue
                c.execute(
                    "UPDATE job_queue SET holder = ?, lease_until = ?, deliveries = ? "
                    "WHERE job_id = ?",
                    (worker_id, now + lease_s, deliveries + 1, job_id),
                )
                if holder is not None:
                    log.warning(
                        "job %s re-queued: its worker %s stopped (lease %s)", job_id, holder,
                        "expired" if until is None or until < now else "of an ended process",
                    )  # fmt: skip
                return Claim(job_id, token, redelivered=deliveries > 0, handle=worker_id)
        return None

    def heartbeat(self, claim: Claim, lease_s: float) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE job_queue SET lease_until = ? WHERE job_id = ? AND holder = ?",
                (time.time() + lease_s, claim.job_id, claim.handle),
            )

    def complete(self, claim: Claim) -> None:
        with self._tx() as c:
            c.execute(
                "DELETE FROM job_queue WHERE job_id = ? AND holder = ?",
                (claim.job_id, claim.handle),
            )

    def release(self, claim: Claim) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE job_queue SET holder = NULL, lease_until = NULL "
                "WHERE job_id = ? AND holder = ?",
                (claim.job_id, claim.handle),
            )

    def pump(self) -> None:
        pass

    def waiting(self) -> int:
        """Messages not leased to anyone."""
        with self._lock:
            if self._conn is None:
                return 0
            return int(
                self._conn.execute(
                    "SELECT COUNT(*) FROM job_queue WHERE holder IS NULL"
                ).fetchone()[0]
            )

    def usable(self) -> bool:
        try:
            with self._tx() as c:
                c.execute("SELECT 1").fetchone()
            return True
        except (sqlite3.Error, RuntimeError):
            return False

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None


# -- an existing task queue over Redis or RabbitMQ ----------------------------------------------

REDIS_MAINTENANCE_CHANCE = 100_000
"""Of a million Redis commands, how many also run Dramatiq's maintenance step (which puts
the messages of workers silent for longer than the lease back on the queue): a worker
polls a few times a second, so a dead worker's job is redelivered within seconds of its
lease lapsing (Dramatiq's default, 1000, took minutes)."""
POLL_MS = 200
"""Longest wait of one `claim` for a message, ms."""


class DramatiqQueue:
    """Job messages through a Dramatiq broker (Redis or RabbitMQ), acknowledged only once
    the job's outcome is stored.

    One consumer, used from one thread (the worker's supervisor loop). Messages are
    Dramatiq's (actor `meshwave_encode`, args `[job_id]`); a queue name of its own keeps
    deployments (and tests) apart: the queue's name on RabbitMQ, the key prefix on Redis.
    """

    def __init__(self, url: str, queue_name: str, lease_s: float, prefetch: int = 1) -> None:
        scheme = urlsplit(url).scheme
        self.url, self.queue_name, self.lease_s = url, queue_name, lease_s
        self.prefetch = max(1, prefetch)
        self.kind = "redis" if scheme in ("redis", "rediss", "unix") else "rabbitmq"
        self.broker = make_broker(url, queue_name, lease_s)
        self.broker.declare_queue(queue_name)
        self._consumer: Any = None
        self._beat_due = 0.0
        self._down = False
        """The broker connection failed and has not worked since."""

    def _consume(self) -> Any:
        if self._consumer is None:
            self._consumer = self.broker.consume(
                self.queue_name, prefetch=self.prefetch, timeout=POLL_MS
            )
        return self._consumer

    def enqueue(self, job_id: str) -> None:
        from dramatiq import Message

        self.broker.enqueue(
            Message(
                queue_name=self.queue_name, actor_name=ACTOR, args=(job_id,), kwargs={}, options={}
            )  # fmt: skip
        )

    def _lost(self, what: str, exc: BaseException) -> None:
        """The broker connection failed: drop the consumer (a new one connects at the next
        claim). The messages it held are the broker's again: it delivers them anew."""
        if not self._down:  # once per outage
            log.warning(
                "job queue: %s failed (%s: %s); reconnecting", what, type(exc).__name__, exc
            )
        self._down = True
        consumer, self._consumer = self._consumer, None
        if consumer is not None:
            try:
                consumer.close()
            except Exception:
                pass

    def claim(self, worker_id: str, lease_s: float) -> Claim | None:
        try:
            msg = next(self._consume())
        except Exception as exc:  # the broker is unreachable: try again later
            self._lost("receiving", exc)
            time.sleep(POLL_MS / 1000)
            return None
        if self._down:
            log.warning("job queue: connected again")
            self._down = False
        if msg is None:
            return None
        args = list(msg.args)
        if msg.actor_name != ACTOR or len(args) != 1 or not isinstance(args[0], str):
            log.error("dropping a message that is not a meshwave job: %r", msg)
            self._consumer.ack(msg)
            return None
        return Claim(args[0], msg.message_id, bool(getattr(msg, "redelivered", False)), msg)

    def heartbeat(self, claim: Claim, lease_s: float) -> None:
        self.pump()

    def complete(self, claim: Claim) -> None:
        try:
            self._consume().ack(claim.handle)
        except Exception as exc:  # delivered again, and then found finished
            self._lost("acknowledging", exc)
            return
        self.pump()

    def release(self, claim: Claim) -> None:
        if self.kind == "redis" and self._consumer is not None:
            try:
                self._consumer.requeue([claim.handle])
            except Exception as exc:  # its lease lapses instead
                self._lost("giving back a message", exc)
        # RabbitMQ: the message goes back when the connection closes (`close`)

    def pump(self) -> None:
        """Redis: the broker heartbeat (any command of Dramatiq's dispatch script records it;
        its consumer only sends one when it fetches, which it stops doing while it holds as
        many messages as it may prefetch). RabbitMQ: the connection's I/O (AMQP heartbeats,
        acknowledgements queued by `ack`)."""
        if self._consumer is None:
            return
        now = time.monotonic()
        try:
            if self.kind == "redis":
                if now >= self._beat_due:
                    self._beat_due = now + min(self.lease_s / 4, 5.0)
                    self.broker.do_qsize(self.queue_name)
            else:
                self._consumer.connection.process_data_events(time_limit=0)
        except Exception as exc:
            self._lost("the connection's heartbeat", exc)

    def usable(self) -> bool:
        try:
            if self.kind == "redis":
                return bool(self.broker.client.ping())
            self.broker.channel  # noqa: B018 - opens (or reuses) this thread's channel
            return True
        except Exception:
            return False

    def close(self) -> None:
        consumer, self._consumer = self._consumer, None
        try:
            if consumer is not None:
                consumer.close()
        except Exception:  # a broker that went away: nothing left to close
            log.debug("closing the queue consumer failed", exc_info=True)
        try:
            self.broker.close()
        except Exception:
            log.debug("closing the broker failed", exc_info=True)


def make_broker(url: str, queue_name: str, lease_s: float) -> Any:
    """A Dramatiq broker for `url` (no middleware: attempts, time limits and progress are the
    worker's own, kept in the metadata store)."""
    scheme = urlsplit(url).scheme
    if scheme in ("redis", "rediss", "unix"):
        from dramatiq.brokers.redis import RedisBroker

        return RedisBroker(
            url=url,
            namespace=queue_name,
            middleware=[],
            heartbeat_timeout=int(lease_s * 1000),
            maintenance_chance=REDIS_MAINTENANCE_CHANCE,
        )
    if scheme in ("amqp", "amqps"):
        from dramatiq.brokers.rabbitmq import RabbitmqBroker

        if "heartbeat=" not in url:  # AMQP heartbeats: a stalled worker's connection is closed
            url += ("&" if "?" in url else "?") + f"heartbeat={max(2, int(lease_s / 2))}"
        return RabbitmqBroker(url=url, middleware=[])
    raise ValueError(f"unsupported queue URL scheme {scheme!r} (expected redis:// or amqp://)")


def open_queue(url: str | None, sqlite_path: Path, queue_name: str, lease_s: float,
               prefetch: int = 1) -> JobQueue:  # fmt: skip
    """The queue the settings name: Dramatiq over `url`, else the SQLite file's table."""
    if url:
        return DramatiqQueue(url, queue_name, lease_s, prefetch)
    q = SQLiteQueue(sqlite_path)
    q.init()
    return q
