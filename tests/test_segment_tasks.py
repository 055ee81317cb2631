"""A long job split into segment tasks (service/jobs/segtasks.py) over real servers on
loopback: an API process that only enqueues, two `meshwave worker` processes, Dramatiq over
Redis (a key prefix of the test's own) and PostgreSQL metadata (a database of its own),
blobs in the shared data directory.

The stream the workers assemble is byte for byte the single-process encode of the same
upload; a worker killed -9 mid-segment: its segment is redone by the other; a duplicate of
every message: no segment or stream stored twice; a job deleted while its segments run
leaves no blob, row or encoder behind. Without a reachable server the tests skip with the
reason (they fail when CI=true)."""

from __future__ import annotations

import re
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.pg_helpers import fresh_database
from tests.service_helpers import (
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    server_env,
    start_all,
    stop_all,
    upload,
)
from tests.test_queue_workers import Worker, broker_url, drop_queue, ready_messages

pytestmark = [needs_codec]

LEASE_S = 3.0
SEGMENT_FRAMES = 16


class SplitCluster:
    def __init__(self, api: Server, workers: list[Worker], db: str, url: str, queue: str):
        self.api, self.workers, self.db, self.url, self.queue = api, workers, db, url, queue

    def logs(self) -> str:
        return "\n".join(w.log() for w in self.workers)

    def mark(self) -> list[int]:
        """Where each worker's log ends now (for `logs_since`)."""
        return [len(w.log()) for w in self.workers]

    def logs_since(self, mark: list[int]) -> str:
        return "\n".join(w.log()[at:] for w, at in zip(self.workers, mark, strict=True))

    def sql(self, query: str, *args: Any) -> list[dict[str, Any]]:
        import psycopg
        from psycopg.rows import dict_row

        with psycopg.connect(self.db, row_factory=dict_row, autocommit=True) as conn:
            return list(conn.execute(query, args).fetchall())

    def blobs(self, anim_id: str) -> list[str]:
        root = self.api.data_dir / "blobs" / "animations" / anim_id
        return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())

    def enqueue(self, *names: str) -> None:
        from service.jobs.queue import DramatiqQueue

        q = DramatiqQueue(self.url, self.queue, LEASE_S)
        try:
            for name in names:
                q.enqueue(name)
        finally:
            q.close()


@pytest.fixture(scope="module")
def split_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SplitCluster]:
    url = broker_url("redis")
    tmp = tmp_path_factory.mktemp("segtasks")
    name = f"mw-segtasks-{uuid.uuid4().hex[:10]}"
    with fresh_database() as db:
        env = server_env(api_keys="service-test-key-0001", queue_url=url, queue_name=name,
                         queue_lease_s=str(LEASE_S), database_url=db)  # fmt: skip
        api = Server(data_dir=tmp / "data", env=env, workers=1)
        pool = [Worker(tmp / "data", env, f"worker{i}") for i in range(2)]
        try:
            start_all(api.start, *(w.start for w in pool))  # their codec loads in parallel
            deadline = time.monotonic() + 60
            while not all("job supervisor ready" in w.log() for w in pool):
                assert time.monotonic() < deadline, [w.log() for w in pool]
                time.sleep(0.05)
            yield SplitCluster(api, pool, db, url, name)
        finally:
            stop_all(api.stop, *(w.stop for w in pool))
            drop_queue(url, name)


def reference(path: Path, **params: Any) -> bytes:
    """The single-process encode of the upload at `path`, with one BLAS thread as in a
    worker process (service.jobs.runner.WORKER_THREAD_VARS: the layered encoder's bytes
    with a bpvf target depend on the BLAS thread count)."""
    from threadpoolctl import threadpool_limits

    from codec.io import open_frames
    from codec.segments import encode

    with threadpool_limits(1), open_frames(path) as src:
        return encode(src, segment_frames=SEGMENT_FRAMES, **params)


def long_upload(tmp: Path, frames: int, seed: int, nx: int = 6, ny: int = 8
                ) -> tuple[tuple[str, bytes], Path]:  # fmt: skip
    part = npz_upload(grid_animation(nx=nx, ny=ny, frames=frames, seed=seed), tmp)
    path = tmp / f"{seed}-{part[0]}"
    path.write_bytes(part[1])
    return part, path


def watch(c: SplitCluster, client: httpx.Client, anim_id: str, timeout: float = 90.0
          ) -> tuple[dict[str, Any], list[tuple[int, int]]]:  # fmt: skip
    """Poll the job to its end; its final status and the (segments_done, segments_total)
    seen on the way."""
    seen: list[tuple[int, int]] = []
    deadline = time.monotonic() + timeout
    while True:
        st = client.get(f"/v1/animations/{anim_id}").json()
        if st.get("segments_total") is not None and st["status"] == "running":
            pair = (st["segments_done"], st["segments_total"])
            if not seen or seen[-1] != pair:
                seen.append(pair)
        if st["status"] in ("done", "failed"):
            return st, seen
        assert time.monotonic() < deadline, c.logs()
        time.sleep(0.05)


def running_segment(c: SplitCluster, anim_id: str) -> Worker | None:
    """A worker running one of `anim_id`'s segment tasks now (started, not done)."""
    for w in c.workers:
        log = w.log()
        started = set(re.findall(rf"task {re.escape(anim_id)}/segment/(\d+) started", log))
        done = set(re.findall(rf"{re.escape(anim_id)}/segment/(\d+) done", log))
        if started - done:
            return w
    return None


def nothing_left(c: SplitCluster, anim_id: str, blobs: list[str]) -> None:
    """Within a few seconds (the record changes state before its worker has cleaned up):
    only `blobs` stored for `anim_id`, no task rows, no scratch files of it in a live
    worker (a killed worker's scratch directory is swept by the next start)."""
    deadline = time.monotonic() + 10
    while True:
        left = {
            "blobs": c.blobs(anim_id) if c.blobs(anim_id) != blobs else [],
            "tasks": c.sql("SELECT * FROM segment_tasks WHERE anim_id = %s", anim_id),
            "plans": c.sql("SELECT * FROM segment_plans WHERE anim_id = %s", anim_id),
            "scratch": [
                p
                for p in (c.api.data_dir / "tmp").glob(f"p*/jobs/{anim_id}-*")
                if Path(f"/proc/{p.parent.parent.name[1:].split('-')[0]}").exists()
            ],
        }
        if not any(left.values()):
            return
        assert time.monotonic() < deadline, left
        time.sleep(0.1)


def test_long_job_split_over_two_workers(split_cluster: SplitCluster, tmp_path: Path) -> None:
    """6 segments through both workers: progress per segment, one stream byte-identical to
    the single-process encode; then a duplicate of the job's, every segment's and the
    assemble's message: dropped, nothing stored twice."""
    c = split_cluster
    mark = c.mark()
    part, path = long_upload(tmp_path, frames=100, seed=1)
    params: dict[str, Any] = {"kg": 0.5, "levels": 3}
    with c.api.client() as client:
        aid = upload(client, [part], segment_frames=SEGMENT_FRAMES, **params).json()["id"]
        st, seen = watch(c, client, aid)
        assert st["status"] == "done", (st, c.logs())
        data = client.get(f"/v1/animations/{aid}/bitstream").content
        assert data == reference(path, **params)
        assert st["segments_done"] == st["segments_total"] == 6
        assert seen and seen[-1][1] == 6 and any(0 < d < 6 for d, _ in seen), seen
        assert [d for d, _ in seen] == sorted(d for d, _ in seen), seen  # never backwards
        # every segment ran as a task of its own in some worker (which worker is the broker's
        # choice: on an idle machine one worker may take all six before the other asks)
        logs = "".join(w.log() for w in c.workers)
        for s in range(6):
            assert f"task {aid}/segment/{s} started" in logs, c.logs()
        nothing_left(c, aid, ["stream.mwv"])

        from service.jobs.segtasks import assemble_task, segment_task

        c.enqueue(aid, *(segment_task(aid, s) for s in range(6)), assemble_task(aid))
        deadline = time.monotonic() + 20
        while c.logs().count(f"{aid}/") < 2 * 6 + 1 or ready_messages(c.url, c.queue):
            assert time.monotonic() < deadline, c.logs()
            time.sleep(0.1)
        assert client.get(f"/v1/animations/{aid}/bitstream").content == data
        nothing_left(c, aid, ["stream.mwv"])
    assert "Traceback" not in c.logs_since(mark)


def test_duplicates_while_running_and_worker_killed(split_cluster: SplitCluster,
                                                    tmp_path: Path) -> None:  # fmt: skip
    """bpvf (segment 0 encoded with the plan, its search end handed to the others): every
    message duplicated while the segments run, and the worker of a running segment killed
    -9; the other redoes it, the stream is byte-identical to the single-process encode."""
    c = split_cluster
    mark = c.mark()
    part, path = long_upload(tmp_path, frames=64, seed=2, nx=20, ny=20)
    params: dict[str, Any] = {"bpvf": 8.0, "levels": 3}
    with c.api.client() as client:
        aid = upload(client, [part], segment_frames=SEGMENT_FRAMES, **params).json()["id"]
        from service.jobs.segtasks import assemble_task, segment_task

        deadline = time.monotonic() + 60
        while (victim := running_segment(c, aid)) is None:
            assert time.monotonic() < deadline, c.logs()
            time.sleep(0.02)
        c.enqueue(aid, *(segment_task(aid, s) for s in range(4)), assemble_task(aid))
        assert victim.proc is not None
        victim.proc.kill()
        victim.proc.wait(timeout=10)
        st, _ = watch(c, client, aid, timeout=120)
        assert st["status"] == "done", (st, c.logs())
        data = client.get(f"/v1/animations/{aid}/bitstream").content
        assert data == reference(path, **params)
        survivor = next(w for w in c.workers if w is not victim)
        assert "re-queued after its worker stopped" in survivor.log(), c.logs()
        assert "Traceback" not in survivor.log()[mark[c.workers.index(survivor)]:]
        nothing_left(c, aid, ["stream.mwv"])
        victim.stop()
        victim.start()


def test_deleted_while_segments_run(split_cluster: SplitCluster, tmp_path: Path) -> None:
    """DELETE while segment tasks run: the workers stop them and store nothing; no blob,
    task row or scratch file of the job is left, and the workers take the next job."""
    c = split_cluster
    mark = c.mark()
    part, _ = long_upload(tmp_path, frames=160, seed=3, nx=20, ny=20)
    with c.api.client() as client:
        aid = upload(client, [part], segment_frames=SEGMENT_FRAMES, kg=0.5, levels=3
                     ).json()["id"]  # fmt: skip
        deadline = time.monotonic() + 60
        while f"task {aid}/segment/" not in c.logs():
            assert time.monotonic() < deadline, c.logs()
            time.sleep(0.02)
        assert client.delete(f"/v1/animations/{aid}").status_code == 204
        deadline = time.monotonic() + 15
        while c.blobs(aid) or ready_messages(c.url, c.queue):
            assert time.monotonic() < deadline, (c.blobs(aid), c.logs())
            time.sleep(0.1)
        time.sleep(1.0)  # a task that was running has seen its lease renewal fail
        nothing_left(c, aid, [])
        assert client.get(f"/v1/animations/{aid}").status_code == 404
        small, _ = long_upload(tmp_path, frames=8, seed=4)
        after = upload(client, [small], levels=2).json()["id"]
        st, _ = watch(c, client, after)
        assert st["status"] == "done" and st["segments_total"] == 1, st
    assert "Traceback" not in c.logs_since(mark)


def test_failed_segment_fails_the_job(split_cluster: SplitCluster, tmp_path: Path) -> None:
    """A frame of segment 2 is not finite (the upload check reads the first frame only): its
    task fails, the job fails naming the segment and the frame, nothing is left but the
    record."""
    import numpy as np

    c = split_cluster
    mark = c.mark()
    anim = grid_animation(nx=6, ny=8, frames=64, seed=5)
    anim.positions[40, 3, 0] = np.nan
    part = npz_upload(anim, tmp_path, "bad.npz")
    with c.api.client() as client:
        r = upload(client, [part], segment_frames=SEGMENT_FRAMES, kg=0.5, levels=3)
        assert r.status_code == 202, r.text
        aid = r.json()["id"]
        st, _ = watch(c, client, aid)
        assert st["status"] == "failed", st
        assert st["error"].startswith("segment 2: "), st
        assert "non-finite coordinate at frame 40, vertex 3" in st["error"], st
        assert str(tmp_path) not in st["error"] and "/jobs/" not in st["error"], st
        nothing_left(c, aid, [])
    assert "Traceback" not in c.logs_since(mark)
