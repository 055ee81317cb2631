"""The job runner: one supervised worker process per job, at most `workers` at a time.

The metadata store is the queue (so queued jobs survive restarts); a supervisor thread claims
queued jobs, starts a process for each, relays its progress to the store, enforces the time
limit and turns a worker that died into a failed job with the reason.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Protocol

from service.jobs.budget import resident_bytes
from service.storage.blobs import BlobStore, LocalBlobStore
from service.storage.keys import animation_prefix, stream_key, upload_prefix
from service.storage.meta import AnimationRecord, MetadataStore

log = logging.getLogger("meshwave.jobs")


class JobRunner(Protocol):
    """What the HTTP layer needs from a job engine."""

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def wake(self) -> None:
        """A job was queued: look for work now."""
        ...

    def cancel(self, anim_id: str) -> None:
        """Stop the job of `anim_id` if it is running (its record is being deleted)."""
        ...

    def usable(self) -> bool: ...


@dataclass
class _Running:
    rec: AnimationRecord
    proc: BaseProcess
    conn: Connection
    out: str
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
    """Runs jobs in local worker processes (forkserver, else spawn)."""

    def __init__(
        self,
        store: MetadataStore,
        blobs: BlobStore,
        workers: int,
        timeout_s: float,
        max_unpacked: int = 4 << 30,
        memory_budget: int | None = None,
        memory_limit: int | None = None,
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
        self.workers = workers
        self.timeout_s = timeout_s
        self._ctx = _context()
        self._running: dict[str, _Running] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = mp.Pipe(duplex=False)
        self._thread: threading.Thread | None = None
        self._cancel: set[str] = set()
        self._fill_due = 0.0

    # -- public interface -------------------------------------------------------------------

    def start(self) -> None:
        log.info(
            "worker memory: jobs estimated above %d MiB are refused, a worker above %d MiB "
            "resident is stopped",
            self.memory_budget >> 20,
            self.memory_limit >> 20,
        )
        self._thread = threading.Thread(target=self._loop, name="meshwave-jobs", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the supervisor and its workers; their jobs stay `running` for `recover`."""
        self._stop.set()
        self.wake()
        if self._thread is not None:
            self._thread.join(timeout=10)
        with self._lock:
            running = list(self._running.values())
            self._running.clear()
        for r in running:
            self._kill(r.proc)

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
        return self._thread is not None and self._thread.is_alive()

    # -- supervisor -------------------------------------------------------------------------

    def _loop(self) -> None:
        if self._ctx.get_start_method() == "forkserver":
            try:  # start it now: it loads (or first compiles) the codec kernels meanwhile
                from multiprocessing import forkserver

                forkserver.ensure_running()
            except Exception:
                log.exception("could not start the worker forkserver early")
        while not self._stop.is_set():
            try:
                self._step()
            except Exception:  # keep supervising whatever happens
                log.exception("job supervisor step failed")
                time.sleep(0.5)

    def _step(self) -> None:
        if time.monotonic() >= self._fill_due:  # claim work when woken, done, or twice a second
            self._fill_due = time.monotonic() + 0.5
            self._fill()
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
        while not self._stop.is_set():
            with self._lock:
                used = sum(r.slots for r in self._running.values())
            if used >= self.workers:
                return
            rec = self.store.claim_next()
            if rec is None:
                return
            try:  # idle workers go to this job if no other waits for one: its segments
                # encode in parallel; the worker gives back what it cannot use once it knows
                # its segments ("slots")
                idle = self.workers - used
                slots = idle if idle > 1 and self.store.count_queued() == 0 else 1
                self._launch(rec, slots)
            except Exception as exc:
                log.exception("could not start a worker for %s", rec.id)
                self.store.fail(rec.id, f"could not start a worker process: {exc}")

    def _launch(self, rec: AnimationRecord, slots: int = 1) -> None:
        from service.jobs.worker import job_main

        # local files only, until the worker fetches its inputs with `blobs.get_file`
        local = self.blobs
        if not isinstance(local, LocalBlobStore):
            raise RuntimeError("the local job runner needs local blob storage")
        frames = [local.local_path(i["key"]) for i in rec.inputs if i["role"] == "frame"]
        mesh = [local.local_path(i["key"]) for i in rec.inputs if i["role"] == "mesh"]
        missing = [p.name for p in frames + mesh if not p.exists()]
        if missing:
            self.store.fail(rec.id, f"the uploaded file {missing[0]} is missing from storage")
            return
        out = local.scratch_dir() / f"{rec.id}-{rec.attempts}.mwv"
        spec = {
            "frames": [str(p) for p in frames],
            "mesh": str(mesh[0]) if mesh else None,
            "params": rec.params,
            "out": str(out),
            "upload_dir": str(local.local_path(upload_prefix(rec.id))),
            "max_unpacked": self.max_unpacked,
            "memory_budget": self.memory_budget,
            "memory_limit": self.memory_limit,
            "jobs": max(1, slots),
        }
        parent, child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(
            target=job_main, args=(child, spec), name=f"meshwave-job-{rec.id}", daemon=True
        )
        proc.start()
        child.close()
        self.store.set_worker(rec.id, proc.pid)
        log.info("job %s started in worker pid %s (attempt %d)", rec.id, proc.pid, rec.attempts)
        with self._lock:
            self._running[rec.id] = _Running(
                rec, proc, parent, str(out), time.monotonic() + self.timeout_s, slots=max(1, slots)
            )

    def _drain(self, r: _Running) -> None:
        try:
            while r.conn.poll():
                msg = r.conn.recv()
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
            targets = [self._running[i] for i in ids if i in self._running]
        for r in targets:
            r.cancelled = True
            self._kill(r.proc)
            self._finish(r)

    def _finish(self, r: _Running) -> None:
        with self._lock:
            if self._running.pop(r.rec.id, None) is None:
                return
        self._fill_due = 0.0  # a worker is free
        r.conn.close()
        anim_id = r.rec.id
        out = Path(r.out)
        try:
            if r.cancelled:
                return
            if r.outcome is not None and r.outcome[0] == "done":
                self.blobs.put_file(stream_key(anim_id), out)
                if self.store.finish(anim_id, r.outcome[1]):
                    self.blobs.delete_prefix(upload_prefix(anim_id))
                    log.info("job %s done (worker peak ~%d MiB)", anim_id, r.peak_rss >> 20)
                else:  # deleted while running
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
            log.info("job %s failed: %s", anim_id, reason)
            if self.store.fail(anim_id, reason):
                self.blobs.delete_prefix(upload_prefix(anim_id))
        finally:
            out.unlink(missing_ok=True)

    @staticmethod
    def _kill(proc: BaseProcess) -> None:
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2)
