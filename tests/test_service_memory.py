"""Bounded workers on a real server: a zip bomb is refused from its real counts while the whole
process tree (server, forkserver, worker) stays small; a job whose estimate passes but whose
worker outgrows the hard limit is killed with the reason; normal jobs are unaffected."""

from __future__ import annotations

import io
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.jobs.budget import resident_bytes
from service.jobs.runner import process_tree
from tests.service_helpers import (
    Server,
    grid_animation,
    job_row,
    needs_codec,
    npz_upload,
    obj_frames,
    running_server,
    upload,
    wait_gone,
    wait_job,
)

pytestmark = needs_codec
BUDGET = 3 << 29  # 1.5 GiB
LIMIT = 256 << 20


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(
        tmp_path_factory.mktemp("memory") / "data",
        workers=1,
        api_keys="service-test-key-0001",
        worker_memory_bytes=str(BUDGET),
        worker_memory_limit_bytes=str(LIMIT),
    ) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client() as c:
        yield c


class TreeRss:
    """Samples the summed resident memory of a process tree every 20 ms; `peak` in bytes."""

    def __init__(self, pid: int) -> None:
        self.pid, self.peak = pid, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, sum(resident_bytes(p) for p in process_tree(self.pid)))
            time.sleep(0.02)

    def __enter__(self) -> TreeRss:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def _bomb(writes: int) -> bytes:
    """The issue's zip bomb, smaller: `writes` x 16 MiB of `v 0 0 0` lines in one member."""
    buf = io.BytesIO()
    line = b"v 0 0 0\n" * (1 << 21)
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        with zf.open("f.obj", "w", force_zip64=True) as fh:
            for _ in range(writes):
                fh.write(line)
    return buf.getvalue()


def test_zip_bomb_refused_with_the_tree_small(srv: Server, client: httpx.Client) -> None:
    bomb = _bomb(16)  # 256 MiB of OBJ text in ~0.4 MB
    assert srv.proc is not None
    with TreeRss(srv.proc.pid) as rss:
        r = upload(client, [("b.zip", bomb)])
        assert r.status_code == 202, r.text
        t0 = time.monotonic()
        st = wait_job(client, r.json()["id"], timeout=60)
        seconds = time.monotonic() - t0
    assert st["status"] == "failed", st
    assert st["error"].startswith("b.zip: f.obj: too large to encode here"), st["error"]
    assert "MESHWAVE_WORKER_MEMORY_BYTES" in st["error"] and "1,536 MiB" in st["error"]
    assert "/" not in st["error"].split(":")[0]
    assert rss.peak < 1 << 30, rss.peak >> 20  # server, forkserver, worker: all (budget 1.5 G)
    assert seconds < 60  # (the first job also waits for the forkserver to load the kernels)
    print(f"bomb refused in {seconds:.1f} s, process tree peak {rss.peak >> 20} MiB")


def test_worker_over_the_hard_limit_is_killed(
    srv: Server, client: httpx.Client, tmp_path: Path
) -> None:
    """2.7 M vertex-frames in one segment: estimated ~1.3 GiB (under the 1.5 GiB budget),
    really above the 256 MiB limit (the segment encoder keeps 1.8 M under it since it reads
    the npz by memory map and verifies segment by segment): stopped, with the reason."""
    medium = npz_upload(grid_animation(nx=150, ny=150, frames=120, seed=5), tmp_path)
    r = upload(client, [medium], kg=0.1, levels=3)
    assert r.status_code == 202, r.text
    aid = r.json()["id"]
    st = wait_job(client, aid, timeout=120)
    assert st["status"] == "failed", st
    assert "256 MiB" in st["error"] and "MESHWAVE_WORKER_MEMORY_LIMIT_BYTES" in st["error"], st
    pid = job_row(srv, aid).get("worker_pid")
    assert pid is None or wait_gone(int(pid))
    # normal jobs go on
    small = upload(client, obj_frames(grid_animation(seed=7)), kg=1.0, levels=2)
    assert wait_job(client, small.json()["id"])["status"] == "done"
    assert "Traceback" not in srv.log()
