"""Jobs through a real task queue (Dramatiq over Redis and over RabbitMQ): an API process
that only enqueues and two `meshwave worker` processes, all on loopback, sharing the data
directory's SQLite metadata and blobs. Faults: a worker killed -9 mid-job (the other
finishes it), a worker stalled past its lease (taken over; it stores nothing when it
resumes), a message delivered twice (one encode, one stream), attempts bounded, the time
limit. Each test uses its own queue name (RabbitMQ queue, Redis key prefix), removed after.

Without a reachable server the tests skip with the reason (they fail when CI=true)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service_helpers import (
    REPO,
    Server,
    grid_animation,
    job_row,
    needs_codec,
    npz_upload,
    obj_frames,
    server_env,
    start_all,
    stop_all,
    upload,
    wait_gone,
    wait_job,
)

pytestmark = [
    needs_codec,
    pytest.mark.filterwarnings("ignore:BlockingConnection is deprecated:DeprecationWarning"),
]

BROKERS = {
    "redis": ("127.0.0.1", 6379, "redis://127.0.0.1:6379/0"),
    "amqp": ("127.0.0.1", 5672, "amqp://guest:guest@127.0.0.1:5672/%2F"),
}
LEASE_S = 3.0
SLOW_JOB = {"bpvf": 12, "levels": 3}
"""A job of several seconds on the `slow` input (a high-rate bpvf search)."""


def broker_url(kind: str) -> str:
    """The URL of the broker `kind`; skips (fails under CI=true) when it is not reachable."""
    host, port, url = BROKERS[kind]
    try:
        socket.create_connection((host, port), timeout=2).close()
    except OSError as exc:
        why = f"{kind} server not reachable at {host}:{port} ({exc})"
        if os.environ.get("CI") == "true":
            pytest.fail(why + "; CI must run it")
        pytest.skip(why)
    return url


def drop_queue(url: str, name: str) -> None:
    """Remove everything queue `name` left on the broker."""
    if url.startswith("redis"):
        import redis

        client = redis.Redis.from_url(url)
        keys = list(client.scan_iter(f"{name}:*"))
        if keys:
            client.delete(*keys)
        client.close()
    else:
        import pika

        conn = pika.BlockingConnection(pika.URLParameters(url))
        ch = conn.channel()
        for q in (name, f"{name}.DQ", f"{name}.XQ"):
            ch.queue_delete(q)
        conn.close()


def ready_messages(url: str, name: str) -> int:
    """Messages waiting in queue `name` (not delivered to any worker)."""
    if url.startswith("redis"):
        import redis

        client = redis.Redis.from_url(url)
        try:
            return int(client.llen(f"{name}:{name}"))
        finally:
            client.close()
    import pika

    conn = pika.BlockingConnection(pika.URLParameters(url))
    try:
        return int(conn.channel().queue_declare(name, passive=True).method.message_count)
    finally:
        conn.close()


@dataclass
class Worker:
    """A `meshwave worker` process we started."""

    data_dir: Path
    env: dict[str, str]
    name: str
    proc: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None
    _log: Any = field(default=None, repr=False)

    def start(self, slots: int = 1, timeout: float = 60.0) -> None:
        self.log_path = self.data_dir.parent / f"{self.name}.log"
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        cmd = [sys.executable, "-m", "service.cli", "worker", "--data-dir", str(self.data_dir),
               "--workers", str(slots)]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=self.env, stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + timeout
        while "meshwave worker:" not in self.log():
            assert self.proc.poll() is None, self.log()
            assert time.monotonic() < deadline, self.log()
            time.sleep(0.05)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log is not None:
            self._log.close()
            self._log = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""


@dataclass
class Cluster:
    url: str
    queue: str
    api: Server
    workers: list[Worker]

    def holder_pid(self, anim_id: str) -> int | None:
        holder = job_row(self.api, anim_id).get("lease_holder")
        return int(holder.rsplit(":", 2)[1]) if holder else None

    def worker_of(self, anim_id: str) -> Worker:
        pid = self.holder_pid(anim_id)
        return next(w for w in self.workers if w.pid == pid)

    def logs(self) -> str:
        return "\n".join(w.log() for w in self.workers)


@contextlib.contextmanager
def cluster(tmp: Path, kind: str, workers: int = 2, **settings: str) -> Iterator[Cluster]:
    url = broker_url(kind)
    name = f"mw-test-{uuid.uuid4().hex[:10]}"
    env = server_env(api_keys="service-test-key-0001", queue_url=url, queue_name=name,
                     queue_lease_s=str(LEASE_S), **settings)  # fmt: skip
    api = Server(data_dir=tmp / "data", env=env, workers=1)
    pool = [Worker(tmp / "data", env, f"worker{i}") for i in range(workers)]
    try:
        start_all(api.start, *(w.start for w in pool))  # their codec loads in parallel
        yield Cluster(url, name, api, pool)
    finally:
        stop_all(api.stop, *(w.stop for w in pool))
        drop_queue(url, name)


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, bytes]:
    """An npz that takes several seconds to encode with SLOW_JOB (10000 vertices x 80)."""
    return npz_upload(grid_animation(nx=100, ny=100, frames=80, seed=6),
                      tmp_path_factory.mktemp("slow"))  # fmt: skip


@pytest.fixture(scope="module")
def medium(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, bytes]:
    """An npz of about 2 CPU s with SLOW_JOB (2500 vertices x 80), for a job killed as soon
    as it runs and then encoded whole again."""
    return npz_upload(grid_animation(nx=50, ny=50, frames=80, seed=6),
                      tmp_path_factory.mktemp("medium"))  # fmt: skip


def stored_once(c: Cluster, client: httpx.Client, anim_id: str) -> dict[str, Any]:
    """The job is done with one stream stored, the one its record describes and the API
    serves; nothing else is left of it (upload, scratch files)."""
    st = wait_job(client, anim_id, timeout=120)
    assert st["status"] == "done", (st, c.logs())
    root = c.api.data_dir / "blobs" / "animations" / anim_id
    assert sorted(p.name for p in root.rglob("*") if p.is_file()) == ["stream.mwv"]
    data = (root / "stream.mwv").read_bytes()
    result = json.loads(job_row(c.api, anim_id)["result"])
    assert hashlib.sha256(data).hexdigest() == result["sha256"]
    assert client.get(f"/v1/animations/{anim_id}/bitstream").content == data
    deadline = time.monotonic() + 10
    while (
        left := [  # the job's scratch files, in live processes' scratch directories
            p
            for p in (c.api.data_dir / "tmp").glob(f"p*/jobs/{anim_id}-*")
            if Path(f"/proc/{p.parent.parent.name[1:].split('-')[0]}").exists()
        ]
    ):
        assert time.monotonic() < deadline, left
        time.sleep(0.1)
    return st


def wait_holder(c: Cluster, client: httpx.Client, anim_id: str, min_progress: float = 0.05,
                timeout: float = 60.0) -> Worker:  # fmt: skip
    """The worker running `anim_id` once its progress reached `min_progress`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = client.get(f"/v1/animations/{anim_id}").json()
        assert st["status"] in ("queued", "running"), st
        if st["status"] == "running" and st["progress"] >= min_progress:
            pid = c.holder_pid(anim_id)
            if pid is not None:
                return c.worker_of(anim_id)
        time.sleep(0.05)
    raise TimeoutError(f"job {anim_id} not running after {timeout} s:\n{c.logs()}")


@pytest.mark.parametrize("kind", ["redis", "amqp"])
def test_workers_encode_the_api_only_enqueues(
    tmp_path: Path, kind: str, medium: tuple[str, bytes]
) -> None:
    """Jobs uploaded to the API are encoded by the two workers (both take part), never by
    the API process; a worker killed -9 mid-job: the other finishes it (attempt 2), one
    stream stored; a duplicate message of a job: encoded once."""
    from service.jobs.queue import DramatiqQueue

    with cluster(tmp_path, kind) as c:
        with c.api.client() as client:
            ids = [
                upload(
                    client,
                    obj_frames(grid_animation(nx=10, ny=12, frames=20, seed=s)),
                    kg=0.5,
                    levels=3,
                ).json()["id"]  # fmt: skip
                for s in range(4)
            ]
            holders = set()
            for aid in ids:
                stored_once(c, client, aid)
                row = job_row(c.api, aid)
                assert row["attempts"] == 1
                holders.add(int(row["lease_holder"].rsplit(":", 2)[1]))
            assert holders <= {w.pid for w in c.workers} and c.api.proc is not None
            assert c.api.proc.pid not in holders
            assert "job " not in c.api.log() or "started in worker" not in c.api.log()

            # kill -9 of the worker running a job: the other worker runs it again (a job of
            # about 2 CPU s: killed as soon as it runs, then encoded whole by the survivor)
            aid = upload(client, [medium], **SLOW_JOB).json()["id"]
            victim = wait_holder(c, client, aid)
            child = job_row(c.api, aid)["worker_pid"]
            victim.proc.kill()  # type: ignore[union-attr]
            victim.proc.wait(timeout=10)  # type: ignore[union-attr]
            assert wait_gone(int(child)), "the killed worker's encoder kept running"
            st = stored_once(c, client, aid)
            row = job_row(c.api, aid)
            assert row["attempts"] == 2 and c.holder_pid(aid) != victim.pid, (row, c.logs())
            survivor = next(w for w in c.workers if w is not victim)
            assert "re-queued after its worker stopped" in survivor.log()
            assert st["kg"] is not None
            victim.stop()
            victim.start()

            # a message delivered twice: one encode, one stream
            aid = upload(client, obj_frames(grid_animation(nx=15, ny=15, frames=30, seed=9)),
                         bpvf=6, levels=3).json()["id"]  # fmt: skip
            q = DramatiqQueue(c.url, c.queue, LEASE_S)
            try:
                q.enqueue(aid)
            finally:
                q.close()
            stored_once(c, client, aid)
            deadline = time.monotonic() + 20
            while f"job {aid}: nothing to do for message" not in c.logs():
                assert time.monotonic() < deadline, c.logs()
                time.sleep(0.1)
            assert job_row(c.api, aid)["attempts"] == 1
            assert ready_messages(c.url, c.queue) == 0
        assert "Traceback" not in c.logs()


@pytest.mark.parametrize("kind", ["redis", "amqp"])
def test_stalled_worker_loses_its_job(tmp_path: Path, kind: str, medium: tuple[str, bytes]) -> None:
    """A worker stopped (SIGSTOP) past its lease: the queue delivers its job to the other
    worker, which finishes it; resumed, the stalled one finds its lease taken and stores
    nothing (one stream). (The job is stalled as soon as it runs, then encoded whole by the
    other worker: the medium input, not the slow one.)"""
    with cluster(tmp_path, kind) as c:
        with c.api.client() as client:
            aid = upload(client, [medium], **SLOW_JOB).json()["id"]
            stalled = wait_holder(c, client, aid)
            os.kill(stalled.pid, signal.SIGSTOP)
            try:
                deadline = time.monotonic() + 60
                while c.holder_pid(aid) == stalled.pid:
                    assert time.monotonic() < deadline, c.logs()
                    time.sleep(0.1)
            finally:
                os.kill(stalled.pid, signal.SIGCONT)
            stored_once(c, client, aid)
            deadline = time.monotonic() + 20
            while "taken over" not in stalled.log() and "nothing stored" not in stalled.log():
                assert time.monotonic() < deadline, stalled.log()
                time.sleep(0.1)
            assert job_row(c.api, aid)["attempts"] == 2


def test_attempts_bounded_and_time_limit(tmp_path: Path, slow: tuple[str, bytes]) -> None:
    """MAX_ATTEMPTS=1: a job whose worker was killed is failed with the reason when it is
    delivered again; JOB_TIMEOUT_S: a job over it is stopped and failed."""
    with cluster(tmp_path, "redis", workers=1, max_attempts="1", job_timeout_s="4") as c:
        with c.api.client() as client:
            aid = upload(client, [slow], **SLOW_JOB).json()["id"]
            st = wait_job(client, aid, timeout=60)
            assert st["status"] == "failed" and "time limit of 4 s" in st["error"], st

            aid = upload(client, [slow], **SLOW_JOB).json()["id"]
            w = wait_holder(c, client, aid)
            w.proc.kill()  # type: ignore[union-attr]
            w.proc.wait(timeout=10)  # type: ignore[union-attr]
            w.stop()
            w.start()
            st = wait_job(client, aid, timeout=60)
            assert st["status"] == "failed", st
            assert "worker stopped while this job was running, 1 time(s)" in st["error"], st
            assert not (c.api.data_dir / "blobs/animations" / aid / "upload").exists()


@contextlib.contextmanager
def private_redis(tmp: Path) -> Iterator[tuple[str, Any]]:
    """A Redis server of this test (AOF on, fsync always) on a free loopback port, that the
    test may stop and start again (the machine's shared Redis must not be restarted):
    yields (url, restart function)."""
    import shutil

    from tests.service_helpers import free_port

    exe = shutil.which("redis-server")
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail("redis-server is not installed; CI must have it")
        pytest.skip("redis-server is not installed")
    port = free_port()
    data = tmp / "redis"
    data.mkdir()
    cmd = [exe, "--port", str(port), "--bind", "127.0.0.1", "--dir", str(data), "--save", "",
           "--appendonly", "yes", "--appendfsync", "always"]  # fmt: skip
    log = open(tmp / "redis.log", "ab")  # noqa: SIM115 - closed below
    procs: list[subprocess.Popen[bytes]] = []

    def start() -> None:
        procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return
            except OSError:
                assert time.monotonic() < deadline, (tmp / "redis.log").read_text()
                time.sleep(0.05)

    def stop() -> None:
        procs[-1].terminate()  # Redis flushes its append-only file on SIGTERM
        procs[-1].wait(timeout=10)

    start()
    try:
        yield f"redis://127.0.0.1:{port}/0", (start, stop)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
        log.close()


def test_redis_restarted_while_jobs_wait(tmp_path: Path, slow: tuple[str, bytes]) -> None:
    """Redis stopped and started again while one job runs and two wait in its queue: the
    waiting ones still run, the running one is acknowledged after the restart, an upload
    during the outage is refused with 503 and leaves nothing, one after it is encoded."""
    with private_redis(tmp_path) as (url, (start, stop)):
        name = f"mw-test-{uuid.uuid4().hex[:10]}"
        env = server_env(api_keys="service-test-key-0001", queue_url=url, queue_name=name,
                         queue_lease_s=str(LEASE_S))  # fmt: skip
        api = Server(data_dir=tmp_path / "data", env=env, workers=1)
        worker = Worker(tmp_path / "data", env, "worker0")
        try:
            start_all(api.start, worker.start)
            c = Cluster(url, name, api, [worker])
            with api.client() as client:
                running = upload(client, [slow], **SLOW_JOB).json()["id"]
                wait_holder(c, client, running)
                waiting = [
                    upload(
                        client, obj_frames(grid_animation(nx=8, ny=9, frames=12, seed=s)), levels=2
                    ).json()["id"]  # fmt: skip
                    for s in (1, 2)
                ]
                assert ready_messages(url, name) == 2
                stop()
                refused = upload(client, obj_frames(grid_animation(nx=3, ny=3, frames=2)))
                assert refused.status_code == 503, refused.text
                assert refused.headers["content-type"].startswith("application/problem+json")
                assert client.get("/readyz").status_code == 503
                time.sleep(LEASE_S)  # longer than the lease: the worker's heartbeat lapses too
                start()
                after = upload(client, obj_frames(grid_animation(nx=7, ny=7, frames=10)),
                               levels=2).json()["id"]  # fmt: skip
                for aid in (running, *waiting, after):
                    stored_once(c, client, aid)
                    assert job_row(api, aid)["attempts"] == 1, c.logs()
                listed = client.get("/v1/animations", params={"limit": 10}).json()
                assert listed["count"] == 4  # the refused upload left no record
                deadline = time.monotonic() + 10
                while ready_messages(url, name):
                    assert time.monotonic() < deadline
                    time.sleep(0.1)
                assert "connected again" in worker.log()
        finally:
            api.stop()
            worker.stop()


def test_delete_stops_the_job_on_its_worker(tmp_path: Path, slow: tuple[str, bytes]) -> None:
    """DELETE on the API while a worker process elsewhere runs the job: the worker finds its
    lease gone at its next renewal, stops the encoder and stores nothing."""
    with cluster(tmp_path, "redis", workers=1) as c:
        with c.api.client() as client:
            aid = upload(client, [slow], **SLOW_JOB).json()["id"]
            w = wait_holder(c, client, aid)
            encoder = int(job_row(c.api, aid)["worker_pid"])
            assert client.delete(f"/v1/animations/{aid}").status_code == 204
            assert wait_gone(encoder, timeout=15), w.log()
            assert "deleted or taken over" in w.log()
            time.sleep(1.0)
            assert not (c.api.data_dir / "blobs" / "animations" / aid).exists()
            assert client.get(f"/v1/animations/{aid}").status_code == 404
            after = upload(client, obj_frames(grid_animation(nx=6, ny=6, frames=8)), levels=2)
            stored_once(c, client, after.json()["id"])
