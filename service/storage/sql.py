"""The metadata store on SQL: SQLite (the embedded default) or PostgreSQL
(`MESHWAVE_DATABASE_URL=postgresql://...`), one code path for both.

The statements are written once (`?` placeholders, rewritten to `%s` for psycopg); what
differs is a `_Backend`: how connections are held and transactions begun, the row lock of a
job start (PostgreSQL `SELECT ... FOR UPDATE`; SQLite's write lock is the whole file), the
column types of the schema and how a migration finds existing columns. The schema is
versioned (`meshwave_schema`): `_MIGRATIONS` run in order, once, under a lock (PostgreSQL
advisory lock, SQLite's write lock), so that replicas starting together migrate once.

A database that cannot be reached raises `MetadataUnavailable` (the API answers 503); the
PostgreSQL pool checks a connection before handing it out and reconnects by itself, so the
service recovers without a restart once the database is back.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

from service.storage.meta import ACTIVE, ASSEMBLE, AnimationRecord, SegmentPlanRow, TaskRow


class MetadataUnavailable(RuntimeError):
    """The metadata database cannot be reached right now (a retry may succeed)."""


_COLUMNS = (
    "id, owner, public, params, inputs, status, progress, error, attempts, worker_pid, result, "
    "created_at, updated_at, started_at, finished_at, segments_done, segments_total, "
    "lease_holder, lease_token, lease_until"
)
_PLACEHOLDERS = ", ".join("?" for _ in _COLUMNS.split(","))


def _row(row: Any) -> AnimationRecord:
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
        lease_holder=row["lease_holder"],
        lease_token=row["lease_token"],
        lease_until=row["lease_until"],
    )


SPLIT_PROGRESS = (0.05, 0.85)
"""A split job's progress: start + span * segments done / total (the assemble does the
rest)."""


def _task_row(t: Any) -> TaskRow:
    return TaskRow(
        idx=int(t["idx"]), status=t["status"], attempts=int(t["attempts"]), holder=t["holder"],
        token=t["token"], lease_until=t["lease_until"], bytes=t["bytes"], sha256=t["sha256"],
    )  # fmt: skip


class _Conn:
    """A DB-API connection with the statements' `?` placeholders in its own style."""

    def __init__(self, raw: Any, pyformat: bool) -> None:
        self.raw = raw
        self.pyformat = pyformat

    def execute(self, sql: str, args: tuple[Any, ...] = ()) -> Any:
        if self.pyformat:
            sql = sql.replace("?", "%s")
        return self.raw.execute(sql, args)


# -- schema migrations -------------------------------------------------------------------------


def _m1_create(c: _Conn, b: _Backend) -> None:
    real = b.real
    c.execute(
        "CREATE TABLE IF NOT EXISTS animations ("
        "id TEXT PRIMARY KEY, owner TEXT NOT NULL, public INTEGER NOT NULL, "
        "params TEXT NOT NULL, inputs TEXT NOT NULL, status TEXT NOT NULL, "
        f"progress {real} NOT NULL DEFAULT 0, error TEXT, attempts INTEGER NOT NULL DEFAULT 0, "
        f"worker_pid INTEGER, result TEXT, created_at {real} NOT NULL, "
        f"updated_at {real} NOT NULL, started_at {real}, finished_at {real})"
    )
    c.execute("CREATE INDEX IF NOT EXISTS animations_status ON animations (status, created_at)")
    c.execute("CREATE INDEX IF NOT EXISTS animations_created ON animations (created_at)")
    c.execute("CREATE INDEX IF NOT EXISTS animations_owner ON animations (owner, created_at)")


def _add_columns(c: _Conn, b: _Backend, columns: tuple[tuple[str, str], ...]) -> None:
    have = b.columns(c, "animations")
    for name, kind in columns:
        if name not in have:
            c.execute(f"ALTER TABLE animations ADD COLUMN {name} {kind}")


def _m2_segments(c: _Conn, b: _Backend) -> None:
    # (a SQLite file made before schema versions may have them already)
    _add_columns(c, b, (("segments_done", "INTEGER"), ("segments_total", "INTEGER")))


def _m3_leases(c: _Conn, b: _Backend) -> None:
    _add_columns(c, b, (("lease_holder", "TEXT"), ("lease_token", "TEXT"), ("lease_until", b.real)))


def _m4_segment_tasks(c: _Conn, b: _Backend) -> None:
    # a long job split into segment tasks (service/jobs/segtasks.py): its plan, and per
    # task (segment index, or ASSEMBLE) its state and lease
    c.execute(
        "CREATE TABLE IF NOT EXISTS segment_plans (anim_id TEXT PRIMARY KEY, "
        "total INTEGER NOT NULL, hint TEXT, enqueued INTEGER NOT NULL DEFAULT 0, "
        f"created_at {b.real} NOT NULL)"
    )
    c.execute(
        "CREATE TABLE IF NOT EXISTS segment_tasks (anim_id TEXT NOT NULL, idx INTEGER NOT NULL, "
        "status TEXT NOT NULL, attempts INTEGER NOT NULL DEFAULT 0, holder TEXT, token TEXT, "
        f"lease_until {b.real}, bytes INTEGER, sha256 TEXT, PRIMARY KEY (anim_id, idx))"
    )


_MIGRATIONS: tuple[Callable[[_Conn, _Backend], None], ...] = (
    _m1_create,
    _m2_segments,
    _m3_leases,
    _m4_segment_tasks,
)
"""Schema version i + 1 is made by `_MIGRATIONS[i]`; append, never change one that shipped."""
SCHEMA_VERSION = len(_MIGRATIONS)


# -- backends ----------------------------------------------------------------------------------


class _Backend:
    """How one database engine is reached."""

    name = ""
    real = "REAL"
    lock_row = ""
    """Suffix of a SELECT of the one row the transaction will update (waits for it)."""

    def open(self) -> None:
        """Connect (raises `MetadataUnavailable` when the database cannot be reached)."""
        raise NotImplementedError

    def write(self) -> AbstractContextManager[_Conn]:
        """A write transaction (committed when the block exits cleanly, else rolled back)."""
        raise NotImplementedError

    def read(self, snapshot: bool = False) -> AbstractContextManager[_Conn]:
        """A connection for reads (statements share one snapshot when `snapshot`)."""
        raise NotImplementedError

    def columns(self, c: _Conn, table: str) -> set[str]:
        raise NotImplementedError

    def migration_lock(self, c: _Conn) -> None:
        """Serialize migrations between processes (inside the write transaction)."""

    def close(self) -> None:
        raise NotImplementedError


class _SQLite(_Backend):
    """One SQLite file (WAL mode), safe to share between threads.

    Two connections: writes take the write lock up front (`BEGIN IMMEDIATE`) on one; reads
    run on the other without any write lock, so that a read never waits for a writer (WAL
    readers see the last committed state) and never blocks one.
    """

    name = "sqlite"

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._conn: sqlite3.Connection | None = None
        self._rlock = threading.Lock()
        self._rconn: sqlite3.Connection | None = None

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(self.path, check_same_thread=False, timeout=30.0)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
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
    def write(self) -> Iterator[_Conn]:
        with self._lock:
            if self._conn is None:
                raise RuntimeError("metadata store is not initialised")
            conn = self._conn
            try:
                conn.execute("BEGIN IMMEDIATE")
                yield _Conn(conn, False)
                conn.commit()
            except BaseException:
                conn.rollback()
                raise

    @contextmanager
    def read(self, snapshot: bool = False) -> Iterator[_Conn]:
        with self._rlock:
            if self._rconn is None:
                raise RuntimeError("metadata store is not initialised")
            conn = self._rconn
            if not snapshot:
                yield _Conn(conn, False)
                return
            conn.execute("BEGIN")  # deferred: a read transaction, no write lock
            try:
                yield _Conn(conn, False)
            finally:
                conn.execute("COMMIT")

    def columns(self, c: _Conn, table: str) -> set[str]:
        return {r["name"] for r in c.execute(f"PRAGMA table_info({table})").fetchall()}


class _Postgres(_Backend):
    """PostgreSQL through a psycopg 3 connection pool (connections checked when taken)."""

    name = "postgresql"
    real = "DOUBLE PRECISION"
    lock_row = " FOR UPDATE"

    def __init__(self, url: str, max_size: int = 16, timeout_s: float = 3.0) -> None:
        self.url = url
        self.max_size = max_size
        self.timeout_s = timeout_s
        self._pool: Any = None

    def open(self) -> None:
        import psycopg
        from psycopg.rows import dict_row
        from psycopg_pool import ConnectionPool

        self._errors: tuple[type[BaseException], ...] = (psycopg.OperationalError,)
        from psycopg_pool import PoolTimeout

        self._errors += (PoolTimeout,)
        self._pool = ConnectionPool(
            self.url,
            min_size=1,
            max_size=self.max_size,
            kwargs={"row_factory": dict_row, "connect_timeout": 3},
            check=ConnectionPool.check_connection,
            timeout=self.timeout_s,
            reconnect_timeout=0,  # keep trying to refill the pool, never give up
            open=False,
            name="meshwave-metadata",
        )
        try:
            self._pool.open(wait=True, timeout=10)
        except Exception as exc:
            self._pool.close()
            raise MetadataUnavailable(f"cannot reach PostgreSQL: {exc}") from exc

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    @contextmanager
    def _connection(self) -> Iterator[_Conn]:
        if self._pool is None:
            raise RuntimeError("metadata store is not initialised")
        try:
            with self._pool.connection() as conn:  # commits on a clean exit, else rolls back
                yield _Conn(conn, True)
        except self._errors as exc:
            raise MetadataUnavailable(f"PostgreSQL is unreachable: {exc}") from exc

    def write(self) -> AbstractContextManager[_Conn]:
        return self._connection()

    def read(self, snapshot: bool = False) -> AbstractContextManager[_Conn]:
        return self._connection()  # one transaction: one snapshot (repeatable within it)

    def columns(self, c: _Conn, table: str) -> set[str]:
        rows = c.execute(
            "SELECT column_name AS name FROM information_schema.columns "
            "WHERE table_schema = current_schema() AND table_name = ?",
            (table,),
        ).fetchall()
        return {r["name"] for r in rows}

    def migration_lock(self, c: _Conn) -> None:
        c.execute("SELECT pg_advisory_xact_lock(?)", (0x6D657368,))


# -- the store ---------------------------------------------------------------------------------


class SQLMetadataStore:
    """`MetadataStore` on SQLite or PostgreSQL (see the module's docstring)."""

    def __init__(self, backend: _Backend) -> None:
        self._b = backend

    @property
    def dialect(self) -> str:
        """ "sqlite" or "postgresql"."""
        return self._b.name

    def init(self) -> None:
        """Connect and bring the schema to `SCHEMA_VERSION`."""
        self._b.open()
        self.migrate()

    def migrate(self) -> int:
        """Run the migrations the database has not had; returns the version it had before."""
        with self._b.write() as c:
            self._b.migration_lock(c)
            c.execute("CREATE TABLE IF NOT EXISTS meshwave_schema (version INTEGER NOT NULL)")
            row = c.execute("SELECT MAX(version) AS v FROM meshwave_schema").fetchone()
            before = int(row["v"]) if row is not None and row["v"] is not None else 0
            if before > SCHEMA_VERSION:
                raise RuntimeError(
                    f"the metadata database has schema version {before}, newer than this "
                    f"meshwave's {SCHEMA_VERSION}: upgrade meshwave"
                )
            for version in range(before, SCHEMA_VERSION):
                _MIGRATIONS[version](c, self._b)
            if before < SCHEMA_VERSION:
                c.execute("DELETE FROM meshwave_schema")
                c.execute("INSERT INTO meshwave_schema (version) VALUES (?)", (SCHEMA_VERSION,))
        return before

    def close(self) -> None:
        self._b.close()

    def create(self, rec: AnimationRecord) -> None:
        with self._b.write() as c:
            c.execute(
                f"INSERT INTO animations ({_COLUMNS}) VALUES ({_PLACEHOLDERS})",
                (
                    rec.id, rec.owner, int(rec.public), json.dumps(rec.params),
                    json.dumps(rec.inputs), rec.status, rec.progress, rec.error, rec.attempts,
                    rec.worker_pid, json.dumps(rec.result) if rec.result is not None else None,
                    rec.created_at, rec.updated_at, rec.started_at, rec.finished_at,
                    rec.segments_done, rec.segments_total, rec.lease_holder, rec.lease_token,
                    rec.lease_until,
                ),
            )  # fmt: skip

    def get(self, anim_id: str) -> AnimationRecord | None:
        with self._b.read() as c:
            rows = c.execute(
                f"SELECT {_COLUMNS} FROM animations WHERE id = ?", (anim_id,)
            ).fetchall()  # fetchall: the statement is finished, no read snapshot stays open
        return _row(rows[0]) if rows else None

    def page(
        self, offset: int, limit: int, owner: str | None = None
    ) -> tuple[list[AnimationRecord], int]:
        where, args = ("WHERE owner = ?", (owner,)) if owner is not None else ("", ())
        with self._b.read(snapshot=True) as c:
            total = c.execute(f"SELECT COUNT(*) AS n FROM animations {where}", args).fetchone()
            rows = c.execute(
                f"SELECT {_COLUMNS} FROM animations {where} "
                "ORDER BY created_at DESC, id LIMIT ? OFFSET ?",
                (*args, limit, offset),
            ).fetchall()
        return [_row(r) for r in rows], int(total["n"])

    def delete(self, anim_id: str) -> bool:
        with self._b.write() as c:
            c.execute("DELETE FROM segment_tasks WHERE anim_id = ?", (anim_id,))
            c.execute("DELETE FROM segment_plans WHERE anim_id = ?", (anim_id,))
            return int(c.execute("DELETE FROM animations WHERE id = ?", (anim_id,)).rowcount) > 0

    def count_active(self, owner: str) -> int:
        with self._b.read() as c:
            row = c.execute(
                "SELECT COUNT(*) AS n FROM animations WHERE owner = ? AND status IN (?, ?)",
                (owner, *ACTIVE),
            ).fetchall()
        return int(row[0]["n"])

    def count_queued(self) -> int:
        with self._b.read() as c:
            row = c.execute(
                "SELECT COUNT(*) AS n FROM animations WHERE status = 'queued'"
            ).fetchall()
        return int(row[0]["n"])

    def start(
        self, anim_id: str, holder: str, token: str, lease_s: float
    ) -> AnimationRecord | None:
        now = time.time()
        with self._b.write() as c:
            row = c.execute(
                f"SELECT {_COLUMNS} FROM animations WHERE id = ?{self._b.lock_row}", (anim_id,)
            ).fetchone()
            if row is None or row["status"] not in ACTIVE:
                return None
            split = c.execute(
                "SELECT enqueued FROM segment_plans WHERE anim_id = ?", (anim_id,)
            ).fetchall()
            if split and split[0]["enqueued"]:  # its segment tasks run: a stale job message
                return None
            if row["status"] == "running" and row["lease_token"] != token:
                until = row["lease_until"]  # None: started before leases existed
                if until is not None and until >= now:
                    return None
            c.execute(
                "UPDATE animations SET status = 'running', attempts = attempts + 1, "
                "progress = 0, segments_done = NULL, segments_total = NULL, started_at = ?, "
                "updated_at = ?, lease_holder = ?, lease_token = ?, lease_until = ?, "
                "worker_pid = NULL WHERE id = ?",
                (now, now, holder, token, now + lease_s, anim_id),
            )
        rec = _row(row)
        rec.status, rec.attempts, rec.progress = "running", rec.attempts + 1, 0.0
        rec.segments_done = rec.segments_total = rec.worker_pid = None
        rec.started_at = rec.updated_at = now
        rec.lease_holder, rec.lease_token, rec.lease_until = holder, token, now + lease_s
        return rec

    def renew(self, anim_id: str, holder: str, token: str, lease_s: float) -> bool:
        with self._b.write() as c:
            cur = c.execute(
                "UPDATE animations SET lease_until = ? WHERE id = ? AND status = 'running' "
                "AND lease_holder = ? AND lease_token = ?",
                (time.time() + lease_s, anim_id, holder, token),
            )
            return int(cur.rowcount) > 0

    def set_worker(self, anim_id: str, pid: int | None) -> None:
        with self._b.write() as c:
            c.execute("UPDATE animations SET worker_pid = ? WHERE id = ?", (pid, anim_id))

    def set_progress(self, anim_id: str, progress: float) -> None:
        with self._b.write() as c:
            c.execute(
                "UPDATE animations SET progress = ?, updated_at = ? "
                "WHERE id = ? AND status = 'running'",
                (min(max(progress, 0.0), 1.0), time.time(), anim_id),
            )

    def set_segments(self, anim_id: str, done: int, total: int) -> None:
        with self._b.write() as c:
            c.execute(
                "UPDATE animations SET segments_done = ?, segments_total = ?, updated_at = ? "
                "WHERE id = ? AND status = 'running'",
                (int(done), int(total), time.time(), anim_id),
            )

    def finish(self, anim_id: str, result: dict[str, Any]) -> bool:
        now = time.time()
        with self._b.write() as c:
            cur = c.execute(
                "UPDATE animations SET status = 'done', progress = 1, result = ?, "
                "error = NULL, worker_pid = NULL, finished_at = ?, updated_at = ? "
                "WHERE id = ? AND status = 'running'",
                (json.dumps(result), now, now, anim_id),
            )
            return int(cur.rowcount) > 0

    def fail(self, anim_id: str, error: str) -> bool:
        now = time.time()
        with self._b.write() as c:
            cur = c.execute(
                "UPDATE animations SET status = 'failed', error = ?, worker_pid = NULL, "
                "finished_at = ?, updated_at = ? WHERE id = ? AND status IN (?, ?)",
                (error, now, now, anim_id, *ACTIVE),
            )
            return int(cur.rowcount) > 0

    # -- segment tasks (service/jobs/segtasks.py) ----------------------------------------------

    def split(
        self,
        anim_id: str,
        holder: str,
        token: str,
        total: int,
        hint: dict[str, Any] | None,
        done: dict[int, tuple[int, str]],
    ) -> bool:
        """The running job of `anim_id` (held by `holder` for message `token`) becomes
        `total` segment tasks and an ASSEMBLE task; `done`: segments already encoded and
        stored ({index: (bytes, sha256)}); `hint`: segment 0's bpvf search end (JSON).
        Again for the same job (its message delivered again before the tasks were
        enqueued): tasks already done stay done. False when the job is not this holder's."""
        now = time.time()
        with self._b.write() as c:
            row = c.execute(
                f"SELECT status, lease_holder, lease_token FROM animations WHERE id = ?"
                f"{self._b.lock_row}",
                (anim_id,),
            ).fetchone()
            if row is None or row["status"] != "running" or row["lease_holder"] != holder or (
                row["lease_token"] != token
            ):
                return False
            c.execute("DELETE FROM segment_plans WHERE anim_id = ?", (anim_id,))
            c.execute(
                "INSERT INTO segment_plans (anim_id, total, hint, enqueued, created_at) "
                "VALUES (?, ?, ?, 0, ?)",
                (anim_id, int(total), json.dumps(hint), now),
            )
            have = {
                int(r["idx"]): r["status"]
                for r in c.execute(
                    "SELECT idx, status FROM segment_tasks WHERE anim_id = ?", (anim_id,)
                ).fetchall()
            }
            for idx in [*range(int(total)), ASSEMBLE]:
                if idx in done and have.get(idx) != "done":
                    size, sha = done[idx]
                    c.execute("DELETE FROM segment_tasks WHERE anim_id = ? AND idx = ?",
                              (anim_id, idx))  # fmt: skip
                    c.execute(
                        "INSERT INTO segment_tasks (anim_id, idx, status, bytes, sha256) "
                        "VALUES (?, ?, 'done', ?, ?)",
                        (anim_id, idx, int(size), sha),
                    )
                elif idx not in have:
                    c.execute(
                        "INSERT INTO segment_tasks (anim_id, idx, status) VALUES (?, ?, 'queued')",
                        (anim_id, idx),
                    )
            n = self._count_done(c, anim_id)
            c.execute(
                "UPDATE animations SET segments_done = ?, segments_total = ?, worker_pid = NULL, "
                "updated_at = ? WHERE id = ?",
                (n, int(total), now, anim_id),
            )
        return True

    def split_enqueued(self, anim_id: str) -> None:
        """The segment tasks of `anim_id` are all on the queue: its job message is done with
        (a stale delivery of it is dropped by `start`)."""
        with self._b.write() as c:
            c.execute("UPDATE segment_plans SET enqueued = 1 WHERE anim_id = ?", (anim_id,))

    def segment_plan(self, anim_id: str) -> SegmentPlanRow | None:
        """The split of `anim_id`'s job (None: not split) and its tasks."""
        with self._b.read(snapshot=True) as c:
            rows = c.execute(
                "SELECT total, hint, enqueued FROM segment_plans WHERE anim_id = ?", (anim_id,)
            ).fetchall()
            if not rows:
                return None
            tasks = c.execute(
                "SELECT idx, status, attempts, holder, token, lease_until, bytes, sha256 "
                "FROM segment_tasks WHERE anim_id = ? ORDER BY idx",
                (anim_id,),
            ).fetchall()
        return SegmentPlanRow(
            anim_id=anim_id,
            total=int(rows[0]["total"]),
            hint=json.loads(rows[0]["hint"]) if rows[0]["hint"] else None,
            enqueued=bool(rows[0]["enqueued"]),
            tasks={int(t["idx"]): _task_row(t) for t in tasks},
        )

    def start_task(
        self, anim_id: str, idx: int, holder: str, token: str, lease_s: float
    ) -> TaskRow | None:
        """Start (or take over) task `idx` (a segment index, or ASSEMBLE) of `anim_id`'s
        split job for `holder`, delivered by message `token` (attempts + 1, leased for
        `lease_s` seconds). Taken over when its lease lapsed or it runs for the same
        message (a redelivery). None when the job is not running, the task is done, or it
        runs under a live lease for another message (a duplicate)."""
        now = time.time()
        with self._b.write() as c:
            job = c.execute(
                f"SELECT status FROM animations WHERE id = ?{self._b.lock_row}", (anim_id,)
            ).fetchone()
            if job is None or job["status"] != "running":
                return None
            rows = c.execute(
                "SELECT idx, status, attempts, holder, token, lease_until, bytes, sha256 "
                "FROM segment_tasks WHERE anim_id = ? AND idx = ?",
                (anim_id, idx),
            ).fetchall()
            if not rows or rows[0]["status"] == "done":
                return None
            if idx == ASSEMBLE:  # only once every segment is stored (a duplicate may be early)
                plan = c.execute(
                    "SELECT total FROM segment_plans WHERE anim_id = ?", (anim_id,)
                ).fetchall()
                if not plan or self._count_done(c, anim_id) < int(plan[0]["total"]):
                    return None
            t = rows[0]
            if t["status"] == "running" and t["token"] != token:
                if t["lease_until"] is not None and t["lease_until"] >= now:
                    return None
            c.execute(
                "UPDATE segment_tasks SET status = 'running', attempts = attempts + 1, "
                "holder = ?, token = ?, lease_until = ? WHERE anim_id = ? AND idx = ?",
                (holder, token, now + lease_s, anim_id, idx),
            )
        task = _task_row(t)
        task.status, task.attempts = "running", task.attempts + 1
        task.holder, task.token, task.lease_until = holder, token, now + lease_s
        return task

    def renew_task(self, anim_id: str, idx: int, holder: str, token: str, lease_s: float) -> bool:
        """Extend `holder`'s lease on task `idx`; False when the job was deleted, failed or
        finished, or the task was taken over (the holder must stop, storing nothing)."""
        with self._b.write() as c:
            cur = c.execute(
                "UPDATE segment_tasks SET lease_until = ? WHERE anim_id = ? AND idx = ? "
                "AND status = 'running' AND holder = ? AND token = ? AND EXISTS "
                "(SELECT 1 FROM animations WHERE id = ? AND status = 'running')",
                (time.time() + lease_s, anim_id, idx, holder, token, anim_id),
            )
            return int(cur.rowcount) > 0

    def release_task(self, anim_id: str, idx: int, holder: str, token: str) -> None:
        """Give task `idx` back unfinished (its message goes back to the queue)."""
        with self._b.write() as c:
            c.execute(
                "UPDATE segment_tasks SET status = 'queued', holder = NULL, lease_until = NULL "
                "WHERE anim_id = ? AND idx = ? AND status = 'running' AND holder = ? "
                "AND token = ?",
                (anim_id, idx, holder, token),
            )

    def task_done(
        self, anim_id: str, idx: int, holder: str, token: str, size: int, sha256: str
    ) -> tuple[str, int, int]:
        """Segment task `idx` encoded, its bytes stored (`size` bytes, `sha256`): done once,
        however often this is called. Returns (state, segments done, total); state "ok",
        "taken" (the task is another holder's now: nothing to do) or "gone" (the job was
        deleted, failed or finished: the caller removes what it stored). Race-free across
        processes: the job's row is locked first (PostgreSQL; SQLite locks the file), so of
        two last segments finishing together exactly one sees done == total."""
        now = time.time()
        with self._b.write() as c:
            job = c.execute(
                f"SELECT status FROM animations WHERE id = ?{self._b.lock_row}", (anim_id,)
            ).fetchone()
            plan = c.execute(
                "SELECT total FROM segment_plans WHERE anim_id = ?", (anim_id,)
            ).fetchall()
            if job is None or job["status"] != "running" or not plan:
                return "gone", 0, 0
            total = int(plan[0]["total"])
            cur = c.execute(
                "UPDATE segment_tasks SET status = 'done', bytes = ?, sha256 = ?, "
                "lease_until = NULL WHERE anim_id = ? AND idx = ? AND status = 'running' "
                "AND holder = ? AND token = ?",
                (int(size), sha256, anim_id, idx, holder, token),
            )
            if int(cur.rowcount) == 0:
                return "taken", self._count_done(c, anim_id), total
            n = self._count_done(c, anim_id)
            c.execute(
                "UPDATE animations SET segments_done = ?, progress = ?, updated_at = ? "
                "WHERE id = ?",
                (n, SPLIT_PROGRESS[0] + SPLIT_PROGRESS[1] * n / total, now, anim_id),
            )
        return "ok", n, total

    def drop_tasks(self, anim_id: str) -> None:
        """Forget the split of `anim_id`'s job (it is finished or failed)."""
        with self._b.write() as c:
            c.execute("DELETE FROM segment_tasks WHERE anim_id = ?", (anim_id,))
            c.execute("DELETE FROM segment_plans WHERE anim_id = ?", (anim_id,))

    @staticmethod
    def _count_done(c: _Conn, anim_id: str) -> int:
        row = c.execute(
            "SELECT COUNT(*) AS n FROM segment_tasks WHERE anim_id = ? AND idx >= 0 "
            "AND status = 'done'",
            (anim_id,),
        ).fetchone()
        return int(row["n"])

    def usable(self) -> bool:
        try:
            with self._b.write() as c:
                c.execute("SELECT 1").fetchone()
            return True
        except (sqlite3.Error, RuntimeError):  # MetadataUnavailable is a RuntimeError
            return False


class SQLiteMetadataStore(SQLMetadataStore):
    """Metadata in one SQLite file (WAL mode): the embedded default."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        super().__init__(_SQLite(self.path))


class PostgresMetadataStore(SQLMetadataStore):
    """Metadata in PostgreSQL (`url`: a libpq URL, `postgresql://user@host:port/db`)."""

    def __init__(self, url: str, max_size: int = 16) -> None:
        self.url = url
        super().__init__(_Postgres(url, max_size))


def open_metadata_store(url: str | None, default_path: Path) -> SQLMetadataStore:
    """The store named by `url` (`Settings.database_url`), initialised: PostgreSQL for
    `postgresql://` / `postgres://`, SQLite for `sqlite:///path`, else SQLite at
    `default_path`."""
    store: SQLMetadataStore
    if url and url.startswith(("postgresql://", "postgres://")):
        store = PostgresMetadataStore(url)
    elif url and url.startswith("sqlite:///"):
        store = SQLiteMetadataStore(Path(url.removeprefix("sqlite://")))
    else:
        store = SQLiteMetadataStore(default_path)
    store.init()
    return store
