"""State survives restarts: finished animations are served again, interrupted jobs re-run."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tests.service_helpers import (
    Server,
    grid_animation,
    job_row,
    needs_codec,
    npz_upload,
    obj_frames,
    server_env,
    upload,
    wait_gone,
    wait_job,
    wait_running,
)

pytestmark = needs_codec


def test_crash_restart_serves_old_and_requeues_interrupted(tmp_path: Path) -> None:
    from codec.coder import decode

    srv = Server(data_dir=tmp_path / "data", env=server_env(api_keys="service-test-key-0001"))
    srv.start()
    try:
        with srv.client() as c:
            done = upload(c, obj_frames(grid_animation(seed=5)), kg=1.0, levels=3).json()
            st = wait_job(c, done["id"])
            assert st["status"] == "done"
            man = c.get(f"/v1/animations/{done['id']}/manifest").json()
            levels = [c.get(lv["url"]).content for lv in man["levels"]]
            etags = [c.get(lv["url"]).headers["etag"] for lv in man["levels"]]
            # a job of several seconds (a high-rate bpvf search on 0.8 M vertex-frames)
            slow_part = npz_upload(grid_animation(nx=100, ny=100, frames=80, seed=6), tmp_path)
            slow = upload(c, [slow_part], bpvf=12, levels=3).json()["id"]
            queued = upload(c, obj_frames(grid_animation(nx=6, ny=7, frames=9)), levels=2)
            queued_id = queued.json()["id"]
            pid, _ = wait_running(srv, c, slow)
            assert c.get(f"/v1/animations/{queued_id}").json()["status"] == "queued"
        srv.stop(sig_kill=True)  # a crash: no shutdown code runs
        assert job_row(srv, slow)["status"] == "running"
        assert wait_gone(pid), "an orphaned worker kept running after the server died"

        srv.start()
        with srv.client() as c:
            # every finished animation is still served, byte for byte
            after = c.get(f"/v1/animations/{done['id']}").json()
            assert after["status"] == "done" and after["kg"] == st["kg"]
            prefix = b""
            for k, lv in enumerate(c.get(f"/v1/animations/{done['id']}/manifest").json()["levels"]):
                r = c.get(lv["url"])
                assert r.content == levels[k] and r.headers["etag"] == etags[k]
                prefix += r.content
                assert decode(prefix).frames == lv["frames"]  # 1.2: every frame
            # the interrupted job was re-queued and runs again; the queued one runs too
            finished = []
            for aid in (slow, queued_id):
                res = wait_job(c, aid, timeout=60)
                assert res["status"] == "done", res
                finished.append(res["finished_at"])
            assert finished == sorted(finished)  # the queue kept its order
            assert job_row(srv, slow)["attempts"] == 2
            body = c.get(f"/v1/animations/{slow}/bitstream").content
            assert (
                hashlib.sha256(body).hexdigest()
                == json.loads(job_row(srv, slow)["result"])["sha256"]
            )
        assert "re-queued" in srv.log()
    finally:
        srv.stop()


def test_interrupted_too_often_is_failed_not_lost(tmp_path: Path) -> None:
    srv = Server(
        data_dir=tmp_path / "data",
        # no grace: the stop interrupts the job (with one, it would let the job finish)
        env=server_env(api_keys="service-test-key-0001", max_attempts="1", shutdown_grace_s="0"),
    )
    srv.start()
    try:
        with srv.client() as c:
            part = npz_upload(grid_animation(nx=40, ny=40, frames=40, seed=7), tmp_path)
            aid = upload(c, [part], kg=0.5).json()["id"]
            wait_running(srv, c, aid)
        srv.stop()  # graceful stop: the running job stays `running` for recovery
        srv.start()
        with srv.client() as c:
            st = c.get(f"/v1/animations/{aid}").json()
            assert st["status"] == "failed" and "server stopped" in st["error"], st
        assert not (srv.data_dir / "blobs/animations" / aid / "upload").exists()
    finally:
        srv.stop()
