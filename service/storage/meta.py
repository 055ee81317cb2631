"""Job and animation metadata: one record per animation, its job state included."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

ACTIVE = ("queued", "running")


@dataclass
class AnimationRecord:
    """One uploaded animation and the state of its encoding job."""

    id: str
    owner: str
    public: bool
    params: dict[str, Any]
    """Encoder parameters (bpvf, kg, scheme, levels, fps)."""
    inputs: list[dict[str, str]]
    """Uploaded files: `{"role": "frame" | "mesh", "key": blob key, "filename": original}`."""
    status: str = "queued"
    progress: float = 0.0
    error: str | None = None
    attempts: int = 0
    worker_pid: int | None = None
    result: dict[str, Any] | None = None
    """When done: vertices, faces, frames, fps, scheme, bytes, bpvf, kg_error, levels, etag."""
    created_at: float = field(default_factory=time.time)
    updated_at: float = field(default_factory=time.time)
    started_at: float | None = None
    finished_at: float | None = None
    segments_done: int | None = None
    """Segments of the stream encoded so far (None before the job knows its segments)."""
    segments_total: int | None = None
    """Segments of the stream (format v1.1, docs/format.md 10.3)."""


class MetadataStore(Protocol):
    """What the service and the job runner need from a metadata store."""

    def init(self) -> None: ...

    def create(self, rec: AnimationRecord) -> None: ...

    def get(self, anim_id: str) -> AnimationRecord | None: ...

    def page(
        self, offset: int, limit: int, owner: str | None = None
    ) -> tuple[list[AnimationRecord], int]:
        """A page in creation order (newest first), and the total count; only `owner`'s
        records when given."""
        ...

    def delete(self, anim_id: str) -> bool: ...

    def count_active(self, owner: str) -> int:
        """Queued + running jobs of `owner`."""
        ...

    def count_queued(self) -> int:
        """Jobs waiting for a worker (every tenant's)."""
        ...

    def claim_next(self) -> AnimationRecord | None:
        """Atomically move the oldest queued job to running (attempts + 1) and return it."""
        ...

    def set_worker(self, anim_id: str, pid: int | None) -> None: ...

    def set_progress(self, anim_id: str, progress: float) -> None: ...

    def set_segments(self, anim_id: str, done: int, total: int) -> None:
        """Segments encoded so far out of `total` (a running job's)."""
        ...

    def finish(self, anim_id: str, result: dict[str, Any]) -> bool:
        """Running -> done with `result`; False if the job was no longer running."""
        ...

    def fail(self, anim_id: str, error: str) -> bool:
        """Queued/running -> failed with `error`; False if it was not active."""
        ...

    def recover(self, max_attempts: int) -> tuple[list[str], list[str]]:
        """After a restart: re-queue running jobs with attempts left, fail the rest.

        Returns (re-queued ids, failed ids).
        """
        ...

    def usable(self) -> bool: ...


_SCHEMA = """
CREATE TABLE IF NOT EXISTS animations (
    id TEXT PRIMARY KEY,
    owner TEXT NOT NULL,
    public INTEGER NOT NULL,
    params TEXT NOT NULL,
    inputs TEXT NOT NULL,
    status TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    worker_pid INTEGER,
    result TEXT,
    created_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL
);
CREATE INDEX IF NOT EXISTS animations_status ON animations (status, created_at);
CREATE INDEX IF NOT EXISTS animations_created ON animations (created_at);
CREATE INDEX IF NOT EXISTS animations_owner ON animations (owner, created_at);
"""

_COLUMNS = (
    "id, owner, public, params, inputs, status, progress, error, attempts, worker_pid, result, "
    "created_at, updated_at, started_at, finished_at, segments_done, segments_total"
)
_ADDED_COLUMNS = (("segments_done", "INTEGER"), ("segments_total", "INTEGER"))
"""Columns added after the first release: a data directory made before gets them at start."""


def _row(row: sqlite3.Row) -> AnimationRecord:
    return AnimationRecord(
        id=row["id"],
        owner=row["owner"],
        public=bool(row["public"]),
        params=json.loads(row["params"]),
        inputs=json.loads(row["inputs"]),
        status=row["status"],
        progress=row["progress"],
        error=row["error"],
        attempts=row["attempts"],
        worker_pid=row["worker_pid"],
        result=json.loads(row["result"]) if row["result"] else None,
        created_at=row["created_at"],
        updated_at=row["updated_at"],
        started_at=row["started_at"],
        finished_at=row["finished_at"],
        segments_done=row["segments_done"],
        segments_total=row["segments_total"],
    )


class SQLiteMetadataStore:
    """Metadata in one SQLite file (WAL mode); safe to share between threads.

    Two connections: writes take the write lock up front (`BEGIN IMMEDIATE`) on one; reads
    run on the other without any write lock, so that a read never waits for a writer (WAL
    readers see the last committed state) and never blocks one.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._rlock = threading.Lock()
        self._rconn: sqlite3.Connection | None = None

    def init(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.executescript(_SCHEMA)
        have = {r["name"] for r in conn.execute("PRAGMA table_info(animations)")}
        for name, kind in _ADDED_COLUMNS:
            if name not in have:
                conn.execute(f"ALTER TABLE animations ADD COLUMN {name} {kind}")
        conn.commit()
        # Autocommit (isolation_level=None): a SELECT is its own short read transaction, and
        # nothing ever opens a write transaction on this connection.
        rconn = sqlite3.connect(
            self.path, check_same_thread=False, timeout=30.0, isolation_level=None
        )
        rconn.row_factory = sqlite3.Row
        rconn.execute("PRAGMA query_only=ON")
        self._conn, self._rconn = conn, rconn

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
        with self._rlock:
            if self._rconn is not None:
                self._rconn.close()
                self._rconn = None

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """The read connection; statements in the block share one snapshot."""
        with self._rlock:
            if self._rconn is None:
                raise RuntimeError("metadata store is not initialised")
            conn = self._rconn
            conn.execute("BEGIN")  # deferred: a read transaction, no write lock
            try:
                yield conn
            finally:
                conn.execute("COMMIT")

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._conn is None:
                raise RuntimeError("metadata store is not initialised")
            conn = self._conn
            try:
                conn.execute("BEGIN IMMEDIATE")
                yield conn
                conn.commit()
            except BaseException:
                conn.rollback()
                raise

    def create(self, rec: AnimationRecord) -> None:
        with self._tx() as c:
            c.execute(
                f"INSERT INTO animations ({_COLUMNS}) VALUES "
                "(?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    rec.id, rec.owner, int(rec.public), json.dumps(rec.params),
                    json.dumps(rec.inputs), rec.status, rec.progress, rec.error, rec.attempts,
                    rec.worker_pid, json.dumps(rec.result) if rec.result is not None else None,
                    rec.created_at, rec.updated_at, rec.started_at, rec.finished_at,
                    rec.segments_done, rec.segments_total,
                ),
            )  # fmt: skip

    def get(self, anim_id: str) -> AnimationRecord | None:
        with self._rlock:
            if self._rconn is None:
                raise RuntimeError("metadata store is not initialised")
            rows = self._rconn.execute(
                f"SELECT {_COLUMNS} FROM animations WHERE id = ?", (anim_id,)
            ).fetchall()  # fetchall: the statement is finished, no read snapshot stays open
        return _row(rows[0]) if rows else None

    def page(
        self, offset: int, limit: int, owner: str | None = None
    ) -> tuple[list[AnimationRecord], int]:
        where, args = ("WHERE owner = ?", (owner,)) if owner is not None else ("", ())
        with self._read() as c:
            total = c.execute(f"SELECT COUNT(*) FROM animations {where}", args).fetchone()[0]
            rows = c.execute(
                f"SELECT {_COLUMNS} FROM animations {where} "
                "ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                (*args, limit, offset),
            ).fetchall()
        return [_row(r) for r in rows], int(total)

    def delete(self, anim_id: str) -> bool:
        with self._tx() as c:
            return c.execute("DELETE FROM animations WHERE id = ?", (anim_id,)).rowcount > 0

    def count_active(self, owner: str) -> int:
        with self._read() as c:
            row = c.execute(
                "SELECT COUNT(*) FROM animations WHERE owner = ? AND status IN (?, ?)",
                (owner, *ACTIVE),
            ).fetchone()
        return int(row[0])

    def count_queued(self) -> int:
        with self._rlock:
            if self._rconn is None:
                raise RuntimeError("metadata store is not initialised")
            row = self._rconn.execute(
                "SELECT COUNT(*) FROM animations WHERE status = 'queued'"
            ).fetchall()
        return int(row[0][0])

    def claim_next(self) -> AnimationRecord | None:
        now = time.time()
        with self._tx() as c:
            row = c.execute(
                f"SELECT {_COLUMNS} FROM animations WHERE status = 'queued' "
                "ORDER BY created_at, id LIMIT 1"
            ).fetchone()
            if row is None:
                return None
            c.execute(
                "UPDATE animations SET status = 'running', attempts = attempts + 1, "
                "progress = 0, segments_done = NULL, segments_total = NULL, started_at = ?, "
                "updated_at = ? WHERE id = ?",
                (now, now, row["id"]),
            )
        rec = _row(row)
        rec.segments_done = rec.segments_total = None
        rec.status, rec.attempts, rec.started_at, rec.updated_at = (
            "running",
            rec.attempts + 1,
            now,
            now,
        )
        return rec

    def set_worker(self, anim_id: str, pid: int | None) -> None:
        with self._tx() as c:
            c.execute("UPDATE animations SET worker_pid = ? WHERE id = ?", (pid, anim_id))

    def set_progress(self, anim_id: str, progress: float) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE animations SET progress = ?, updated_at = ? "
                "WHERE id = ? AND status = 'running'",
                (min(max(progress, 0.0), 1.0), time.time(), anim_id),
            )

    def set_segments(self, anim_id: str, done: int, total: int) -> None:
        with self._tx() as c:
            c.execute(
                "UPDATE animations SET segments_done = ?, segments_total = ?, updated_at = ? "
                "WHERE id = ? AND status = 'running'",
                (int(done), int(total), time.time(), anim_id),
            )

    def finish(self, anim_id: str, result: dict[str, Any]) -> bool:
        now = time.time()
        with self._tx() as c:
            return (
                c.execute(
                    "UPDATE animations SET status = 'done', progress = 1, result = ?, "
                    "error = NULL, worker_pid = NULL, finished_at = ?, updated_at = ? "
                    "WHERE id = ? AND status = 'running'",
                    (json.dumps(result), now, now, anim_id),
                ).rowcount
                > 0
            )

    def fail(self, anim_id: str, error: str) -> bool:
        now = time.time()
        with self._tx() as c:
            return (
                c.execute(
                    "UPDATE animations SET status = 'failed', error = ?, worker_pid = NULL, "
                    "finished_at = ?, updated_at = ? WHERE id = ? AND status IN (?, ?)",
                    (error, now, now, anim_id, *ACTIVE),
                ).rowcount
                > 0
            )

    def recover(self, max_attempts: int) -> tuple[list[str], list[str]]:
        now = time.time()
        with self._tx() as c:
            rows = c.execute(
                "SELECT id, attempts FROM animations WHERE status = 'running'"
            ).fetchall()
            requeued = [r["id"] for r in rows if r["attempts"] < max_attempts]
            failed = [r["id"] for r in rows if r["attempts"] >= max_attempts]
            for anim_id in requeued:
                c.execute(
                    "UPDATE animations SET status = 'queued', progress = 0, worker_pid = NULL, "
                    "updated_at = ? WHERE id = ?",
                    (now, anim_id),
                )
            for anim_id in failed:
                c.execute(
                    "UPDATE animations SET status = 'failed', worker_pid = NULL, error = ?, "
                    "finished_at = ?, updated_at = ? WHERE id = ?",
                    (
                        f"the server stopped while this job was running, {max_attempts} "
                        "time(s); not retried again",
                        now, now, anim_id,
                    ),
                )  # fmt: skip
        return requeued, failed

    def usable(self) -> bool:
        try:
            with self._tx() as c:
                c.execute("SELECT 1").fetchone()
            return True
        except (sqlite3.Error, RuntimeError):
            return False
