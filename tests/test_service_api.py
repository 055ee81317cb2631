"""The HTTP API end to end: a real server process, the real codec, generated and real data."""

from __future__ import annotations

import hashlib
import json
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.settings import key_id
from tests.service_helpers import (
    KEY,
    OTHER_KEY,
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    obj_frames,
    obj_text,
    real_sequence,
    running_server,
    temp_files,
    upload,
    wait_job,
    zip_bytes,
)

ORIGIN = "http://player.example"
CAP = 8 * 1024 * 1024
OTHER_CAP = 100_000


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    limits = {key_id(OTHER_KEY): {"max_upload_bytes": OTHER_CAP}}
    with running_server(
        tmp_path_factory.mktemp("svc") / "data",
        workers=2,
        api_keys=f"{KEY},{OTHER_KEY}",
        key_limits=json.dumps(limits),
        max_upload_bytes=str(CAP),
        cors_origins=ORIGIN,
    ) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client() as c:
        yield c


@pytest.fixture(scope="module")
def anon(srv: Server) -> Iterator[httpx.Client]:
    with srv.client(key=None) as c:
        yield c


@pytest.fixture(scope="module")
def grid() -> Any:
    return grid_animation()


@pytest.fixture(scope="module")
def done_grid(client: httpx.Client, grid: Any) -> dict[str, Any]:
    """The 200-vertex x 20-frame grid uploaded as OBJ frames (private), encoded."""
    r = upload(client, obj_frames(grid), kg=1.0, levels=3, fps=25)
    assert r.status_code == 202, r.text
    created = r.json()
    assert r.headers["location"] == created["status_url"] == f"/v1/animations/{created['id']}"
    st = wait_job(client, created["id"])
    assert st["status"] == "done", st
    return {"created": created, "status": st}


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _problem(r: httpx.Response, status: int, *needles: str) -> None:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["detail"]
    for n in needles:
        assert n in body["detail"], body["detail"]


# -- liveness, auth, CORS ------------------------------------------------------------------


def test_health_and_ready(anon: httpx.Client) -> None:
    assert anon.get("/healthz").json() == {"status": "ok"}
    ready = anon.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {"status": "ready", "storage": True, "metadata": True,
                            "workers": True, "open_mode": False}  # fmt: skip


def test_keys_required_for_upload_list_delete(srv: Server, anon: httpx.Client) -> None:
    _problem(upload(anon, [("a.obj", b"v 0 0 0\n")]), 401, "API key is required")
    _problem(anon.get("/v1/animations"), 401)
    _problem(anon.delete("/v1/animations/whatever"), 401)
    with srv.client(key="not-a-configured-key") as bad:
        _problem(bad.get("/v1/animations"), 401, "invalid API key")
        _problem(upload(bad, [("a.obj", b"v 0 0 0\n")]), 401)
    assert "not-a-configured-key" not in srv.log() and KEY not in srv.log()


def test_cors_for_browser_players(anon: httpx.Client) -> None:
    r = anon.get("/healthz", headers={"Origin": ORIGIN})
    assert r.headers["access-control-allow-origin"] == ORIGIN
    pre = anon.options(
        "/v1/animations/x/bitstream",
        headers={"Origin": ORIGIN, "Access-Control-Request-Method": "GET",
                 "Access-Control-Request-Headers": "range"},
    )  # fmt: skip
    assert pre.status_code == 200 and "range" in pre.headers["access-control-allow-headers"].lower()
    other = anon.get("/healthz", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in other.headers


# -- the stream of a finished animation ----------------------------------------------------


@needs_codec
def test_status_when_done(done_grid: dict[str, Any], grid: Any) -> None:
    from codec.metrics import bpvf

    st = done_grid["status"]
    assert (st["vertices"], st["faces"], st["frames"]) == (200, grid.faces.count, 20)
    assert st["fps"] == pytest.approx(25.0) and st["scheme"] == "4,2" and st["levels"] == 3
    assert st["progress"] == 1.0 and st["error"] is None and st["public"] is False
    lv = st["level_info"]
    # format 1.2: the levels are segment 0's quality layers (docs/format.md 11.6)
    assert [x["index"] for x in lv] == list(range(len(lv))) and len(lv) >= 2
    assert {x["frames"] for x in lv} == {20}  # each layer prefix decodes every frame
    assert sum(x["bytes"] for x in lv) == st["bytes"]
    assert [x["frames"] for x in lv][-1] == 20
    assert st["bpvf"] == pytest.approx(bpvf(st["bytes"], 20, 200))
    assert 0 < st["kg"] <= 1.5  # asked for kg=1.0
    assert done_grid["created"]["read_token"]


@needs_codec
def test_levels_one_by_one_decode_progressively(
    client: httpx.Client, done_grid: dict[str, Any], grid: Any
) -> None:
    from codec.coder import decode
    from codec.container import read_stream_info
    from codec.metrics import kg_error

    aid = done_grid["created"]["id"]
    man = client.get(f"/v1/animations/{aid}/manifest").json()
    assert man["fps"] == pytest.approx(25.0) and man["frames"] == 20
    levels = man["levels"]
    assert levels[0]["offset"] == 0
    for a, b in zip(levels, levels[1:], strict=False):
        assert b["offset"] == a["offset"] + a["length"] and b["frames"] >= a["frames"]
    prefix = b""
    for k, lev in enumerate(levels):
        r = client.get(lev["url"])
        assert r.status_code == 200 and r.headers["content-type"] == "application/vnd.meshwave.mwv"
        assert len(r.content) == lev["length"] == int(r.headers["content-length"])
        assert r.headers["cache-control"] == "private, max-age=31536000, immutable"
        assert r.headers["etag"] == f'"{_sha(r.content)}"'
        prefix += r.content
        anim = decode(prefix)  # format 1.2: a layer prefix decodes every frame
        assert anim.frames == lev["frames"] == 20, (k, anim.frames, lev)
        assert anim.vertices == 200
        assert [x.frames for x in read_stream_info(prefix).levels] == [
            x["frames"] for x in levels[: k + 1]
        ]
    full = decode(prefix)
    assert full.frames == 20
    # the server measured against what it parsed: the OBJ text's 6-decimal positions
    parsed = np.vectorize(lambda x: float(f"{x:.6f}"))(grid.positions).astype(np.float32)
    kg = kg_error(parsed, full.positions)
    assert kg == pytest.approx(done_grid["status"]["kg"], rel=1e-6, abs=1e-9)
    # the first layer alone is every frame at a coarser quality
    first = decode(prefix[: levels[0]["length"]]).positions
    assert kg_error(parsed, first) > kg


@needs_codec
def test_level_etag_304(client: httpx.Client, done_grid: dict[str, Any]) -> None:
    url = f"/v1/animations/{done_grid['created']['id']}/levels/1"
    first = client.get(url)
    etag = first.headers["etag"]
    assert not etag.startswith("W/")
    again = client.get(url, headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    n = len(done_grid["status"]["level_info"])
    _problem(
        client.get(f"/v1/animations/{done_grid['created']['id']}/levels/{n}"), 404, f"0..{n - 1}"
    )


@needs_codec
def test_bitstream_range_and_level_order(client: httpx.Client, done_grid: dict[str, Any]) -> None:
    from codec.coder import decode

    aid = done_grid["created"]["id"]
    levels = client.get(f"/v1/animations/{aid}/manifest").json()["levels"]
    parts = [client.get(lv["url"]).content for lv in levels]
    url = f"/v1/animations/{aid}/bitstream"
    whole = client.get(url)
    assert whole.status_code == 200 and whole.content == b"".join(parts)
    assert whole.headers["accept-ranges"] == "bytes"
    n = len(whole.content)
    r = client.get(url, headers={"Range": "bytes=10-99"})
    assert r.status_code == 206 and r.content == whole.content[10:100]
    assert r.headers["content-range"] == f"bytes 10-99/{n}"
    r = client.get(url, headers={"Range": "bytes=-7"})
    assert r.status_code == 206 and r.content == whole.content[-7:]
    r = client.get(url, headers={"Range": f"bytes={n}-"})
    assert r.status_code == 416 and r.headers["content-range"] == f"bytes */{n}"
    r = client.get(url, headers={"Range": "bytes=0-9", "If-Range": '"stale"'})
    assert r.status_code == 200 and len(r.content) == n
    # Read the body incrementally: each level decodes as soon as its last byte has arrived.
    ends = [lv["offset"] + lv["length"] for lv in levels]
    buf, k, seen = b"", 0, []
    with client.stream("GET", url) as resp:
        for chunk in resp.iter_bytes(97):
            buf += chunk
            while k < len(ends) and len(buf) >= ends[k]:
                seen.append(decode(buf[: ends[k]]).frames)  # 1.2: every frame
                k += 1
    assert seen == [lv["frames"] for lv in levels]


@needs_codec
def test_server_side_decode_formats_cached(
    srv: Server, client: httpx.Client, done_grid: dict[str, Any], tmp_path: Path
) -> None:
    from codec.io import read_animation

    aid = done_grid["created"]["id"]
    url = f"/v1/animations/{aid}/decoded"
    glb = client.get(url, params={"format": "glb"})
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    assert glb.headers["content-type"] == "model/gltf-binary"
    (tmp_path / "d.glb").write_bytes(glb.content)
    assert read_animation(tmp_path / "d.glb").positions.shape == (20, 200, 3)
    coarse = client.get(url, params={"format": "obj", "levels": 0})
    assert coarse.status_code == 200 and coarse.content[:2] == b"PK"
    (tmp_path / "c.zip").write_bytes(coarse.content)
    # temporal level 0 of 3 (all layers applied): one frame in 8
    assert read_animation(tmp_path / "c.zip").frames == -(-20 // 8)
    pc2 = client.get(url, params={"format": "pc2", "levels": 1})
    assert pc2.content.startswith(b"POINTCACHE2\0")
    cached = sorted(p.name for p in (srv.data_dir / "blobs/animations" / aid / "decoded").iterdir())
    assert cached == ["L0.zip", "L1.pc2", "L3.glb"]
    assert client.get(url, params={"format": "glb"}).content == glb.content
    _problem(client.get(url, params={"format": "fbx"}), 422)
    _problem(client.get(url, params={"levels": 9}), 404)


# -- access to private and public animations ---------------------------------------------


@needs_codec
def test_private_needs_key_or_token(
    srv: Server, anon: httpx.Client, done_grid: dict[str, Any]
) -> None:
    aid, token = done_grid["created"]["id"], done_grid["created"]["read_token"]
    for path in ("", "/manifest", "/levels/0", "/bitstream"):
        _problem(anon.get(f"/v1/animations/{aid}{path}"), 401, "private")
        assert anon.get(f"/v1/animations/{aid}{path}", params={"token": token}).status_code == 200
    assert anon.get(f"/v1/animations/{aid}/levels/0",
                    headers={"Authorization": f"Bearer {token}"}).status_code == 200  # fmt: skip
    bad = token[:-2] + ("AA" if not token.endswith("AA") else "BB")
    _problem(anon.get(f"/v1/animations/{aid}/manifest", params={"token": bad}), 403)
    with srv.client(key=OTHER_KEY) as other:  # another tenant: as if it did not exist
        _problem(other.get(f"/v1/animations/{aid}/manifest"), 404, "no animation")
    assert token not in srv.log()  # tokens are redacted from the access log


@needs_codec
def test_public_animation_readable_by_id(client: httpx.Client, anon: httpx.Client) -> None:
    small = grid_animation(nx=6, ny=6, frames=9, seed=3)
    r = upload(client, obj_frames(small), public=True, levels=2, scheme="2,2", kg=2.0)
    assert r.status_code == 202 and "read_token" not in {k for k, v in r.json().items() if v}
    aid = r.json()["id"]
    st = wait_job(anon, aid)
    assert st["status"] == "done" and st["scheme"] == "2,2" and st["public"] is True
    lv0 = anon.get(f"/v1/animations/{aid}/levels/0")
    assert lv0.status_code == 200
    assert lv0.headers["cache-control"] == "public, max-age=31536000, immutable"


# -- list, delete ---------------------------------------------------------------------------


@needs_codec
def test_list_pages_and_delete(
    srv: Server, client: httpx.Client, done_grid: dict[str, Any]
) -> None:
    small = grid_animation(nx=5, ny=5, frames=6, seed=4)
    aid = upload(client, obj_frames(small), levels=1).json()["id"]
    assert wait_job(client, aid)["status"] == "done"
    page = client.get("/v1/animations", params={"limit": 1}).json()
    assert page["count"] >= 2 and len(page["data"]) == 1 and page["data"][0]["id"] == aid
    ids = {a["id"] for a in client.get("/v1/animations", params={"limit": 200}).json()["data"]}
    assert {aid, done_grid["created"]["id"]} <= ids
    _problem(client.get("/v1/animations", params={"limit": 0}), 422)
    assert (srv.data_dir / "blobs/animations" / aid / "stream.mwv").exists()
    assert client.delete(f"/v1/animations/{aid}").status_code == 204
    _problem(client.get(f"/v1/animations/{aid}"), 404)
    _problem(client.delete(f"/v1/animations/{aid}"), 404)
    assert not (srv.data_dir / "blobs/animations" / aid).exists()


# -- bad input: clear 4xx at upload, or a failed job; nothing stored before is harmed -----


def _truncated_glb(tmp_path: Path) -> bytes:
    from codec.io import write_animation

    write_animation(grid_animation(nx=4, ny=4, frames=5), tmp_path / "a.glb")
    data = (tmp_path / "a.glb").read_bytes()
    assert data[:4] == b"glTF"
    return data[: len(data) // 2]


def _stored(srv: Server) -> dict[str, str]:
    root = srv.data_dir / "blobs"
    return {str(p.relative_to(root)): _sha(p.read_bytes()) for p in root.rglob("*") if p.is_file()}


@needs_codec
def test_rejected_uploads(
    srv: Server, client: httpx.Client, done_grid: dict[str, Any], tmp_path: Path
) -> None:
    deadline = time.monotonic() + 10  # a finished job's upload goes just after "done"
    while list((srv.data_dir / "blobs/animations").glob("*/upload")):
        assert time.monotonic() < deadline, "uploads of finished jobs stay"
        time.sleep(0.05)
    before_files = _stored(srv)
    before_count = client.get("/v1/animations").json()["count"]
    frame = obj_frames(grid_animation(nx=3, ny=3, frames=1))[0][1]
    cases: list[tuple[httpx.Response, int, str]] = [
        (upload(client, [("g.glb", np.random.default_rng(0).bytes(5000))]), 422, "glTF magic"),
        (upload(client, [("t.glb", _truncated_glb(tmp_path))]), 422, "truncated"),
        (upload(client, [("evil.zip", zip_bytes([("../../escape.obj", frame)]))]), 422,
         "unsafe entry path '../../escape.obj'"),
        (upload(client, [("abs.zip", zip_bytes([("/etc/x.obj", frame)]))]), 422, "unsafe"),
        (upload(client, [("n.zip", b"PK\x03\x04 not really a zip")]), 422, "not a valid zip"),
        (upload(client, [("e.zip", zip_bytes([("readme.txt", b"hi")]))]), 422, "no .obj"),
        (upload(client, [("x.fbx", b"data")]), 415, "unsupported file type '.fbx'"),
        (upload(client, [("a.obj", frame), ("b.glb", b"x")]), 415, "must all be .obj"),
        (upload(client, [("a.obj", frame), ("a.obj", frame)]), 422, "same file name"),
        (upload(client, [("c.pc2", b"POINTCACHE2\0" + b"\0" * 20)]), 422, "needs a 'mesh'"),
        (upload(client, [("a.obj", frame)], mesh=("m.obj", frame)), 422, "only used with"),
        (upload(client, [("a.obj", frame)], bpvf=2, kg=1), 422, "bpvf or kg, not both"),
        (upload(client, [("a.obj", frame)], scheme="3,1"), 422, "scheme must be one of"),
        (upload(client, [("a.obj", frame)], levels=-1), 422, "levels"),
        (upload(client, [("a.obj", frame)], bpvf="fast"), 422, "bpvf"),
        (upload(client, [("a.obj", frame)], color="red"), 422, "unknown form field 'color'"),
        (upload(client, [("empty.obj", b"")]), 422, "empty file"),
        (client.post("/v1/animations", data={"bpvf": "2"}), 415, "multipart/form-data"),
        (client.post("/v1/animations", files=[("mesh", ("m.obj", frame))]), 422,
         "'file' is required"),
        (client.post("/v1/animations", content=b"--xx\r\ngarbage",
                     headers={"content-type": "multipart/form-data; boundary=xx"}), 400,
         "malformed"),
        (client.post("/v1/animations", content=b"{}",
                     headers={"content-type": "application/json"}), 415, "multipart"),
    ]  # fmt: skip
    for r, status, needle in cases:
        _problem(r, status, needle)
    assert client.get("/v1/animations").json()["count"] == before_count
    assert _stored(srv) == before_files  # no partial upload left, nothing overwritten
    assert temp_files(srv) == []


@needs_codec
def test_unreadable_content_fails_the_job(client: httpx.Client, done_grid: dict[str, Any]) -> None:
    anim = grid_animation(nx=4, ny=5, frames=4)
    frames = obj_frames(anim)
    # frame 3 has different connectivity
    other = grid_animation(nx=5, ny=4, frames=1).faces.as_lists()
    frames[2] = (frames[2][0], frames[2][1].split(b"\nf ")[0] + b"\n" +
                 b"".join(b"f " + " ".join(str(i + 1) for i in f).encode() + b"\n"
                          for f in other))  # fmt: skip
    r = upload(client, frames)
    assert r.status_code == 202, r.text
    st = wait_job(client, r.json()["id"])
    assert st["status"] == "failed" and "frame_3.obj" in st["error"], st
    assert "/" not in st["error"].split(":")[0]  # names the user's file, not a server path
    _problem(client.get(f"/v1/animations/{r.json()['id']}/manifest"), 409, "failed")

    nan = obj_frames(anim)
    lines = nan[1][1].decode().splitlines()
    lines[3] = "v 0.5 nan 0.0"
    nan[1] = (nan[1][0], ("\n".join(lines) + "\n").encode())
    r = upload(client, nan)
    st = wait_job(client, r.json()["id"])
    assert st["status"] == "failed", st
    assert "frame_2.obj" in st["error"] or "non-finite" in st["error"], st

    one = upload(client, [("lonely.zip", zip_bytes([("1.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 9\n")]))])
    st = wait_job(client, one.json()["id"])
    assert st["status"] == "failed" and "1.obj" in st["error"], st
    # the earlier animation is untouched
    aid = done_grid["created"]["id"]
    assert client.get(f"/v1/animations/{aid}").json()["status"] == "done"


def test_oversize_body_413(srv: Server) -> None:
    with srv.client(key=OTHER_KEY) as small:
        r = upload(small, [("big.obj", b"v 0 0 0\n" * (OTHER_CAP // 8 + 10))])
        _problem(r, 413, f"limit of {OTHER_CAP} bytes")
    with srv.client() as c:
        before = c.get("/v1/animations").json()["count"]
    # Declared too large: answered before the body is sent.
    head = (
        "POST /v1/animations HTTP/1.1\r\nHost: x\r\n"
        f"Authorization: Bearer {KEY}\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        f"Content-Length: {50 * CAP}\r\n\r\n"
    ).encode()
    with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
        s.sendall(head + b"--b\r\n")
        answer = s.recv(65536)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    # Chunked, no length: answered once the cap is passed, while the client is still sending.
    with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
        s.sendall(head.replace(f"Content-Length: {50 * CAP}".encode(),
                               b"Transfer-Encoding: chunked"))  # fmt: skip
        body = b'--b\r\nContent-Disposition: form-data; name="file"; filename="a.obj"\r\n\r\n'
        block = b"v 0 0 0\n" * 8192
        sent = 0
        s.sendall(b"%x\r\n%s\r\n" % (len(body), body))
        while sent <= CAP + len(block):
            s.sendall(b"%x\r\n%s\r\n" % (len(block), block))
            sent += len(block)
        answer = s.recv(65536)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    with srv.client() as c:
        assert c.get("/v1/animations").json()["count"] == before
    assert temp_files(srv) == []


# -- a real sequence ------------------------------------------------------------------------


@needs_codec
def test_real_walking_cat(client: httpx.Client) -> None:
    from codec.coder import decode
    from codec.io import read_obj_frames
    from codec.metrics import kg_error

    paths = real_sequence("walking-cat")
    r = upload(client, [(p.name, p.read_bytes()) for p in paths], kg=1.0, levels=3)
    assert r.status_code == 202, r.text
    st = wait_job(client, r.json()["id"], timeout=120)
    assert st["status"] == "done", st
    assert (st["vertices"], st["faces"], st["frames"]) == (1297, 1285, 35)
    man = client.get(f"/v1/animations/{st['id']}/manifest").json()
    prefix = b""
    for lev in man["levels"]:
        prefix += client.get(lev["url"]).content
        assert decode(prefix).frames == lev["frames"] == 35  # 1.2: each layer, every frame
    original = read_obj_frames(paths)
    kg = kg_error(original.positions, decode(prefix).positions)
    assert kg == pytest.approx(st["kg"], rel=1e-6)
    assert kg < 2.0


@needs_codec
def test_every_upload_format_encodes(client: httpx.Client, tmp_path: Path) -> None:
    from codec.io import write_animation

    anim = grid_animation(nx=5, ny=6, frames=7, seed=9)
    write_animation(anim, tmp_path / "a.glb")
    write_animation(anim, tmp_path / "a.pc2")
    frames = obj_frames(anim)
    uploads = {
        "glb": upload(client, [("a.glb", (tmp_path / "a.glb").read_bytes())], levels=2),
        "zip": upload(client, [("frames.zip", zip_bytes(frames))], levels=2, fps=12),
        "pc2": upload(client, [("a.pc2", (tmp_path / "a.pc2").read_bytes())],
                      mesh=frames[0], levels=2),
        "npz": upload(client, [npz_upload(anim, tmp_path)], levels=2),
    }  # fmt: skip
    for fmt, r in uploads.items():
        assert r.status_code == 202, (fmt, r.text)
    for fmt, r in uploads.items():
        st = wait_job(client, r.json()["id"])
        assert st["status"] == "done", (fmt, st)
        assert (st["vertices"], st["faces"], st["frames"]) == (30, anim.faces.count, 7), fmt
    assert wait_job(client, uploads["zip"].json()["id"])["fps"] == pytest.approx(12.0)


@needs_codec
def test_open_server_on_loopback(tmp_path: Path) -> None:
    """No key configured: no authentication, loopback only, and the log says so."""
    with running_server(tmp_path / "data") as open_srv, open_srv.client(key=None) as c:
        assert "running OPEN" in open_srv.log() and "loopback" in open_srv.log()
        assert c.get("/readyz").json()["open_mode"] is True
        r = upload(c, obj_frames(grid_animation(nx=3, ny=4, frames=3)), levels=1)
        assert r.status_code == 202 and r.json()["read_token"]
        assert wait_job(c, r.json()["id"])["status"] == "done"
        assert c.get("/v1/animations").json()["count"] == 1


@needs_codec
def test_point_cloud_decodes_to_every_format_or_a_clear_4xx(
    client: httpx.Client, tmp_path: Path
) -> None:
    """An animation without faces: pc2 and obj decode; glb is a glTF of POINTS or a 422 that
    says why, never a 500."""
    from codec.io import read_animation

    anim = grid_animation(nx=4, ny=5, frames=6, seed=11)
    frames = [(f"p_{t + 1}.obj", obj_text(anim.positions[t], [])) for t in range(6)]
    r = upload(client, frames, kg=1.0, levels=1)
    assert r.status_code == 202, r.text
    st = wait_job(client, r.json()["id"])
    assert st["status"] == "done" and st["faces"] == 0, st
    url = f"/v1/animations/{st['id']}/decoded"
    pc2 = client.get(url, params={"format": "pc2"})
    assert pc2.status_code == 200 and pc2.content.startswith(b"POINTCACHE2\0")
    assert client.get(url, params={"format": "obj"}).status_code == 200
    glb = client.get(url, params={"format": "glb"})
    if glb.status_code == 200:
        (tmp_path / "p.glb").write_bytes(glb.content)
        back = read_animation(tmp_path / "p.glb")
        assert back.positions.shape == (6, 20, 3) and back.faces.count == 0
    else:
        _problem(glb, 422, "no faces (a point cloud)")
        assert "format=pc2" in glb.json()["detail"]
