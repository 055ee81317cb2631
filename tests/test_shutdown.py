"""Graceful shutdown, with real processes on loopback and real signals.

SIGTERM to the API (`python -m service.server`; sent to its whole process tree, as systemd
does, so its encoders get it too and must not die of it): it stops accepting connections at once,
lets requests in flight finish (a slow upload, a slow streaming download) and running jobs
finish within `MESHWAVE_SHUTDOWN_GRACE_S`, then exits 0; a job still running at the end of
the grace period is stopped and given back to the queue (the next server runs it again).
`meshwave worker` on SIGTERM takes no new message, and either finishes its job within the
grace period or gives it back, so that another worker starts it at once (well before the
30 s lease would lapse). A server killed -9 leaves no encoder running.

Both configurations: the embedded default (SQLite, local files, local workers) and the
scale-out one (PostgreSQL + Redis + S3 on moto, an API and `meshwave worker`s).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import os
import signal
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.pg_helpers import fresh_database
from tests.s3_helpers import S3Server, aws_env, s3_server
from tests.service_helpers import (
    KEY,
    Server,
    grid_animation,
    job_row,
    needs_codec,
    npz_upload,
    server_env,
    start_all,
    stop_all,
    upload,
    wait_gone,
    wait_job,
    wait_running,
)

pytestmark = [
    needs_codec,
    pytest.mark.filterwarnings("ignore:BlockingConnection is deprecated:DeprecationWarning"),
]

MEDIUM = {"kg": 0.5, "levels": 2}
SLOW = {"bpvf": 12, "levels": 3}
"""With `slow_part`: a job of several seconds (a high-rate bpvf search)."""


def medium_part(seed: int = 0) -> tuple[str, bytes]:
    """A job of a second or a few; its decode as PC2 is 2500 x 200 x 12 B = 6 MB."""
    return npz_upload(grid_animation(nx=50, ny=50, frames=200, seed=seed), Path("."))


def slow_part(seed: int = 0) -> tuple[str, bytes]:
    """With SLOW, 6400 vertices x 80 frames: about 7 CPU s (idle), long enough to outlast
    a 1 s grace; half the 10000-vertex input's 14 CPU s, paid again by every job given back."""
    return npz_upload(grid_animation(nx=80, ny=80, frames=80, seed=seed), Path("."))


def small_part(seed: int = 0) -> tuple[str, bytes]:
    return npz_upload(grid_animation(nx=8, ny=8, frames=16, seed=seed), Path("."))


class SlowDownload(threading.Thread):
    """GET `path` over a socket with a small receive buffer, read a little at a time (about
    `seconds` for the whole body): the server's writes wait for this reader."""

    def __init__(self, port: int, path: str, size: int, seconds: float) -> None:
        super().__init__(daemon=True)
        self.port, self.path, self.size = port, path, size
        self.pause = seconds / max(size / 16384, 1)
        self.body = b""
        self.status = 0
        self.started_reading = threading.Event()

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        sock.connect(("127.0.0.1", self.port))
        sock.sendall(f"GET {self.path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                     "Connection: close\r\n\r\n".encode())  # fmt: skip
        data = b""
        while True:
            chunk = sock.recv(16384)
            if not chunk:
                break
            data += chunk
            self.started_reading.set()
            time.sleep(self.pause)
        sock.close()
        head, _, self.body = data.partition(b"\r\n\r\n")
        self.status = int(head.split(b" ", 2)[1]) if head else 0


class SlowUpload(threading.Thread):
    """POST an upload whose body arrives in pieces over about `seconds` (chunked)."""

    def __init__(self, url: str, part: tuple[str, bytes], seconds: float, **fields: Any) -> None:
        super().__init__(daemon=True)
        self.url, self.part, self.seconds, self.fields = url, part, seconds, fields
        self.response: httpx.Response | None = None
        self.error: BaseException | None = None
        self.sending = threading.Event()

    def run(self) -> None:
        try:
            with httpx.Client(base_url=self.url, timeout=60,
                              headers={"Authorization": f"Bearer {KEY}"}) as c:  # fmt: skip
                req = c.build_request(
                    "POST", "/v1/animations",
                    files=[("file", (*self.part, "application/octet-stream"))],
                    data={k: str(v) for k, v in self.fields.items()},
                )  # fmt: skip
                body = req.read()
                pieces = 20
                step = -(-len(body) // pieces)

                def chunks() -> Iterator[bytes]:
                    for i in range(0, len(body), step):
                        yield body[i : i + step]
                        self.sending.set()
                        time.sleep(self.seconds / pieces)

                self.response = c.post("/v1/animations", content=chunks(),
                                       headers={"content-type": req.headers["content-type"]})
        except BaseException as exc:  # reported by the test
            self.error = exc


def sigterm_tree(pid: int) -> int:
    """SIGTERM to `pid` and every process under it (its forkserver, encoders), as systemd's
    control-group stop does (Ctrl-C signals the whole process group alike); the count."""
    from service.jobs.runner import process_tree

    tree = process_tree(pid)
    for p in tree:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGTERM)
    return len(tree)


def refused(port: int) -> bool:
    """True when nothing accepts connections on `port` any more."""
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
    except OSError:
        return True
    return False


CLEAN_EXIT = (0, -signal.SIGTERM)
"""How a process stopped by SIGTERM ends when it stopped cleanly: uvicorn re-raises the
signal once its shutdown is complete (so a supervisor sees the usual death by SIGTERM)."""


def wait_exit(proc: Any, timeout: float) -> float:
    """Wait for `proc` to exit; the seconds it took."""
    t0 = time.monotonic()
    proc.wait(timeout=timeout)
    return time.monotonic() - t0


def test_embedded_sigterm_drains_requests_and_jobs(tmp_path: Path) -> None:
    """SIGTERM to the embedded server while an upload and a download are in flight and a job
    runs: no new connection is accepted, the upload is answered 202, the download arrives
    whole, the job finishes, the server exits 0. With a short grace a longer job is given
    back to the queue and the next server runs it (attempt 2); kill -9 of that server stops
    its encoder at once."""
    data = tmp_path / "data"
    srv = Server(data_dir=data, env=server_env(api_keys=KEY, shutdown_grace_s="60"))
    srv.start(timeout=120)
    assert srv.proc is not None
    try:
        with srv.client() as c:
            big = upload(c, [medium_part()], **MEDIUM).json()["id"]
            assert wait_job(c, big, timeout=120)["status"] == "done"
            path = f"/v1/animations/{big}/decoded?format=pc2"
            whole = c.get(path).content  # decoded once (then a blob, streamed in chunks)
            assert len(whole) > 4 << 20
            job = upload(c, [medium_part(1)], **MEDIUM).json()["id"]
            wait_running(srv, c, job, timeout=60)

            down = SlowDownload(srv.port, path, len(whole), seconds=4)
            up = SlowUpload(srv.url, small_part(2), seconds=3, **MEDIUM)
            down.start()
            up.start()
            assert down.started_reading.wait(30) and up.sending.wait(30)
            t0 = time.monotonic()
            assert sigterm_tree(srv.proc.pid) >= 3  # the server, its forkserver, the encoder
            time.sleep(0.5)
            assert srv.proc.poll() is None and refused(srv.port)  # draining, not accepting
            down.join(60)
            up.join(60)
            wait_exit(srv.proc, 60)
            took = time.monotonic() - t0
        assert srv.proc.returncode in CLEAN_EXIT, srv.log()
        assert down.status == 200 and hashlib.sha256(down.body).digest() == hashlib.sha256(
            whole).digest(), (down.status, len(down.body))  # fmt: skip
        assert up.error is None and up.response is not None, up.error
        assert up.response.status_code == 202, up.response.text
        late = up.response.json()["id"]
        assert job_row(srv, job)["status"] == "done", srv.log()  # finished within the grace
        assert job_row(srv, late)["status"] == "queued"  # taken, not started: the next server's
        assert took < 60
    finally:
        srv.stop()

    # a short grace: the running job is stopped and given back, the next server runs it
    srv = Server(data_dir=data, env=server_env(api_keys=KEY, shutdown_grace_s="1"))
    srv.start(timeout=120)
    assert srv.proc is not None
    try:
        with srv.client() as c:
            assert wait_job(c, late, timeout=120)["status"] == "done"
            slow = upload(c, [slow_part(3)], **SLOW).json()["id"]
            encoder, _ = wait_running(srv, c, slow, min_progress=0.05, timeout=60)
            srv.proc.send_signal(signal.SIGTERM)
            took = wait_exit(srv.proc, 30)
        assert srv.proc.returncode in CLEAN_EXIT, srv.log()
        assert took < 1 + 10, took  # the grace, the encoder's stop, the lifespan's end
        assert wait_gone(encoder, 5)
        assert f"job {slow} given back to the queue" in srv.log()
        assert job_row(srv, slow)["status"] == "running"  # no outcome: it runs again
    finally:
        srv.stop()

    srv = Server(data_dir=data, env=server_env(api_keys=KEY))
    srv.start(timeout=120)
    assert srv.proc is not None
    try:
        with srv.client() as c:
            st = wait_job(c, slow, timeout=180)
            assert st["status"] == "done" and job_row(srv, slow)["attempts"] == 2, st
            # a server that dies (kill -9) takes its encoder with it at once
            doomed = upload(c, [slow_part(4)], **SLOW).json()["id"]
            encoder, _ = wait_running(srv, c, doomed, min_progress=0.05, timeout=60)
            srv.proc.kill()
            srv.proc.wait(10)
            assert wait_gone(encoder, 3), "the encoder outlived its server"
    finally:
        srv.stop()


# -- the scale-out configuration ----------------------------------------------------------------


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    with s3_server(tmp_path_factory.mktemp("moto")) as srv, aws_env(srv):
        yield srv


def pg_row(db: str, anim_id: str) -> dict[str, Any]:
    import psycopg
    from psycopg.rows import dict_row

    with psycopg.connect(db, row_factory=dict_row) as conn:
        row = conn.execute("SELECT * FROM animations WHERE id = %s", (anim_id,)).fetchone()
    return dict(row) if row else {}


def holder_pid(db: str, anim_id: str, timeout: float = 60) -> int:
    """The pid of the `meshwave worker` whose lease runs `anim_id` (waits for one)."""
    deadline = time.monotonic() + timeout
    while True:
        row = pg_row(db, anim_id)
        if row.get("status") == "running" and row.get("lease_holder") and row["progress"] > 0.04:
            return int(row["lease_holder"].rsplit(":", 2)[1])
        assert time.monotonic() < deadline, row
        time.sleep(0.05)


def test_scaleout_sigterm_workers_and_api(tmp_path: Path, s3: S3Server) -> None:
    """PostgreSQL + Redis + S3, one API and two `meshwave worker`s (lease 30 s): SIGTERM to
    the worker running a job with a 1 s grace: it exits, its job is given back and the other
    worker starts it within seconds (attempt 2), one stream stored; an idle worker stops at
    once; a worker with a long grace finishes its job (attempt 1) and takes no new message
    meanwhile; SIGTERM to the API with an upload and a download in flight: both complete."""
    from tests.test_queue_workers import Worker, broker_url, drop_queue, ready_messages

    queue_url = broker_url("redis")
    queue = f"mw-shutdown-{uuid.uuid4().hex[:10]}"
    with fresh_database() as db:
        env = server_env(api_keys=KEY, database_url=db, blob_url=f"s3://{s3.new_bucket()}/d",
                         queue_url=queue_url, queue_name=queue, token_secret="shared-secret-01",
                         queue_lease_s="30", shutdown_grace_s="60")  # fmt: skip
        quick = {**env, "MESHWAVE_SHUTDOWN_GRACE_S": "1"}
        api = Server(data_dir=tmp_path / "api", env=env)
        workers = [Worker(tmp_path / f"w{i}", quick, f"worker{i}") for i in range(2)]
        try:
            start_all(lambda: api.start(timeout=120), *(w.start for w in workers))
            assert api.proc is not None
            with api.client() as c, concurrent.futures.ThreadPoolExecutor(1) as pool:
                # the worker running a job stops: the job goes to the other one at once
                slow = upload(c, [slow_part()], **SLOW).json()["id"]
                pid = holder_pid(db, slow)
                victim = next(w for w in workers if w.pid == pid)
                other = next(w for w in workers if w is not victim)
                assert victim.proc is not None
                sigterm_tree(victim.pid)
                assert wait_exit(victim.proc, 20) < 12 and victim.proc.returncode == 0
                t0 = time.monotonic()
                while f"job {slow} started" not in other.log():
                    assert time.monotonic() - t0 < 10, other.log()  # the lease is 30 s
                    time.sleep(0.05)
                assert f"job {slow} given back to the queue" in victim.log()
                # the next stage's worker starts (loads the codec) while the job runs again;
                # nothing is ready in the queue meanwhile, so it takes no message yet
                patient = Worker(tmp_path / "w2", env, "worker2")
                workers.append(patient)
                starting = pool.submit(patient.start)
                st = wait_job(c, slow, timeout=180)
                assert st["status"] == "done" and pg_row(db, slow)["attempts"] == 2, st
                assert f"job {slow} started" not in patient.log()
                victim.stop()

                # an idle worker stops at once; one with a long grace finishes its job
                assert other.proc is not None
                other.proc.send_signal(signal.SIGTERM)
                assert wait_exit(other.proc, 20) < 10 and other.proc.returncode == 0
                other.stop()
                starting.result()
                job = upload(c, [medium_part(1)], **MEDIUM).json()["id"]
                holder_pid(db, job)
                assert patient.proc is not None
                assert sigterm_tree(patient.pid) >= 3
                time.sleep(0.5)
                waiting = upload(c, [small_part(2)], **MEDIUM).json()["id"]
                wait_exit(patient.proc, 90)
                assert patient.proc.returncode == 0, patient.log()
                row = pg_row(db, job)
                assert row["status"] == "done" and row["attempts"] == 1, patient.log()
                assert pg_row(db, waiting)["status"] == "queued"
                assert ready_messages(queue_url, queue) == 1
                patient.stop()

                # SIGTERM to the API with an upload and a download in flight
                path = f"/v1/animations/{slow}/decoded?format=pc2"
                whole = c.get(path).content
                down = SlowDownload(api.port, path, len(whole), seconds=4)
                up = SlowUpload(api.url, small_part(3), seconds=3, **MEDIUM)
                down.start()
                up.start()
                assert down.started_reading.wait(30) and up.sending.wait(30)
                api.proc.send_signal(signal.SIGTERM)
                time.sleep(0.5)
                assert api.proc.poll() is None and refused(api.port)
                down.join(60)
                up.join(60)
                wait_exit(api.proc, 60)
            assert api.proc.returncode in CLEAN_EXIT, api.log()
            assert down.status == 200 and down.body == whole, (down.status, len(down.body))
            assert up.response is not None and up.response.status_code == 202, up.error
            assert pg_row(db, up.response.json()["id"])["status"] == "queued"
            assert ready_messages(queue_url, queue) == 2
        finally:
            stop_all(api.stop, *(w.stop for w in workers))
            drop_queue(queue_url, queue)


def test_worker_sigterm_gives_back_on_rabbitmq(tmp_path: Path, s3: S3Server) -> None:
    """The same release over RabbitMQ (PostgreSQL + S3 as above): a SIGTERM'd worker's
    message goes back when its connection closes, and the other worker starts the job within
    seconds, not after the 30 s lease (attempt 2, done)."""
    from tests.test_queue_workers import Worker, broker_url, drop_queue

    queue_url = broker_url("amqp")
    queue = f"mw-shutdown-{uuid.uuid4().hex[:10]}"
    with fresh_database() as db:
        env = server_env(api_keys=KEY, database_url=db, blob_url=f"s3://{s3.new_bucket()}/d",
                         queue_url=queue_url, queue_name=queue, token_secret="shared-secret-01",
                         queue_lease_s="30", shutdown_grace_s="1")  # fmt: skip
        api = Server(data_dir=tmp_path / "api", env=env)
        workers = [Worker(tmp_path / f"w{i}", env, f"worker{i}") for i in range(2)]
        try:
            start_all(lambda: api.start(timeout=120), *(w.start for w in workers))
            with api.client() as c:
                slow = upload(c, [slow_part(5)], **SLOW).json()["id"]
                pid = holder_pid(db, slow)
                victim = next(w for w in workers if w.pid == pid)
                other = next(w for w in workers if w is not victim)
                assert victim.proc is not None
                sigterm_tree(victim.pid)
                assert wait_exit(victim.proc, 20) < 12 and victim.proc.returncode == 0
                t0 = time.monotonic()
                while f"job {slow} started" not in other.log():
                    assert time.monotonic() - t0 < 10, other.log()  # the lease is 30 s
                    time.sleep(0.05)
                st = wait_job(c, slow, timeout=180)
                assert st["status"] == "done" and pg_row(db, slow)["attempts"] == 2, st
        finally:
            stop_all(api.stop, *(w.stop for w in workers))
            drop_queue(queue_url, queue)
