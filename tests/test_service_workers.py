"""Worker processes: a killed worker fails its job with the reason, the time limit stops a
job, per-key job limits; the service keeps serving what it stored before."""

from __future__ import annotations

import hashlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service_helpers import (
    Server,
    grid_animation,
    job_row,
    needs_codec,
    npz_upload,
    obj_frames,
    pid_alive,
    running_server,
    temp_files,
    upload,
    wait_gone,
    wait_job,
    wait_running,
)

pytestmark = needs_codec
LIMIT_S = 6.0  # far above the small jobs (< 1 s), far below the slow one (~17 s unloaded)

SLOW_JOB = {"bpvf": 12, "levels": 3}
"""Parameters that make the `slow` upload a long job: a high-rate bpvf search on 3.6 M
vertex-frames (its kg=0.5 encode takes under 2 s since the codec's compiled kernels)."""


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(
        tmp_path_factory.mktemp("workers") / "data",
        workers=1,
        api_keys="service-test-key-0001",
        job_timeout_s=str(LIMIT_S),
        key_max_concurrent_jobs="1",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client() as c:
        yield c


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, bytes]:
    """An animation that takes many seconds to encode with SLOW_JOB (22500 vertices x 160
    frames)."""
    return npz_upload(grid_animation(nx=150, ny=150, frames=160, seed=1),
                      tmp_path_factory.mktemp("slow"))  # fmt: skip


@pytest.fixture(scope="module")
def baseline(client: httpx.Client) -> dict[str, Any]:
    r = upload(client, obj_frames(grid_animation(seed=2)), kg=1.0, levels=2)
    st = wait_job(client, r.json()["id"])
    assert st["status"] == "done", st
    data = client.get(f"/v1/animations/{st['id']}/bitstream").content
    return {"id": st["id"], "sha": hashlib.sha256(data).hexdigest()}


def _unharmed(client: httpx.Client, baseline: dict[str, Any]) -> None:
    data = client.get(f"/v1/animations/{baseline['id']}/bitstream").content
    assert hashlib.sha256(data).hexdigest() == baseline["sha"]
    assert client.get("/readyz").json()["status"] == "ready"


def test_killed_worker_fails_job_and_service_goes_on(
    srv: Server, client: httpx.Client, baseline: dict[str, Any], slow: tuple[str, bytes]
) -> None:
    r = upload(client, [slow], **SLOW_JOB)
    assert r.status_code == 202, r.text
    aid = r.json()["id"]
    pid, progress = wait_running(srv, client, aid, min_progress=0.05)
    assert 0.05 <= progress < 1.0  # the worker reports progress mid-job
    # per-key limit: one queued or running job at a time
    busy = upload(client, obj_frames(grid_animation(nx=3, ny=3, frames=2)))
    assert busy.status_code == 429 and "limit 1" in busy.json()["detail"]
    # a malformed upload gets its own 4xx, not the 429 of a busy queue
    bad = upload(client, obj_frames(grid_animation(nx=3, ny=3, frames=2)), scheme="3,1")
    assert bad.status_code == 422 and "scheme" in bad.json()["detail"], bad.text
    os.kill(pid, signal.SIGKILL)
    st = wait_job(client, aid)
    assert st["status"] == "failed" and "killed by SIGKILL" in st["error"], st
    assert wait_gone(pid)
    _unharmed(client, baseline)
    after = upload(client, obj_frames(grid_animation(nx=5, ny=6, frames=8)), levels=2)
    assert wait_job(client, after.json()["id"])["status"] == "done"
    assert "Traceback" not in srv.log()


def test_time_limit_stops_the_job(
    srv: Server, client: httpx.Client, baseline: dict[str, Any], slow: tuple[str, bytes]
) -> None:
    r = upload(client, [slow], **SLOW_JOB)
    aid = r.json()["id"]
    pid, _ = wait_running(srv, client, aid)
    st = wait_job(client, aid, timeout=30)
    assert st["status"] == "failed" and f"time limit of {LIMIT_S:g} s" in st["error"], st
    row = job_row(srv, aid)
    assert LIMIT_S <= row["finished_at"] - row["started_at"] < LIMIT_S + 3
    assert wait_gone(pid) and not pid_alive(pid)
    assert temp_files(srv) == []
    assert not (srv.data_dir / "blobs/animations" / aid / "upload").exists()
    _unharmed(client, baseline)


def test_delete_running_job_stops_worker(
    srv: Server, client: httpx.Client, slow: tuple[str, bytes], tmp_path: Path
) -> None:
    aid = upload(client, [slow], **SLOW_JOB).json()["id"]
    pid, _ = wait_running(srv, client, aid)
    assert client.delete(f"/v1/animations/{aid}").status_code == 204
    assert wait_gone(pid)
    assert client.get(f"/v1/animations/{aid}").status_code == 404
    assert not (srv.data_dir / "blobs/animations" / aid).exists()


def _progress_moves(c: httpx.Client, aid: str, seconds: float = 3.0) -> list[float]:
    seen: list[float] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        st = c.get(f"/v1/animations/{aid}").json()
        assert st["status"] == "running", st
        seen.append(st["progress"])
        time.sleep(0.25)
    return seen


def test_long_job_progress_then_server_killed(tmp_path: Path, slow: tuple[str, bytes]) -> None:
    """Open mode, one job at a time, no time limit. (1) The codec reports a bpvf encode's
    stages at 10 % and 30 % and then nothing until the end of its size search (the job sat at
    13 % for most of a long encode): progress now advances all along. (2) A malformed upload
    gets 422 while the queue is full (429 is for valid ones). (3) kill -9 of the server: the
    forkserver and the encoding worker die with it (the worker used to run its whole job)."""
    with running_server(tmp_path / "data", workers=1, key_max_concurrent_jobs="1") as s:
        with s.client(key=None) as c:
            aid = upload(c, [slow], **SLOW_JOB).json()["id"]
            pid, _ = wait_running(s, c, aid, min_progress=0.1, timeout=60)
            seen = _progress_moves(c, aid)
            assert seen == sorted(seen), seen  # never backwards
            assert len(set(seen)) >= 4 and seen[-1] - seen[0] >= 0.05, seen
            assert seen[-1] < 0.9  # not complete before the codec says so
            bad = upload(c, [("a.obj", b"v 0 0 0\n")], levels=99)
            assert bad.status_code == 422, bad.text
            full = upload(c, obj_frames(grid_animation(nx=3, ny=3, frames=2)))
            assert full.status_code == 429, full.text
        assert s.proc is not None
        forkserver = _parent(pid)
        assert forkserver != s.proc.pid and _parent(forkserver) == s.proc.pid
        s.proc.kill()
        t0 = time.monotonic()
        assert wait_gone(pid, timeout=5.0) and wait_gone(forkserver, timeout=5.0)
        # at once (< 2 s unloaded; the job itself has ~20 s to go): the bound leaves room for
        # a loaded machine tearing down a worker of ~1 GB
        assert time.monotonic() - t0 < 5.0
        s.proc.wait(timeout=10)


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as fh:
        return int(fh.read().rsplit(")", 1)[1].split()[1])
