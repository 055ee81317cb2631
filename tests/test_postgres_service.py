"""A real server process with its metadata in PostgreSQL (its own database), reached through
a TCP relay the test can cut: while the database is unreachable, writes answer 503 with a
problem+json body and finished streams are still served; once it is back, the same server
process takes uploads again (no restart)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.pg_helpers import PG_HOST, PG_PORT, TcpProxy, fresh_database, via_proxy
from tests.service_helpers import (
    KEY,
    grid_animation,
    needs_codec,
    obj_frames,
    running_server,
    upload,
    wait_job,
)

pytestmark = needs_codec


@pytest.fixture
def proxy() -> Iterator[TcpProxy]:
    p = TcpProxy(PG_HOST, PG_PORT)
    yield p
    p.close()


def _problem_503(r: object) -> None:
    import httpx

    assert isinstance(r, httpx.Response)
    assert r.status_code == 503, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == 503 and "metadata database" in body["detail"]


def test_postgres_outage_and_recovery(tmp_path: Path, proxy: TcpProxy) -> None:
    with (
        fresh_database() as url,
        running_server(tmp_path / "data", api_keys=KEY, database_url=via_proxy(url, proxy)) as srv,
        srv.client(key=KEY) as c,
    ):
        sqlite_file = tmp_path / "data" / "meshwave.sqlite3"  # (the local job queue's, if any)
        frames = obj_frames(grid_animation(nx=5, ny=6, frames=16))
        aid = upload(c, frames, kg=0.5, levels=2).json()["id"]
        st = wait_job(c, aid)
        assert st["status"] == "done", st
        man = c.get(f"/v1/animations/{aid}/manifest").json()
        level0 = c.get(man["levels"][0]["url"]).content
        whole = c.get(f"/v1/animations/{aid}/bitstream").content
        listed = c.get("/v1/animations").json()
        assert [a["id"] for a in listed["data"]] == [aid]
        if sqlite_file.exists():  # the records are in PostgreSQL, not in the SQLite file
            import sqlite3

            with contextlib.closing(sqlite3.connect(sqlite_file)) as conn:
                tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
            assert "animations" not in tables

        proxy.cut()
        t0 = time.monotonic()
        _problem_503(upload(c, frames, kg=0.5, levels=2))
        _problem_503(c.delete(f"/v1/animations/{aid}"))
        _problem_503(c.get("/v1/animations"))
        assert time.monotonic() - t0 < 30  # bounded: no request hangs on the database
        ready = c.get("/readyz")
        assert ready.status_code == 503 and ready.json()["metadata"] is False
        # the finished animation is still served: status, manifest, levels, bitstream
        assert c.get(f"/v1/animations/{aid}").json()["status"] == "done"
        assert c.get(f"/v1/animations/{aid}/manifest").json() == man
        assert c.get(man["levels"][0]["url"]).content == level0
        for lv in man["levels"][1:]:  # not read before the outage: from the blob store
            assert len(c.get(lv["url"]).content) == lv["length"]
        assert c.get(f"/v1/animations/{aid}/bitstream").content == whole

        proxy.restore()
        deadline = time.monotonic() + 30
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "the server did not recover"
            time.sleep(0.2)
        again = upload(c, frames, kg=0.5, levels=2)
        assert again.status_code == 202, again.text
        assert wait_job(c, again.json()["id"])["status"] == "done"
        assert c.get("/v1/animations").json()["count"] == 2  # the refused upload left nothing
        assert "Exception in ASGI application" not in srv.log()  # every answer was handled


def test_replicas_see_a_delete_through_another(tmp_path: Path) -> None:
    """Two API processes on one database: a finished record cached by one is checked again
    (after RECORD_REVALIDATE_S), so a delete through the other is seen within seconds."""
    from service.deps import RECORD_REVALIDATE_S

    with fresh_database() as url:
        blobs = f"file://{tmp_path / 'blobs'}"  # one blob directory: either may encode
        settings = {"api_keys": KEY, "database_url": url, "blob_url": blobs}
        with (
            running_server(tmp_path / "a", **settings) as a,
            running_server(tmp_path / "b", **settings) as b,
            a.client(key=KEY) as ca,
            b.client(key=KEY) as cb,
        ):
            frames = obj_frames(grid_animation(nx=4, ny=5, frames=8))
            aid = upload(ca, frames, kg=0.5, levels=1).json()["id"]
            st = wait_job(cb, aid)  # B reads the shared record (either process may encode)
            assert st["status"] == "done", st
            assert cb.get(f"/v1/animations/{aid}").status_code == 200  # cached by B now
            assert [x["id"] for x in cb.get("/v1/animations").json()["data"]] == [aid]
            assert ca.delete(f"/v1/animations/{aid}").status_code == 204
            t0 = time.monotonic()
            while cb.get(f"/v1/animations/{aid}").status_code != 404:
                assert time.monotonic() - t0 < RECORD_REVALIDATE_S + 5, "deleted, still served"
                time.sleep(0.2)
