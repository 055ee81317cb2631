"""The scale-out deployment end to end, every part a real server on loopback: two API
processes and two `meshwave worker` processes sharing PostgreSQL (metadata, its own
database), Redis (the job queue, its own queue name) and S3 (moto's standalone server, its own
bucket). Uploads go through either API, the jobs are encoded by the workers (the APIs do not
encode), and every level is served by both APIs, byte-identical to the stored object."""

from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.pg_helpers import fresh_database
from tests.s3_helpers import S3Server, aws_env, s3_server
from tests.service_helpers import (
    KEY,
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    server_env,
    upload,
    wait_job,
)
from tests.test_queue_workers import Worker, broker_url, drop_queue

pytestmark = needs_codec


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    with s3_server(tmp_path_factory.mktemp("moto")) as srv, aws_env(srv):
        yield srv


@contextlib.contextmanager
def deployment(tmp: Path, s3: S3Server) -> Iterator[tuple[list[Server], list[Worker]]]:
    queue_url = broker_url("redis")
    queue = f"mw-scale-{uuid.uuid4().hex[:10]}"
    with fresh_database() as db:
        env = server_env(
            api_keys=KEY,
            database_url=db,
            blob_url=f"s3://{s3.new_bucket()}/deploy",
            queue_url=queue_url,
            queue_name=queue,
            token_secret="a-secret-every-replica-shares",
        )
        apis = [Server(data_dir=tmp / f"api{i}", env=env) for i in range(2)]
        workers = [Worker(tmp / f"worker{i}", env, f"worker{i}") for i in range(2)]
        try:
            for a in apis:
                a.start()
            for w in workers:
                w.start()
            yield apis, workers
        finally:
            for a in apis:
                a.stop()
            for w in workers:
                w.stop()
            drop_queue(queue_url, queue)


def test_two_apis_two_workers_postgres_redis_s3(tmp_path: Path, s3: S3Server) -> None:
    with deployment(tmp_path, s3) as (apis, workers):
        clients = [a.client(key=KEY) for a in apis]
        try:
            ids = []
            for i in range(4):  # alternate APIs
                anim = grid_animation(nx=6 + i, ny=8, frames=24, seed=i)
                r = upload(clients[i % 2], [npz_upload(anim, tmp_path)], kg=0.5, levels=2)
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
            for aid in ids:
                st = wait_job(clients[0], aid, timeout=180)
                assert st["status"] == "done", (st, [w.log() for w in workers])
            deadline = time.monotonic() + 10  # (a worker logs "done" just after the record)
            while not all(any(f"job {aid} done" in w.log() for w in workers) for aid in ids):
                assert time.monotonic() < deadline, [w.log() for w in workers]
                time.sleep(0.1)
            logs = [w.log() for w in workers]
            for aid in ids:  # encoded by exactly one worker, never by an API process
                assert sum(f"job {aid} done" in lg for lg in logs) == 1, aid
                assert all(f"job {aid} done" not in a.log() for a in apis)
            for aid in ids:
                mans = [c.get(f"/v1/animations/{aid}/manifest").json() for c in clients]
                assert mans[0] == mans[1]
                whole = clients[0].get(f"/v1/animations/{aid}/bitstream").content
                assert len(whole) == mans[0]["bytes"]
                for lv in mans[0]["levels"]:
                    bodies = [c.get(lv["url"]).content for c in clients]
                    part = whole[lv["offset"] : lv["offset"] + lv["length"]]
                    assert bodies[0] == bodies[1] == part, (aid, lv["index"])
            # a read token issued by one API is honoured by the other (one shared secret)
            r = upload(clients[1], [npz_upload(grid_animation(seed=9), tmp_path)], kg=1)
            made = r.json()
            assert wait_job(clients[0], made["id"], timeout=180)["status"] == "done"
            with apis[0].client(key=None) as anon:
                params = {"token": made["read_token"]}
                got = anon.get(f"/v1/animations/{made['id']}/levels/0", params=params)
                assert got.status_code == 200
            assert clients[1].get("/v1/animations").json()["count"] == 5
            for a in apis:
                assert "Exception in ASGI application" not in a.log()
        finally:
            for c in clients:
                c.close()
