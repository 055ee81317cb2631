"""The job runner: one supervised worker process per job, at most `workers` at a time.

A supervisor thread claims job messages from the job queue (service/jobs/queue.py) and
starts the job in the metadata store under a lease (`store.start`), fetches its inputs from
the blob store into scratch space, runs it in a worker process, relays its progress to the
store, renews both leases, enforces the time limit and the memory limit, stores the stream
and only then completes the message. A worker process that dies makes the job `failed` with
the reason; a supervisor that dies (server or `meshwave worker` killed, or stalled) leaves
its claims to lapse, and the queue delivers them again (`MAX_ATTEMPTS` starts at most).

`LocalProcessRunner` is that supervisor (in `meshwave serve` by default, in `meshwave
worker`); `QueueClient` is what an API process uses when a queue URL is set: it only
enqueues.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import multiprocessing as mp
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Protocol

from service.jobs.budget import resident_bytes
from service.jobs.queue import Claim, JobQueue, worker_identity
from service.jobs.segtasks import (
    SegmentOut,
    Split,
    TaskId,
    assemble_job,
    assemble_task,
    file_sha256,
    parse_task,
    plan_job,
    segment_job,
    segment_task,
)
from service.jobs.spec import EncodeParams, JobInput, JobResult, WorkerSpec
from service.settings import Settings
from service.storage.blobs import BlobStore, storage_failure
from service.storage.keys import (
    animation_prefix,
    head_key,
    segment_key,
    stream_key,
    tasks_prefix,
    upload_prefix,
)
from service.storage.meta import ASSEMBLE, AnimationRecord, MetadataStore
from service.storage.sql import MetadataUnavailable

log = logging.getLogger("meshwave.jobs")


class JobRunner(Protocol):
    """What the HTTP layer needs from a job engine."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def submit(self, anim_id: str) -> None:
        """Queue the job of the (just created, `queued`) record `anim_id`."""
        ...

    def cancel(self, anim_id: str) -> None:
        """Stop the job of `anim_id` if it is running here (its record is being deleted;
        a worker elsewhere sees it at its next lease renewal)."""
        ...

    def usable(self) -> bool: ...

    def drain(self, deadline: float) -> None:
        """Take no new job; those running may finish until `deadline` (time.monotonic()),
        when `stop` stops them and gives them back to the queue (a graceful shutdown)."""
        ...


class QueueClient:
    """The job engine of an API process when jobs go through a task queue: it enqueues;
    `meshwave worker` processes encode."""

    def __init__(self, queue: JobQueue) -> None:
        self.queue = queue
        self._lock = threading.Lock()

    def start(self) -> None:
        pass

    def stop(self) -> None:
        self.queue.close()

    def submit(self, anim_id: str) -> None:
        with self._lock:  # one broker connection, shared by the request threads
            self.queue.enqueue(anim_id)

    def cancel(self, anim_id: str) -> None:
        pass  # the worker's next `store.renew` fails: it stops the job

    def drain(self, deadline: float) -> None:
        pass  # runs no job

    def usable(self) -> bool:
        with self._lock:
            return self.queue.usable()


@dataclass
class _Running:
    rec: AnimationRecord
    claim: Claim
    proc: BaseProcess
    conn: Connection
    out: str
    scratch: Path
    deadline: float
    outcome: tuple[str, Any] | None = None
    last_progress: float = 0.0
    last_write: float = field(default_factory=time.monotonic)
    cancelled: bool = False
    peak_rss: int = 0
    slots: int = 1
    """Worker slots the job holds: > 1 while its segments encode in that many processes."""
    eta: tuple[float, float, float, float] | None = None
    """(monotonic start, progress at start, span, expected seconds) of the encode, reported
    by the worker: progress moves on in time between the codec's stage reports."""
    task: TaskId | None = None
    """A split job's segment or assemble task (None: a job message)."""

    @property
    def key(self) -> str:
        """Its entry in the runner's table: the message's name."""
        return self.claim.job_id

    @property
    def is_task(self) -> bool:
        return self.task is not None and self.task.kind != "job"


WORKER_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""One BLAS thread per encoding worker: there is one worker per core already, and idle BLAS
threads spinning on a busy machine tripled the encoder's CPU time in measurements."""


WATCH_S = 0.1
"""How often the supervisor looks at its workers' memory while jobs run, seconds."""


def _context() -> Any:
    for var in WORKER_THREAD_VARS:  # inherited by the forkserver and every worker it forks
        os.environ.setdefault(var, "1")
    try:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(
            ["service.jobs.worker", "codec.coder", "codec.io", "service.jobs.preload"]
        )
        return ctx
    except ValueError:  # no forkserver on this platform
        return mp.get_context("spawn")


def _proportional(pid: int) -> int:
    """Proportional set size of `pid` (its shared pages split among the processes sharing
    them), bytes; its resident size where the kernel has no smaps_rollup."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return resident_bytes(pid)


def process_tree(pid: int) -> list[int]:
    """`pid` and all its descendants (read from /proc; processes that end meanwhile skipped)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def tree_resident(pid: int) -> int:
    """Memory of process `pid` and all its descendants (a job encoding segments in forked
    child processes), bytes: the sum of their proportional set sizes, so the pages a fork
    shares with its parent count once, not once per process."""
    return sum(_proportional(p) for p in process_tree(pid))


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


class LocalProcessRunner:
    """Runs jobs from `queue` in local worker processes (forkserver, else spawn)."""

    def __init__(
        self,
        store: MetadataStore,
        blobs: BlobStore,
        workers: int,
        timeout_s: float,
        max_unpacked: int = 4 << 30,
        memory_budget: int | None = None,
        memory_limit: int | None = None,
        *,
        queue: JobQueue,
        scratch: Path,
        lease_s: float = 30.0,
        max_attempts: int = 2,
        share_idle: bool = True,
        role: str = "server",
        split: bool = False,
    ) -> None:
        from service.jobs.budget import default_worker_budget

        self.max_unpacked = max_unpacked
        self.memory_budget = memory_budget or default_worker_budget(workers)
        """A job whose estimated peak (from the input's real counts) is above this is refused."""
        self.memory_limit = memory_limit or self.memory_budget
        """A worker whose resident set passes this is killed (and its address space is capped
        near it): a misestimate fails the job, it never takes the host's memory."""
        self.store = store
        self.blobs = blobs
        self.queue = queue
        self.scratch = Path(scratch)
        """Local directory for a job's inputs and stream while it runs."""
        self.workers = workers
        self.timeout_s = timeout_s
        self.lease_s = lease_s
        """Leases (queue message and job record) last this long unless renewed, seconds."""
        self.renew_s = min(lease_s / 4, 5.0)
        self.max_attempts = max_attempts
        self.share_idle = share_idle
        """Give a job the idle worker slots for its segments when no other job waits."""
        self.role = role
        """What this supervisor runs in ("server" or "worker"), for messages."""
        self.split = split
        """Split a job of several segments into segment tasks (service/jobs/segtasks.py)
        that any worker on the queue takes, instead of encoding it in one worker."""
        self.holder = worker_identity()
        self._ctx = _context()
        self._running: dict[str, _Running] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = mp.Pipe(duplex=False)
        self._thread: threading.Thread | None = None
        self._cancel: set[str] = set()
        self._cancel_keys: set[str] = set()
        """Tasks (message names) to stop: their job or task is no longer this worker's."""
        self._fill_due = 0.0
        self._renew_due = 0.0
        self._ready = threading.Event()
        """Set once the supervisor can start jobs and has looked at the queue once."""
        self._drain_until: float | None = None
        """Set by `drain`: no job is claimed any more; running ones may go on until then
        (time.monotonic())."""

    # -- public interface -------------------------------------------------------------------

    def start(self) -> None:
        log.info(
            "worker memory: jobs estimated above %d MiB are refused, a worker above %d MiB "
            "resident is stopped",
            self.memory_budget >> 20,
            self.memory_limit >> 20,
        )
        self.scratch.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._loop, name="meshwave-jobs", daemon=True)
        self._thread.start()

    def drain(self, deadline: float) -> None:
        """Claim no more jobs; the running ones may finish until `deadline` (monotonic
        seconds; an earlier deadline given later wins). Safe to call from a signal handler."""
        if self._drain_until is None or deadline < self._drain_until:
            self._drain_until = deadline
        self.wake()

    def stop(self, grace_s: float | None = None) -> None:
        """Stop the supervisor and its workers; their jobs go back to the queue (started
        again by the next supervisor, within `MAX_ATTEMPTS`). With `grace_s` (or after
        `drain`), no job is claimed any more and the running ones may first finish, until the
        grace period ends (their outcomes stored as usual)."""
        if grace_s is not None:
            self.drain(time.monotonic() + grace_s)
        if self._drain_until is not None:
            left = max(self._drain_until - time.monotonic(), 0.0)
            if self.running():
                log.info("stopping: up to %.1f s for %d running job(s)", left, self.running())
            while self.running() and time.monotonic() < self._drain_until and self.alive():
                time.sleep(0.05)
        self._stop.set()
        self.wake()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._lock:
            running = list(self._running.values())
            self._running.clear()
        for r in running:
            self._kill(r.proc)
            self._cleanup(r)
            try:
                self.queue.release(r.claim)
                log.info("job %s given back to the queue (stopping)", r.rec.id)
            except Exception:  # the lease lapses instead
                log.exception("could not give job %s back to the queue", r.rec.id)
        self.queue.close()

    def submit(self, anim_id: str) -> None:
        self.queue.enqueue(anim_id)
        self.wake()

    def wake(self) -> None:
        try:
            self._wake_w.send_bytes(b"x")
        except OSError:
            pass

    def cancel(self, anim_id: str) -> None:
        with self._lock:
            self._cancel.add(anim_id)
        self.wake()

    def usable(self) -> bool:
        """The supervisor runs, its worker processes can start, and it has claimed what the
        queue held at start (jobs interrupted too often are already failed)."""
        return self._thread is not None and self._thread.is_alive() and self._ready.is_set()

    def alive(self) -> bool:
        """The supervisor thread runs (ready or still starting)."""
        return self._thread is not None and self._thread.is_alive()

    def running(self) -> int:
        """Jobs running now."""
        with self._lock:
            return len(self._running)

    def wait_stopped(self) -> None:
        """Block until the supervisor thread ends (`stop` from another thread or a signal)."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=0.5)

    # -- supervisor -------------------------------------------------------------------------

    def _loop(self) -> None:
        if self._ctx.get_start_method() == "forkserver":
            try:  # start it now: it loads (or first compiles) the codec kernels meanwhile
                from multiprocessing import forkserver

                forkserver.ensure_running()
                # and wait until it can fork (its preload done) before claiming any job: a
                # claim's lease must not lapse while the first worker waits for it
                probe = self._ctx.Process(target=time.sleep, args=(0,), daemon=True)
                probe.start()
                probe.join()
            except Exception:
                log.exception("could not start the worker forkserver early")
        log.info("job supervisor ready: %d worker slot(s)", self.workers)
        while not self._stop.is_set():
            try:
                self._step()
            except MetadataUnavailable as exc:  # an outage: one line, then retry
                log.warning("job supervisor: the metadata store is unavailable (%s)", exc)
                time.sleep(1.0)
            except Exception as exc:  # keep supervising whatever happens
                storage = storage_failure(exc)
                if storage is None:
                    log.exception("job supervisor step failed")
                else:  # the disk full or read-only: one line, then retry
                    log.warning("job supervisor: %s (%s: %s)", storage[1], type(exc).__name__, exc)
                time.sleep(0.5)

    def _step(self) -> None:
        self.queue.pump()
        if time.monotonic() >= self._fill_due:  # claim work when woken, done, or twice a second
            self._fill_due = time.monotonic() + 0.5
            self._fill()
            self._ready.set()
        if time.monotonic() >= self._renew_due:
            self._renew_due = time.monotonic() + self.renew_s
            self._renew()
        with self._lock:
            running = list(self._running.values())
        objs: list[Any] = [self._wake_r]
        for r in running:
            objs.append(r.conn)
            objs.append(r.proc.sentinel)
        ready = wait(objs, timeout=WATCH_S if running else 0.5)
        if self._wake_r in ready:
            self._fill_due = 0.0
            while self._wake_r.poll():
                self._wake_r.recv_bytes()
        for r in running:
            self._drain(r)
            if r.eta is not None:  # an estimate between the codec's few stage reports
                t0, start, span, expected = r.eta
                timed = 0.97 * (1.0 - math.exp(-(time.monotonic() - t0) / expected))
                self._progress(r, start + span * timed)  # 97 %: never complete before it is
        self._handle_cancel()
        now = time.monotonic()
        for r in running:
            pid = r.proc.pid
            rss = 0 if not pid else tree_resident(pid) if r.slots > 1 else resident_bytes(pid)
            r.peak_rss = max(r.peak_rss, rss)
            limit = self.memory_limit * r.slots
            if rss > limit and r.outcome is None and r.proc.is_alive():
                r.proc.kill()  # at once: it may be growing by hundreds of MB a second
                r.proc.join(timeout=5)
                self._drain(r)
                r.outcome = (
                    "failed",
                    f"stopped: the worker used {rss >> 20} MiB of memory, over this server's "
                    f"limit of {self.memory_limit >> 20} MiB per job"
                    + (f" and worker process ({r.slots} processes)" if r.slots > 1 else "")
                    + " (MESHWAVE_WORKER_MEMORY_LIMIT_BYTES)",
                )
                self._finish(r)
            elif not r.proc.is_alive() or r.outcome is not None:
                r.proc.join(timeout=5)
                self._drain(r)
                self._finish(r)
            elif now > r.deadline:
                self._kill(r.proc)
                self._drain(r)
                r.outcome = (
                    "failed",
                    f"stopped: the job ran longer than the time limit of {self.timeout_s:g} s",
                )
                self._finish(r)

    def _fill(self) -> None:
        while not self._stop.is_set() and self._drain_until is None:
            with self._lock:
                used = sum(r.slots for r in self._running.values())
            if used >= self.workers:
                return
            claim = self.queue.claim(self.holder, self.lease_s)
            if claim is None:
                return
            try:
                task = parse_task(claim.job_id)
            except ValueError:
                log.error("dropping message %r: not a meshwave job or task", claim.job_id)
                self.queue.complete(claim)
                continue
            if task.kind != "job":
                self._start_task(claim, task)
                continue
            rec = self.store.start(claim.job_id, self.holder, claim.token, self.lease_s)
            if rec is None:  # deleted, finished, or a duplicate of a message running elsewhere
                log.info("job %s: nothing to do for message %s", claim.job_id, claim.token)
                self.queue.complete(claim)
                continue
            if rec.attempts > self.max_attempts:
                reason = (
                    f"the {self.role} stopped while this job was running, "
                    f"{rec.attempts - 1} time(s); not retried again"
                )
                log.warning("job %s failed: %s", rec.id, reason)
                if self.store.fail(rec.id, reason):
                    self.blobs.delete_prefix(upload_prefix(rec.id))
                self.queue.complete(claim)
                continue
            if rec.attempts > 1:
                log.warning("job %s re-queued after its %s stopped: attempt %d", rec.id,
                            self.role, rec.attempts)  # fmt: skip
            try:  # idle workers go to this job if no other waits for one: its segments
                # encode in parallel; the worker gives back what it cannot use once it knows
                # its segments ("slots")
                idle = self.workers - used
                share = self.share_idle and idle > 1 and self.store.count_queued() == 0
                self._launch(rec, claim, idle if share else 1, run=plan_job if self.split else None)
            except Exception as exc:
                log.exception("could not start a worker for %s", rec.id)
                storage = storage_failure(exc)
                why = (f"could not fetch the upload: {storage[1]}" if storage
                       else f"could not start a worker process: {exc}")  # fmt: skip
                self.store.fail(rec.id, why)
                self.queue.complete(claim)

    def _fetch_inputs(self, rec: AnimationRecord, where: Path) -> tuple[list[Path], Path | None]:
        """The job's uploaded files, copied from the blob store into `where` under the names
        they were uploaded with (frames, and a point cache's mesh in `mesh/`, as uploaded)."""
        frames: list[Path] = []
        mesh: list[Path] = []
        for item in (JobInput.from_dict(i) for i in rec.inputs):
            dest = (where / "mesh" if item.role == "mesh" else where) / item.filename
            dest.parent.mkdir(parents=True, exist_ok=True)
            self.blobs.get_file(item.key, dest)
            (mesh if item.role == "mesh" else frames).append(dest)
        return frames, mesh[0] if mesh else None

    def _scratch_dir(self, rec: AnimationRecord, task: TaskId | None, attempt: int | None
                     ) -> Path:  # fmt: skip
        """Where a job's (or a task's) attempt works."""
        if task is None or task.kind == "job":
            return self.scratch / f"{rec.id}-{rec.attempts}"
        return self.scratch / f"{rec.id}-{task.kind}{max(task.index, 0)}-{attempt}"

    def _launch(
        self,
        rec: AnimationRecord,
        claim: Claim,
        slots: int = 1,
        *,
        run: Any = None,
        task: TaskId | None = None,
        attempt: int | None = None,
        parts: list[str] | None = None,
    ) -> None:
        """Start a worker process for `rec`'s job (`run`: what it runs, default
        `encode_job`), or for one of its tasks (`task`, its `attempt`; `parts`: blob keys
        fetched into the scratch directory's `parts/` first, for the assemble)."""
        from service.jobs.worker import job_main

        missing = [i["filename"] for i in rec.inputs if not self.blobs.exists(i["key"])]
        if missing:
            if self.store.fail(rec.id, f"the uploaded file {missing[0]} is missing from storage"):
                self._clean_failed(rec.id)
            self.queue.complete(claim)
            return
        where = self._scratch_dir(rec, task, attempt)
        name = where.name
        shutil.rmtree(where, ignore_errors=True)
        try:
            if parts:
                (where / "parts").mkdir(parents=True, exist_ok=True)
                for i, key in enumerate(parts):
                    self.blobs.get_file(key, where / "parts" / f"{i:06d}.bin")
            frames, mesh = self._fetch_inputs(rec, where / "in")
            spec = WorkerSpec(
                frames=frames,
                mesh=mesh,
                params=EncodeParams.from_dict(rec.params),
                out=where / "stream.mwv",
                input_dir=where / "in",
                max_unpacked=self.max_unpacked,
                memory_budget=self.memory_budget,
                memory_limit=self.memory_limit,
                jobs=max(1, slots),
            )
            parent, child = self._ctx.Pipe(duplex=False)
            args: tuple[Any, ...] = (child, spec) if run is None else (child, spec, run)
            proc = self._ctx.Process(
                target=job_main, args=args, name=f"meshwave-job-{name}", daemon=True
            )
            proc.start()
        except BaseException:
            shutil.rmtree(where, ignore_errors=True)
            raise
        child.close()
        if task is None:
            self.store.set_worker(rec.id, proc.pid)
            log.info("job %s started in worker pid %s (attempt %d)", rec.id, proc.pid,
                     rec.attempts)  # fmt: skip
        else:
            log.info("task %s started in worker pid %s (attempt %d)", claim.job_id, proc.pid,
                     attempt)  # fmt: skip
        with self._lock:
            self._running[claim.job_id] = _Running(
                rec, claim, proc, parent, str(spec.out), where,
                time.monotonic() + self.timeout_s, slots=max(1, slots), task=task,
            )  # fmt: skip

    def _renew(self) -> None:
        """Renew the leases of the running jobs; a job whose record is gone or was taken
        over (this supervisor stalled past its lease) is stopped, nothing stored."""
        with self._lock:
            running = list(self._running.values())
        for r in running:
            self.queue.heartbeat(r.claim, self.lease_s)
            if not self._still_held(r):
                what = r.key if r.is_task else f"job {r.key}"
                log.warning("%s: deleted or taken over by another worker; stopped", what)
                with self._lock:
                    self._cancel_keys.add(r.key)

    def _still_held(self, r: _Running) -> bool:
        """Renew `r`'s lease on its job or task; False when it is no longer this worker's."""
        if r.is_task:
            assert r.task is not None
            return self.store.renew_task(r.rec.id, r.task.index, self.holder, r.claim.token,
                                         self.lease_s)  # fmt: skip
        return self.store.renew(r.rec.id, self.holder, r.claim.token, self.lease_s)

    def _drain(self, r: _Running) -> None:
        try:
            while r.conn.poll():
                msg = r.conn.recv()
                if msg[0] in ("progress", "segments", "eta") and r.is_task:
                    continue  # a split job's progress is its segments done (`task_done`)
                if msg[0] == "progress":
                    p = float(msg[1])
                    self._progress(r, p)
                    if r.eta is not None:  # the estimate in time goes on from the codec's report
                        t0, start, span, expected = r.eta
                        now, end = time.monotonic(), start + span
                        timed = start + span * 0.97 * (1.0 - math.exp(-(now - t0) / expected))
                        if timed < p < end:
                            left = expected * (end - p) / span
                            r.eta = (now, p, end - p, max(left, 0.5))
                elif msg[0] == "slots":  # what the job uses of the slots it was given
                    if int(msg[1]) < r.slots:
                        r.slots = max(1, int(msg[1]))
                        self._fill_due = 0.0
                    if r.slots > 1:
                        log.info("job %s encodes its segments in %d processes", r.rec.id, r.slots)
                elif msg[0] == "segments":
                    self.store.set_segments(r.rec.id, int(msg[1]), int(msg[2]))
                elif msg[0] == "eta":
                    r.eta = None
                    if msg[1] is not None:
                        r.eta = (time.monotonic(), float(msg[1]), float(msg[2]), float(msg[3]))
                else:
                    r.outcome = (str(msg[0]), msg[1])
        except (EOFError, OSError):
            pass

    def _progress(self, r: _Running, p: float) -> None:
        """Record progress `p` (never backwards; at most every 0.02 or every second)."""
        now = time.monotonic()
        if p > r.last_progress and (p - r.last_progress >= 0.02 or now - r.last_write >= 1.0):
            r.last_progress, r.last_write = p, now
            self.store.set_progress(r.rec.id, p)

    def _handle_cancel(self) -> None:
        with self._lock:
            ids, self._cancel = self._cancel, set()
            keys, self._cancel_keys = self._cancel_keys, set()
            targets = [r for r in self._running.values() if r.rec.id in ids or r.key in keys]
        for r in targets:
            r.cancelled = True
            self._kill(r.proc)
            self._finish(r)

    def _finish(self, r: _Running) -> None:
        with self._lock:
            if self._running.pop(r.key, None) is None:
                return
        self._fill_due = 0.0  # a worker is free
        r.conn.close()
        anim_id = r.rec.id
        settled = False  # the outcome is stored (or there is none to store)
        try:
            if r.cancelled:
                settled = True
                return
            # still this job's holder? (a supervisor that stalled past its lease has lost
            # the job to another worker: it stores nothing)
            if not self._still_held(r):
                what = r.key if r.is_task else f"job {r.key}"
                log.warning("%s: deleted or taken over meanwhile; nothing stored", what)
                settled = True
                return
            if r.outcome is not None and isinstance(r.outcome[1], (Split, SegmentOut)):
                try:  # a split or a segment stored, or (storage failing) delivered again
                    if isinstance(r.outcome[1], Split):
                        self._store_split(r, r.outcome[1])
                    else:
                        self._store_segment(r, r.outcome[1])
                    settled = True
                except Exception:
                    log.exception("%s: storing its outcome failed; it runs again", r.key)
                return
            if r.outcome is not None and r.outcome[0] == "done":
                result: JobResult = r.outcome[1]
                try:
                    self.blobs.put_file(stream_key(anim_id), Path(r.out))
                except Exception as exc:  # S3 unreachable, disk full: fail it, with the reason
                    storage = storage_failure(exc)
                    r.outcome = ("failed", "could not store the stream: " + (
                        storage[1] if storage else f"{type(exc).__name__}: {exc}"))  # fmt: skip
                    log.warning("job %s: storing the stream failed: %s: %s", anim_id,
                                type(exc).__name__, exc)  # fmt: skip
                    with contextlib.suppress(Exception):  # no partial stream is left
                        self.blobs.delete_prefix(stream_key(anim_id))
                else:
                    if self.store.finish(anim_id, result.to_dict()):
                        log.info("job %s done (worker peak ~%d MiB)", anim_id, r.peak_rss >> 20)
                        settled = True
                        self.blobs.delete_prefix(upload_prefix(anim_id))
                        if r.is_task:  # an assembled split job: its parts go
                            self.blobs.delete_prefix(tasks_prefix(anim_id))
                            self.store.drop_tasks(anim_id)
                    else:  # deleted while running
                        settled = True
                        self.blobs.delete_prefix(animation_prefix(anim_id))
                    return
            if r.outcome is not None:
                reason = str(r.outcome[1])
            elif (code := r.proc.exitcode) is not None and code < 0:
                reason = f"the worker process was killed by {_signal_name(code)}"
                if code == -signal.SIGKILL:
                    reason += " (killed externally or out of memory)"
            else:
                reason = f"the worker process exited unexpectedly with code {code}"
            if r.task is not None and r.task.kind == "segment" and not reason.startswith(
                "segment "
            ):
                reason = f"segment {r.task.index}: {reason}"
            elif r.task is not None and r.task.kind == "assemble":
                reason = f"assembling the segments: {reason}"
            log.info("job %s failed: %s", anim_id, reason)
            stored = self.store.fail(anim_id, reason)
            settled = True
            if stored:
                self._clean_failed(anim_id)
        finally:
            self._cleanup(r)
            try:  # the outcome is stored: the message is done (a redelivery finds it so);
                # else (the metadata or blob store failed) it goes back to the queue to run
                # again (attempts bound the retries: `start` / `start_task`)
                if settled:
                    self.queue.complete(r.claim)
                else:
                    log.warning("%s: its outcome could not be stored; given back to the "
                                "queue", r.key)  # fmt: skip
                    self.queue.release(r.claim)
            except Exception:
                log.exception("could not acknowledge the message of job %s", anim_id)

    def _cleanup(self, r: _Running) -> None:
        shutil.rmtree(r.scratch, ignore_errors=True)

    def _clean_failed(self, anim_id: str) -> None:
        """A failed job's upload and the parts of its split go (the record stays)."""
        self.blobs.delete_prefix(upload_prefix(anim_id))
        self.blobs.delete_prefix(tasks_prefix(anim_id))
        self.store.drop_tasks(anim_id)

    # -- a long job's segment tasks (service/jobs/segtasks.py) ------------------------------

    def _store_split(self, r: _Running, split: Split) -> None:
        """The job of `r` becomes segment tasks: its head (and segments done) stored, the
        split recorded, one message per segment left to do; the job message is then done."""
        anim_id = r.rec.id
        self.blobs.put_file(head_key(anim_id), split.head)
        done: dict[int, tuple[int, str]] = {}
        for index, path in split.done.items():
            done[index] = (path.stat().st_size, file_sha256(path))  # before: a put may move it
            self.blobs.put_file(segment_key(anim_id, index), path)
        if not self.store.split(anim_id, self.holder, r.claim.token, split.total, split.hint,
                                done):  # fmt: skip
            if self.store.get(anim_id) is None:  # deleted meanwhile
                self.blobs.delete_prefix(animation_prefix(anim_id))
            return
        plan = self.store.segment_plan(anim_id)
        todo = [] if plan is None else [
            i for i in range(split.total) if plan.tasks[i].status != "done"
        ]  # fmt: skip
        for index in todo:
            self.queue.enqueue(segment_task(anim_id, index))
        if not todo:
            self.queue.enqueue(assemble_task(anim_id))
        self.store.split_enqueued(anim_id)
        log.info("job %s split into %d segment tasks (%d queued)", anim_id, split.total,
                 len(todo))  # fmt: skip
        self.wake()

    def _start_task(self, claim: Claim, task: TaskId) -> None:
        """Run a segment or assemble message (`task`) if its job still wants it: a task done
        already, of a job gone or finished, or running for another message under a live
        lease, is acknowledged and dropped."""
        anim_id = task.anim_id
        idx = task.index if task.kind == "segment" else ASSEMBLE
        row = self.store.start_task(anim_id, idx, self.holder, claim.token, self.lease_s)
        if row is None:
            if task.kind == "segment":  # its done may not have reached the assemble yet
                self._assemble_if_complete(anim_id)
            log.info("%s: nothing to do for message %s", claim.job_id, claim.token)
            self.queue.complete(claim)
            return
        rec = self.store.get(anim_id)
        plan = self.store.segment_plan(anim_id)
        if rec is None or plan is None:
            self.queue.complete(claim)
            return
        what = f"segment {task.index}" if task.kind == "segment" else "the assemble step"
        if row.attempts > self.max_attempts:
            reason = (
                f"{what}: the {self.role} stopped while it was running, {row.attempts - 1} "
                "time(s); not retried again"
            )
            log.warning("job %s failed: %s", anim_id, reason)
            if self.store.fail(anim_id, reason):
                self._clean_failed(anim_id)
            self.queue.complete(claim)
            return
        if row.attempts > 1:
            log.warning("%s re-queued after its %s stopped: attempt %d", claim.job_id,
                        self.role, row.attempts)  # fmt: skip
        try:
            if task.kind == "segment":
                run: Any = functools.partial(segment_job, index=task.index, hint=plan.hint)
                self._launch(rec, claim, task=task, attempt=row.attempts, run=run)
                return
            keys = [head_key(anim_id)] + [segment_key(anim_id, i) for i in range(plan.total)]
            shas = [str(plan.tasks[i].sha256) for i in range(plan.total)]
            where = self._scratch_dir(rec, task, row.attempts) / "parts"
            run = functools.partial(
                assemble_job,
                head=where / f"{0:06d}.bin",
                parts=[(where / f"{i + 1:06d}.bin", shas[i]) for i in range(plan.total)],
            )
            self._launch(rec, claim, task=task, attempt=row.attempts, run=run, parts=keys)
        except Exception as exc:
            log.exception("could not start a worker for %s", claim.job_id)
            if self.store.fail(anim_id, f"{what}: could not start a worker process: {exc}"):
                self._clean_failed(anim_id)
            self.queue.complete(claim)

    def _store_segment(self, r: _Running, out: SegmentOut) -> None:
        """A segment task's chunks stored and its task marked done (once); the task that
        completes the count queues the assemble."""
        anim_id = r.rec.id
        key = segment_key(anim_id, out.index)
        self.blobs.put_file(key, Path(out.path))
        state, n, total = self.store.task_done(
            anim_id, out.index, self.holder, r.claim.token, out.bytes, out.sha256
        )
        if state == "gone":  # deleted or failed while it ran: leave nothing behind
            self.blobs.delete_prefix(key)
            log.info("%s: its job is gone; its chunks removed", r.key)
            return
        log.info("%s done (%d/%d)", r.key, n, total)
        if state == "ok" and n == total:
            self.queue.enqueue(assemble_task(anim_id))
            self.wake()

    def _assemble_if_complete(self, anim_id: str) -> None:
        """Queue the assemble of `anim_id`'s split job if every segment is done and the job
        still runs (a segment message delivered again after its worker stored it and died
        before queueing the assemble)."""
        rec = self.store.get(anim_id)
        plan = self.store.segment_plan(anim_id)
        if rec is None or rec.status != "running" or plan is None:
            return
        segs = [plan.tasks.get(i) for i in range(plan.total)]
        assembling = plan.tasks.get(ASSEMBLE)
        if all(t is not None and t.status == "done" for t in segs) and (
            assembling is not None and assembling.status != "done"
        ):
            self.queue.enqueue(assemble_task(anim_id))

    @staticmethod
    def _kill(proc: BaseProcess) -> None:
        # SIGKILL at once: encoders ignore SIGTERM (service/jobs/preload.py) and have nothing
        # to clean up (their scratch is the supervisor's; their forks die with them)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)


def build_runner(
    settings: Settings,
    store: MetadataStore,
    blobs: BlobStore,
    scratch: Path,
    *,
    role: str = "server",
) -> JobRunner:
    """The job engine `settings` name. API server (`role="server"`): with a queue URL, a
    `QueueClient` (jobs are encoded by `meshwave worker` processes); without one, a local
    supervisor over the SQLite file's queue. `role="worker"` (`meshwave worker`): always a
    supervisor, over the queue URL's broker if set. `scratch`: this process's scratch
    directory (`service.storage.scratch.open_scratch`); jobs work in `scratch/jobs`."""
    from service.jobs.queue import open_queue

    # the embedded queue's table: in the metadata's SQLite file (a data directory from before
    # the queue gets its jobs queued), or its own file when the metadata is elsewhere
    url = settings.database_url
    local = settings.database_path
    if url and url.startswith("sqlite:///"):
        local = Path(url.removeprefix("sqlite://"))
    elif url:
        local = settings.data_dir / "queue.sqlite3"
    if settings.queue_url and role == "server":
        return QueueClient(open_queue(settings.queue_url, local, settings.queue_name,
                                      settings.queue_lease_s))  # fmt: skip
    queue = open_queue(
        settings.queue_url,
        local,
        settings.queue_name,
        settings.queue_lease_s,
        prefetch=settings.workers,
    )
    return LocalProcessRunner(
        store, blobs, settings.workers, settings.job_timeout_s, settings.max_unpacked_bytes,
        settings.worker_memory_bytes, settings.worker_memory_limit_bytes,
        queue=queue, scratch=Path(scratch) / "jobs", lease_s=settings.queue_lease_s,
        max_attempts=settings.max_attempts, share_idle=not settings.queue_url, role=role,
        split=bool(settings.queue_url),
    )  # fmt: skip
