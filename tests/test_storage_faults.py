"""Storage faults against real servers on loopback, in both configurations.

The embedded default (SQLite, local files, local worker processes): its data directory on a
small tmpfs of its own, mounted by the test (we run as root; CI's `.ci/run` too), so that a
full disk is a real ENOSPC from the kernel for every writer (the server's uploads, the
encoder's stream, SQLite), and a read-only data directory is a real EROFS (a read-only bind
mount over it; files the server already holds open stay writable, as after a remount of a
busy filesystem, new files and renames are refused). RLIMIT_FSIZE would only give EFBIG to
one process, not a full disk. Without `mount` (no CAP_SYS_ADMIN) these tests skip, saying so.

The scale-out configuration (PostgreSQL + Redis + S3 on moto's standalone server, as
tests/test_s3_scaleout.py): the object store made unreachable by cutting a TCP relay between
the service and moto (as the PostgreSQL outage test does), and the API's and the worker's
scratch space on the small tmpfs.

Each fault: a clear 507 (full) / 503 (read-only, object store down) problem+json with
Retry-After, or the job `failed` with the reason; nothing of it visible (no record, blob or
scratch file); the same processes work again once the fault is gone (no restart).
"""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.pg_helpers import TcpProxy, fresh_database
from tests.s3_helpers import S3Server, aws_env, s3_server
from tests.service_helpers import (
    KEY,
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    server_env,
    start_all,
    stop_all,
    temp_files,
    upload,
    wait_gone,
    wait_job,
    wait_running,
)

pytestmark = needs_codec

FS_BYTES = 16 << 20
"""Size of the test's own filesystem (tmpfs)."""
JOB = {"kg": 0.5, "levels": 2}


def _mount(*args: str) -> None:
    subprocess.run(["mount", *args], check=True, capture_output=True, text=True)


@contextlib.contextmanager
def small_fs(where: Path, size: int = FS_BYTES) -> Iterator[Path]:
    """A tmpfs of `size` bytes mounted at `where` (skips when mounting is not allowed here);
    unmounted (lazily, so a process still holding a file there cannot block it) after."""
    where.mkdir(parents=True, exist_ok=True)
    try:
        _mount("-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(where))
    except (OSError, subprocess.CalledProcessError) as exc:
        why = getattr(exc, "stderr", "") or str(exc)
        pytest.skip(f"cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN): {why.strip()}")
    try:
        yield where
    finally:
        with contextlib.suppress(subprocess.CalledProcessError):
            while True:  # the read-only bind mounts over it, then the tmpfs
                subprocess.run(["umount", "-l", str(where)], check=True, capture_output=True)


def fill(fs: Path) -> Path:
    """Fill filesystem `fs` to its last page with one file (returned; remove it to free)."""
    filler = fs / f"filler-{uuid.uuid4().hex[:6]}"
    with open(filler, "wb", buffering=0) as fh:
        for chunk in (1 << 20, 4096, 512, 1):
            block = b"\0" * chunk
            with contextlib.suppress(OSError):
                while True:
                    fh.write(block)
    assert os.statvfs(fs).f_bavail == 0
    return filler


@contextlib.contextmanager
def disk_full(fs: Path) -> Iterator[None]:
    filler = fill(fs)
    try:
        yield
    finally:
        filler.unlink()


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[None]:
    """`path` read-only (a read-only bind mount over it) until the block exits."""
    _mount("--bind", str(path), str(path))
    try:
        _mount("-o", "remount,bind,ro", str(path))
        with pytest.raises(OSError) as info:
            (path / "probe").write_bytes(b"x")
        assert info.value.errno == errno.EROFS
        yield
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True, capture_output=True)


def assert_refused(r: httpx.Response, status: int, words: str) -> None:
    """A storage refusal: `status`, problem+json naming the cause, Retry-After."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    assert words in r.json()["detail"], r.json()
    assert int(r.headers["retry-after"]) > 0


def chunked_upload(client: httpx.Client, part: tuple[str, bytes], **fields: Any) -> httpx.Response:
    """An upload sent chunked (no Content-Length: the server cannot refuse it up front)."""
    req = client.build_request(
        "POST", "/v1/animations", files=[("file", (*part, "application/octet-stream"))],
        data={k: str(v) for k, v in fields.items()},
    )  # fmt: skip
    body = req.read()
    ctype = req.headers["content-type"]
    chunks = (body[i : i + 4096] for i in range(0, len(body), 4096))
    return client.post("/v1/animations", content=chunks, headers={"content-type": ctype})


def small_job(seed: int = 0) -> tuple[str, bytes]:
    return npz_upload(grid_animation(nx=8, ny=8, frames=16, seed=seed), Path("."))


def long_job(seed: int = 0) -> tuple[str, bytes]:
    """A job of a few seconds (so that a fault can be made while it runs)."""
    return npz_upload(grid_animation(nx=60, ny=60, frames=64, seed=seed), Path("."))


def wait_status(client: httpx.Client, anim_id: str, status: str, timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while (st := client.get(f"/v1/animations/{anim_id}").json())["status"] != status:
        assert st["status"] in ("queued", "running", status), st
        assert time.monotonic() < deadline, st
        time.sleep(0.05)


def wait_log(srv: Server, words: str, timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while words not in srv.log():
        assert time.monotonic() < deadline, srv.log()[-3000:]
        time.sleep(0.1)


def animation_dirs(srv: Server) -> list[str]:
    root = srv.data_dir / "blobs" / "animations"
    return sorted(p.name for p in root.iterdir()) if root.is_dir() else []


def test_embedded_disk_full_and_read_only(tmp_path: Path) -> None:
    """The embedded server with its whole data directory on a small filesystem: uploads
    refused while the disk is full (507) or read-only (503), nothing kept; a job that meets
    a full or read-only disk fails with the reason, nothing of its stream kept; the same
    server takes uploads and encodes them again once space is back."""
    with small_fs(tmp_path / "data") as fs:  # (the server's log beside it, not on it)
        srv = Server(data_dir=fs, env=server_env(api_keys=KEY, min_free_bytes="0",
                                                         queue_lease_s="3"))  # fmt: skip
        srv.start(timeout=120)
        try:
            with srv.client() as c:
                done = upload(c, [small_job()], **JOB).json()["id"]
                assert wait_job(c, done)["status"] == "done"
                count = c.get("/v1/animations").json()["count"]

                # upload onto a full disk: 507, nothing kept
                with disk_full(fs):
                    r = upload(c, [small_job(1)], **JOB)  # its length is known: refused at once
                    assert_refused(r, 507, "no room for an upload of")
                    r = chunked_upload(c, small_job(1), **JOB)  # no length: ENOSPC mid-body
                    assert_refused(r, 507, "storage is full")
                    assert c.get("/v1/animations").json()["count"] == count
                    assert animation_dirs(srv) == [done]
                    assert temp_files(srv) == []
                    # reads of a finished animation go on
                    assert c.get(f"/v1/animations/{done}/bitstream").status_code == 200
                # read-only data directory: 503, nothing kept
                with read_only(srv.data_dir):
                    r = upload(c, [small_job(2)], **JOB)
                    assert_refused(r, 503, "read-only")
                    r = chunked_upload(c, small_job(2), **JOB)
                    assert_refused(r, 503, "read-only")
                    assert c.get("/readyz").json()["storage"] is False
                    assert c.get(f"/v1/animations/{done}/bitstream").status_code == 200
                assert c.get("/v1/animations").json()["count"] == count
                assert animation_dirs(srv) == [done]

                # a job meeting a full disk (the SQLite file too): while it is full nothing
                # can be recorded; once space is back the job is failed with the reason, or
                # (if even that could not be written) given back to the queue and run again
                aid = upload(c, [long_job(3)], **JOB).json()["id"]
                encoder, _ = wait_running(srv, c, aid)
                with disk_full(fs):  # until the encoder has met it (or finished before)
                    assert wait_gone(encoder, timeout=120)
                st = wait_job(c, aid, timeout=120)
                if st["status"] == "failed":
                    assert "storage is full" in st["error"], st
                    assert not (fs / "blobs/animations" / aid / "stream.mwv").exists()
                else:
                    assert st["status"] == "done", st
                    whole = c.get(f"/v1/animations/{aid}/bitstream")
                    assert len(whole.content) == st["bytes"]
                # a job meeting a read-only data directory: the same
                aid = upload(c, [long_job(4)], **JOB).json()["id"]
                wait_status(c, aid, "running")
                with read_only(srv.data_dir):
                    st = wait_job(c, aid, timeout=120)
                assert st["status"] == "failed" and "read-only" in st["error"], st
                assert not (srv.data_dir / "blobs/animations" / aid / "stream.mwv").exists()

                # space back: the same server takes uploads and encodes them
                r = upload(c, [small_job(5)], **JOB)
                assert r.status_code == 202, r.text
                assert wait_job(c, r.json()["id"])["status"] == "done"
            log = srv.log()
            assert "Traceback" not in log, log
        finally:
            srv.stop()


# -- the scale-out configuration ----------------------------------------------------------------


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    with s3_server(tmp_path_factory.mktemp("moto")) as srv, aws_env(srv):
        yield srv


def s3_keys(s3: S3Server, bucket: str, prefix: str) -> list[str]:
    """The object names under `prefix` in `bucket` (read from moto directly)."""
    import boto3

    client = boto3.session.Session().client("s3", endpoint_url=s3.endpoint)
    pages = client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
    return sorted(o["Key"] for page in pages for o in page.get("Contents", []))


def test_scaleout_object_store_down_and_scratch_full(tmp_path: Path, s3: S3Server) -> None:
    """An API and a `meshwave worker` on PostgreSQL + Redis + S3 (moto behind a TCP relay),
    their scratch space on a small filesystem: the object store unreachable during an upload
    (503, no record) and during a job (failed with the reason, no stream object); the API's
    scratch full during an upload (507) and the worker's during a job (failed with the
    reason); the same processes work again once the fault is gone."""
    from tests.test_queue_workers import Worker, broker_url, drop_queue

    queue_url = broker_url("redis")
    queue = f"mw-faults-{uuid.uuid4().hex[:10]}"
    bucket = s3.new_bucket()
    relay = TcpProxy("127.0.0.1", int(s3.endpoint.rsplit(":", 1)[1]))
    with small_fs(tmp_path / "scratch") as fs, fresh_database() as db:
        base = dict(api_keys=KEY, database_url=db, blob_url=f"s3://{bucket}/deploy",
                    queue_url=queue_url, queue_name=queue, token_secret="shared-secret-0001",
                    min_free_bytes="0")  # fmt: skip
        env = {**server_env(scratch_dir=str(fs / "api"), **base),
               "AWS_ENDPOINT_URL": f"http://{relay.url_host}"}  # fmt: skip
        api = Server(data_dir=tmp_path / "api", env=env)
        worker = Worker(tmp_path / "worker", {**env, "MESHWAVE_SCRATCH_DIR": str(fs / "worker")},
                        "worker0")  # fmt: skip
        try:
            start_all(lambda: api.start(timeout=120), worker.start)
            with api.client() as c:
                first = upload(c, [small_job()], **JOB).json()["id"]
                assert wait_job(c, first, timeout=120)["status"] == "done", worker.log()

                # the object store unreachable during an upload: 503, no record, no object
                relay.cut()
                r = upload(c, [small_job(1)], **JOB)
                assert_refused(r, 503, "object store is unavailable")
                assert c.get("/readyz").json()["storage"] is False
                relay.restore()
                assert c.get("/v1/animations").json()["count"] == 1

                # the API's scratch full during an upload: 507, no record
                with disk_full(fs):
                    assert_refused(upload(c, [small_job(2)], **JOB), 507, "no room")
                    assert_refused(chunked_upload(c, small_job(2), **JOB), 507, "storage is full")
                assert c.get("/v1/animations").json()["count"] == 1
                assert [k for k in s3_keys(s3, bucket, "deploy/") if first not in k] == []

                # the object store unreachable when a job's stream is stored: failed, the reason
                aid = upload(c, [long_job(3)], **JOB).json()["id"]
                wait_status(c, aid, "running")
                relay.cut()
                try:
                    st = wait_job(c, aid, timeout=120)
                finally:
                    relay.restore()
                assert st["status"] == "failed", st
                assert "object store is unavailable" in st["error"], st
                assert not any(k.endswith("stream.mwv") for k in s3_keys(s3, bucket,
                               f"deploy/animations/{aid}/"))  # fmt: skip

                # the worker's scratch full during a job: failed, the reason
                aid = upload(c, [long_job(4)], **JOB).json()["id"]
                wait_status(c, aid, "running")
                with disk_full(fs):
                    st = wait_job(c, aid, timeout=120)
                assert st["status"] == "failed" and "storage is full" in st["error"], st
                assert not any(k.endswith("stream.mwv") for k in s3_keys(s3, bucket,
                               f"deploy/animations/{aid}/"))  # fmt: skip

                # everything back: the same processes take and encode uploads
                r = upload(c, [small_job(5)], **JOB)
                assert r.status_code == 202, r.text
                assert wait_job(c, r.json()["id"], timeout=120)["status"] == "done"
            assert "Traceback" not in api.log(), api.log()
        finally:
            stop_all(api.stop, worker.stop)
            relay.close()
            drop_queue(queue_url, queue)
