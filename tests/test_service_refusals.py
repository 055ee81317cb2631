"""Refusals of large uploads are readable by every client: curl (with and without
`Expect: 100-continue`, chunked), httpx and Python's urllib (which writes its whole body before
reading and asks for `Connection: close`) all get the 401/403/413/415 with its problem+json
body instead of "connection reset by peer"; the draining that makes this work is bounded."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.refusals import DRAIN_MAX_BYTES
from service.settings import key_id
from tests.service_helpers import KEY, OTHER_KEY, Server, running_server

SMALL_CAP = 100_000
BIG = 2 * 1024 * 1024  # the reported case: a 2 MB upload
BOUNDARY = "refusal-test-boundary"


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    limits = {key_id(OTHER_KEY): {"max_upload_bytes": SMALL_CAP}}
    with running_server(
        tmp_path_factory.mktemp("refusals") / "data",
        workers=1,
        api_keys=f"{KEY},{OTHER_KEY}",
        key_limits=json.dumps(limits),
        max_upload_bytes=str(64 << 20),
    ) as s:
        yield s


@pytest.fixture(scope="module")
def big_obj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("big") / "big.obj"
    path.write_bytes(b"v 0.000000 0.000000 0.000000\n" * (BIG // 29 + 1))
    return path


def _multipart(data: bytes, name: str = "big.obj") -> bytes:
    return (
        (
            f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + data
        + f"\r\n--{BOUNDARY}--\r\n".encode()
    )


# (what, headers, content type, expected status, words in the detail)
CASES: list[tuple[str, dict[str, str], str, int, str]] = [
    ("no key", {}, "multipart", 401, "API key is required"),
    ("bad key", {"Authorization": "Bearer not-a-configured-key"}, "multipart", 401,
     "invalid API key"),
    ("over the key's cap", {"Authorization": f"Bearer {OTHER_KEY}"}, "multipart", 413,
     f"limit of {SMALL_CAP} bytes"),
    ("not multipart", {"Authorization": f"Bearer {KEY}"}, "application/octet-stream", 415,
     "multipart/form-data"),
]  # fmt: skip


def _check(status: int, ctype: str, body: bytes, want: int, needle: str) -> None:
    assert status == want, (status, body[:300])
    assert ctype.startswith("application/problem+json"), ctype
    problem = json.loads(body)
    assert problem["status"] == want and needle in problem["detail"], problem


def _ctype(kind: str) -> str:
    return f"multipart/form-data; boundary={BOUNDARY}" if kind == "multipart" else kind


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_urllib_reads_the_refusal(srv: Server, big_obj: Path, case: Any) -> None:
    _, headers, kind, want, needle = case
    req = urllib.request.Request(
        srv.url + "/v1/animations",
        data=_multipart(big_obj.read_bytes()),
        headers={**headers, "Content-Type": _ctype(kind)},
        method="POST",
    )
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=30)
    _check(err.value.code, err.value.headers["content-type"], err.value.read(), want, needle)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_httpx_reads_the_refusal(srv: Server, big_obj: Path, case: Any) -> None:
    _, headers, kind, want, needle = case
    with httpx.Client(base_url=srv.url, timeout=30) as client:
        body = _multipart(big_obj.read_bytes())
        r = client.post("/v1/animations", content=body,
                        headers={**headers, "Content-Type": _ctype(kind)})  # fmt: skip
        _check(r.status_code, r.headers["content-type"], r.content, want, needle)
        # the same connection goes on serving (the refused body was consumed)
        assert client.get("/healthz").status_code == 200


CURL_MODES = {
    "expect": [],  # curl's default for a body over 1 MiB: Expect: 100-continue
    "no-expect": ["-H", "Expect:"],
    "chunked": ["-H", "Transfer-Encoding: chunked", "-H", "Expect:"],
}


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
@pytest.mark.parametrize("mode", sorted(CURL_MODES))
@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_curl_reads_the_refusal(
    srv: Server, big_obj: Path, tmp_path: Path, case: Any, mode: str
) -> None:
    _, headers, kind, want, needle = case
    out = tmp_path / "body"
    cmd = ["curl", "-sS", "-o", str(out), "-w", "%{http_code} %{content_type}",
           "--max-time", "30", *CURL_MODES[mode]]  # fmt: skip
    for k, v in headers.items():
        cmd += ["-H", f"{k}: {v}"]
    if kind == "multipart":
        cmd += ["-F", f"file=@{big_obj}"]
    else:
        cmd += ["-H", f"Content-Type: {kind}", "--data-binary", f"@{big_obj}"]
    t0 = time.monotonic()
    r = subprocess.run([*cmd, srv.url + "/v1/animations"], capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr  # no "connection reset", no "broken pipe"
    code, _, ctype = r.stdout.partition(" ")
    _check(int(code), ctype, out.read_bytes(), want, needle)
    if mode == "expect":  # answered before curl's 1 s wait for "100 Continue" ran out
        assert time.monotonic() - t0 < 1.0


def test_403_readable_by_every_client(srv: Server) -> None:
    url = srv.url + "/v1/animations/someid/manifest?token=1.bad"
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(url, timeout=10)
    _check(err.value.code, err.value.headers["content-type"], err.value.read(), 403, "invalid")
    r = httpx.get(url, timeout=10)
    _check(r.status_code, r.headers["content-type"], r.content, 403, "invalid")
    if shutil.which("curl"):
        c = subprocess.run(["curl", "-sS", "-w", "\n%{http_code}", url], capture_output=True,
                           text=True, timeout=30)  # fmt: skip
        body, _, code = c.stdout.rpartition("\n")
        assert code == "403" and "invalid" in json.loads(body)["detail"]


def test_draining_is_bounded(srv: Server) -> None:
    """A keyless client that goes on sending is answered and cut off after the drain bound,
    not read forever."""
    head = (
        "POST /v1/animations HTTP/1.1\r\nHost: x\r\n"
        f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()
    block = b"v 0 0 0\n" * 8192  # 64 KiB
    chunk = b"%x\r\n%s\r\n" % (len(block), block)
    sent = 0
    with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
        s.sendall(head)
        with pytest.raises(OSError):  # reset or broken pipe once the server has given up
            while sent < 4 * DRAIN_MAX_BYTES:
                s.sendall(chunk)
                sent += len(block)
        assert sent < 2 * DRAIN_MAX_BYTES, sent
    with httpx.Client(base_url=srv.url) as c:
        assert c.get("/readyz").json()["status"] == "ready"
