"""End to end with the blobs in S3: real server processes, a real S3-protocol server (moto's
standalone server over HTTP) reached through the production client code. An upload is
encoded and every level, unit and the bitstream are byte-identical to the same upload through
a server on local files; nothing of the animation is left on the API's disk."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.s3_helpers import S3Server, aws_env, s3_server
from tests.service_helpers import (
    KEY,
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    running_server,
    temp_files,
    upload,
    wait_job,
)

pytestmark = needs_codec


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    with s3_server(tmp_path_factory.mktemp("moto")) as srv, aws_env(srv):
        yield srv


@pytest.fixture(scope="module")
def bucket(s3: S3Server) -> str:
    return s3.new_bucket()


def _objects(s3: S3Server, bucket: str, prefix: str) -> list[str]:
    from service.storage.s3 import S3BlobStore

    store = S3BlobStore(bucket)
    pages = store.client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix)
    return sorted(o["Key"] for page in pages for o in page.get("Contents", []))


def _encode(srv: Server, files: list[tuple[str, bytes]]) -> tuple[str, dict[str, bytes]]:
    """Upload, wait for the job, and read every part of the stream: {name: bytes}."""
    with srv.client(key=KEY) as c:
        r = upload(c, files, kg=0.5, levels=2, segment_frames=8)
        assert r.status_code == 202, r.text
        aid = r.json()["id"]
        st = wait_job(c, aid, timeout=120)
        assert st["status"] == "done", st
        man = c.get(f"/v1/animations/{aid}/manifest").json()
        parts: dict[str, bytes] = {}
        for lv in man["levels"]:
            got = c.get(lv["url"])
            assert got.status_code == 200 and len(got.content) == lv["length"]
            parts[f"level {lv['index']}"] = got.content
        for u in man["units"]:
            got = c.get(u["url"])
            assert got.status_code == 200 and len(got.content) == u["length"]
            parts[f"unit {u['segment']}.{u['level']}"] = got.content
        parts["head"] = c.get(man["head"]["url"]).content
        whole = c.get(f"/v1/animations/{aid}/bitstream")
        assert whole.status_code == 200 and len(whole.content) == man["bytes"]
        parts["bitstream"] = whole.content
        part = c.get(f"/v1/animations/{aid}/bitstream", headers={"Range": "bytes=10-99"})
        assert part.status_code == 206 and part.content == whole.content[10:100]
        parts["decoded"] = c.get(f"/v1/animations/{aid}/decoded", params={"format": "pc2"}).content
        return aid, parts


@pytest.fixture(scope="module")
def upload_files(tmp_path_factory: pytest.TempPathFactory) -> list[tuple[str, bytes]]:
    anim = grid_animation(nx=6, ny=8, frames=24, seed=3)
    return [npz_upload(anim, tmp_path_factory.mktemp("in"))]


@pytest.fixture(scope="module")
def local_run(
    tmp_path_factory: pytest.TempPathFactory, upload_files: list[tuple[str, bytes]]
) -> dict[str, bytes]:
    with running_server(tmp_path_factory.mktemp("local") / "data", api_keys=KEY) as srv:
        return _encode(srv, upload_files)[1]


def test_s3_store_serves_the_same_bytes(
    tmp_path: Path,
    s3: S3Server,
    bucket: str,
    upload_files: list[tuple[str, bytes]],
    local_run: dict[str, bytes],
) -> None:
    data = tmp_path / "data"
    with running_server(data, api_keys=KEY, blob_url=f"s3://{bucket}/meshwave") as srv:
        aid, parts = _encode(srv, upload_files)
        assert set(parts) == set(local_run) and len(parts) > 6
        for name, body in local_run.items():
            assert parts[name] == body, f"{name} differs from the local-store run"
        stored = _objects(s3, bucket, "meshwave/")
        stream = f"meshwave/animations/{aid}/stream.mwv"
        assert stream in stored
        assert not [k for k in stored if "/upload/" in k], stored  # removed once done
        assert not (data / "blobs").exists() or not list((data / "blobs").rglob("*.mwv"))
        assert temp_files(srv) == []
        with srv.client(key=KEY) as c:
            assert c.get("/readyz").json()["storage"] is True
            assert c.delete(f"/v1/animations/{aid}").status_code == 204
            assert c.get(f"/v1/animations/{aid}/levels/0").status_code == 404
        assert not [k for k in _objects(s3, bucket, "meshwave/") if aid in k]


def test_s3_redirects_to_presigned_urls(
    tmp_path: Path, s3: S3Server, upload_files: list[tuple[str, bytes]], local_run: dict[str, Any]
) -> None:
    bucket = s3.new_bucket()
    settings = {"api_keys": KEY, "blob_url": f"s3://{bucket}", "blob_redirect": "true"}
    with running_server(tmp_path / "data", **settings) as srv, srv.client(key=KEY) as c:
        r = upload(c, upload_files, kg=0.5, levels=2, segment_frames=8)
        aid = r.json()["id"]
        assert wait_job(c, aid, timeout=120)["status"] == "done"
        moved = c.get(f"/v1/animations/{aid}/bitstream")
        assert moved.status_code == 307, moved.text
        location = moved.headers["location"]
        assert location.startswith(s3.endpoint) and "Signature" in location
        # the object store answers without the API (and without its key), Range honoured
        assert httpx.get(location).content == local_run["bitstream"]
        part = httpx.get(location, headers={"Range": "bytes=5-44"})
        assert part.status_code == 206 and part.content == local_run["bitstream"][5:45]
        followed = c.get(f"/v1/animations/{aid}/bitstream", follow_redirects=True)
        assert followed.content == local_run["bitstream"]
        from service.client import Client

        with Client(srv.url, KEY) as client:  # the project's client follows the redirect
            assert client.bitstream(aid) == local_run["bitstream"]
            ranged = b"".join(client.iter_bitstream(aid, start=7, end=70))
            assert ranged == local_run["bitstream"][7:70]
        assert c.get(f"/v1/animations/{aid}/levels/0").content == local_run["level 0"]
        etag = moved.headers["etag"]
        assert (
            c.get(f"/v1/animations/{aid}/bitstream", headers={"If-None-Match": etag}).status_code
            == 304
        )


def test_api_killed_during_an_upload_leaves_nothing_visible(
    tmp_path: Path, s3: S3Server, upload_files: list[tuple[str, bytes]]
) -> None:
    import socket

    bucket = s3.new_bucket()
    data = tmp_path / "data"
    settings = {"api_keys": KEY, "blob_url": f"s3://{bucket}"}
    with running_server(data, **settings) as srv:
        name, body = upload_files[0]
        head = (
            f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
            "Content-Type: multipart/form-data; boundary=b\r\n"
            f"Content-Length: {len(body) + 1000}\r\n\r\n"
            f'--b\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n\r\n'
        ).encode()
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
            sock.sendall(head + body[: len(body) // 2])  # half the file, then the API dies
            deadline = time.monotonic() + 10
            while not [p for p in (data / "tmp").rglob("*") if p.is_file()]:
                assert time.monotonic() < deadline, "the upload never reached scratch space"
                time.sleep(0.05)
            srv.stop(sig_kill=True)
        assert _objects(s3, bucket, "") == []  # nothing reached the object store
        srv.start()  # the next process removes the dead one's scratch directory
        with srv.client(key=KEY) as c:
            assert c.get("/v1/animations").json()["count"] == 0
        assert temp_files(srv) == []
        assert _objects(s3, bucket, "") == []
