"""Hostile clients against a real server process over loopback: slow headers and bodies,
oversized headers, idle and many connections, a request flood from one key. Throughout, /healthz
and another key's stream keep answering (`_others_answer`)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from service.ratelimit import RateLimiter
from service.settings import key_id
from tests.service_helpers import (
    KEY,
    OTHER_KEY,
    Server,
    grid_animation,
    needs_codec,
    obj_frames,
    running_server,
    upload,
)

pytestmark = needs_codec

HEADER_TIMEOUT = 1.5
BODY_TIMEOUT = 1.5
MAX_HEADER = 8192
MAX_CONNECTIONS = 48
RATE, BURST = 5, 20


@pytest.fixture(scope="module", params=["embedded", "postgres"])
def srv(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[Server, str]]:
    """A server with small limits: the embedded default, and with its metadata in PostgreSQL
    (the scale-out configuration's database; skipped when no server answers)."""
    data = tmp_path_factory.mktemp("hostile") / "data"
    stack = contextlib.ExitStack()
    extra: dict[str, str] = {}
    if request.param == "postgres":
        from tests.pg_helpers import fresh_database

        extra["database_url"] = stack.enter_context(fresh_database())
    with stack, running_server(
        data,
        **extra,
        api_keys=f"{KEY},{OTHER_KEY}",
        rate_limit_per_s=str(RATE),
        rate_limit_burst=str(BURST),
        header_timeout_s=str(HEADER_TIMEOUT),
        body_timeout_s=str(BODY_TIMEOUT),
        keep_alive_s="1",
        max_header_bytes=str(MAX_HEADER),
        max_connections=str(MAX_CONNECTIONS),
        key_limits=json.dumps({key_id(OTHER_KEY): {"rate_limit_per_s": 0}}),  # unlimited
    ) as server:
        with server.client(OTHER_KEY) as c:
            frames = obj_frames(grid_animation(6, 8, frames=8))
            aid = upload(c, frames, kg=2.0, levels=2).json()["id"]
            deadline = time.monotonic() + 120
            while (st := c.get(f"/v1/animations/{aid}").json()["status"]) not in ("done", "failed"):
                assert time.monotonic() < deadline, st
                time.sleep(0.5)  # within OTHER_KEY's rate (wait_job polls faster)
            assert st == "done"
        yield server, aid


def _others_answer(server: Server, aid: str, within: float = 5.0) -> None:
    """/healthz and OTHER_KEY's level 0 answer 200, each within `within` seconds, on fresh
    connections."""
    for path, key in (("/healthz", None), (f"/v1/animations/{aid}/levels/0", OTHER_KEY)):
        t0 = time.monotonic()
        with server.client(key) as c:
            r = c.get(path)
        assert r.status_code == 200, (path, r.status_code, r.text)
        assert time.monotonic() - t0 < within, (path, time.monotonic() - t0)


def _connect(server: Server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    return s


def _read_until_closed(s: socket.socket, timeout: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and when it closed."""
    t0 = time.monotonic()
    s.settimeout(timeout)
    out = b""
    with contextlib.suppress(ConnectionResetError):
        while chunk := s.recv(65536):
            out += chunk
    return out, time.monotonic() - t0


def test_slow_headers_get_408_and_the_others_keep_answering(srv: tuple[Server, str]) -> None:
    server, aid = srv
    s = _connect(server)
    t0 = time.monotonic()
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    closed = False
    for i in range(40):  # one header line every 0.2 s: never complete
        try:
            s.sendall(f"X-Drip-{i}: {i}\r\n".encode())
        except (BrokenPipeError, ConnectionResetError):
            closed = True
            break
        if i % 4 == 0:
            _others_answer(server, aid)
        time.sleep(0.2)
        if time.monotonic() - t0 > HEADER_TIMEOUT + 1.0:
            break
    out, _ = _read_until_closed(s, 5.0)
    elapsed = time.monotonic() - t0
    s.close()
    assert out.startswith(b"HTTP/1.1 408 "), out[:200]
    assert b"did not arrive in time" in out
    assert HEADER_TIMEOUT - 0.2 < elapsed < HEADER_TIMEOUT + 3.0 or closed


def test_silent_connections_are_closed(srv: tuple[Server, str]) -> None:
    server, aid = srv
    socks = [_connect(server) for _ in range(20)]
    _others_answer(server, aid)
    t0 = time.monotonic()
    for s in socks:
        out, _ = _read_until_closed(s, HEADER_TIMEOUT + 3.0)
        assert out == b""  # closed without an answer: it asked nothing
        s.close()
    assert time.monotonic() - t0 < HEADER_TIMEOUT + 3.0


def test_many_idle_connections_cannot_lock_others_out(srv: tuple[Server, str]) -> None:
    server, aid = srv
    socks = [_connect(server) for _ in range(3 * MAX_CONNECTIONS)]
    try:
        time.sleep(0.3)  # all accepted by now
        _others_answer(server, aid)
        closed = 0
        for s in socks:
            s.settimeout(0.05)
            try:
                closed += s.recv(1) == b""
            except TimeoutError:
                pass
            except ConnectionResetError:
                closed += 1
        # the oldest idle ones made room; at most MAX_CONNECTIONS stay open
        assert closed >= 2 * MAX_CONNECTIONS - 4, closed
    finally:
        for s in socks:
            s.close()


def test_slow_body_gets_408_and_no_upload_is_kept(srv: tuple[Server, str]) -> None:
    server, aid = srv
    with server.client(KEY) as c:
        before = c.get("/v1/animations").json()
    boundary = "hostileboundary"
    head = (
        f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.obj\"\r\n"
        "Content-Type: application/octet-stream\r\n\r\nv 0 0 0\nv 1 0 0\n"
    ).encode()
    s = _connect(server)
    s.sendall(
        b"POST /v1/animations HTTP/1.1\r\nHost: x\r\n"
        + f"Authorization: Bearer {KEY}\r\n".encode()
        + f"Content-Type: multipart/form-data; boundary={boundary}\r\n".encode()
        + b"Content-Length: 100000\r\n\r\n"
        + head
    )
    t0 = time.monotonic()
    _others_answer(server, aid)
    out, _ = _read_until_closed(s, BODY_TIMEOUT + 5.0)
    elapsed = time.monotonic() - t0
    s.close()
    assert out.startswith(b"HTTP/1.1 408 "), out[:300]
    assert b"request body" in out
    assert BODY_TIMEOUT - 0.2 < elapsed < BODY_TIMEOUT + 3.0
    with server.client(KEY) as c:
        assert c.get("/v1/animations").json() == before
    _others_answer(server, aid)


def test_a_body_that_keeps_coming_is_not_cut(srv: tuple[Server, str]) -> None:
    """Silence, not duration, is limited: a body sent in pieces 0.5 s apart over longer
    than the timeout is read to the end (answered 401 here: no key, drained first)."""
    server, _ = srv
    s = _connect(server)
    s.sendall(b"POST /v1/animations HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n"
              b"Content-Length: 8\r\n\r\n")  # fmt: skip
    for _ in range(8):
        time.sleep(BODY_TIMEOUT / 3)
        s.sendall(b"x")
    out, _ = _read_until_closed(s, 5.0)
    s.close()
    assert out.startswith(b"HTTP/1.1 401 "), out[:200]


def test_oversized_headers_get_431(srv: tuple[Server, str]) -> None:
    server, aid = srv
    with server.client(None) as c:
        ok = c.get("/healthz", headers={"X-Fill": "a" * (MAX_HEADER - 200)})
        assert ok.status_code == 200
    s = _connect(server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Fill: " + b"a" * (4 * MAX_HEADER))
    out, _ = _read_until_closed(s, 5.0)
    s.close()
    assert out.startswith(b"HTTP/1.1 431 "), out[:200]
    assert f"exceed {MAX_HEADER} bytes".encode() in out
    _others_answer(server, aid)


def test_idle_keep_alive_connection_is_closed(srv: tuple[Server, str]) -> None:
    server, _ = srv
    s = _connect(server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    out, elapsed = _read_until_closed(s, 5.0)
    s.close()
    assert out.startswith(b"HTTP/1.1 200 ")
    assert elapsed < 3.0  # keep_alive_s = 1


def test_a_flood_from_one_key_gets_429_and_the_others_keep_answering(
    srv: tuple[Server, str],
) -> None:
    server, aid = srv
    statuses: list[int] = []
    retry_after: list[str] = []
    stop = threading.Event()

    def flood() -> None:
        with server.client(KEY) as c:
            while not stop.is_set():
                r = c.get("/v1/animations")
                statuses.append(r.status_code)
                if r.status_code == 429:
                    retry_after.append(r.headers.get("retry-after", ""))
                    assert r.headers["content-type"] == "application/problem+json"
                    assert "rate limit" in r.json()["detail"]

    threads = [threading.Thread(target=flood) for _ in range(3)]
    for t in threads:
        t.start()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            _others_answer(server, aid)
            time.sleep(0.3)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
    assert statuses.count(200) >= BURST  # the burst, then about RATE per second
    assert statuses.count(200) <= BURST + RATE * 6
    assert statuses.count(429) > 50
    assert set(statuses) == {200, 429}
    assert all(v.isdigit() and 1 <= int(v) <= 2 for v in retry_after), set(retry_after)
    time.sleep(1.1)  # Retry-After later the key is served again
    with server.client(KEY) as c:
        assert c.get("/v1/animations").status_code == 200


def test_a_key_with_its_own_rate_limit(srv: tuple[Server, str]) -> None:
    """OTHER_KEY's `rate_limit_per_s` of 0 in MESHWAVE_KEY_LIMITS: never limited."""
    server, aid = srv
    with server.client(OTHER_KEY) as c:
        codes = {c.get(f"/v1/animations/{aid}").status_code for _ in range(3 * BURST)}
    assert codes == {200}


def test_rate_limiter_buckets() -> None:
    now = [0.0]
    lim = RateLimiter(max_buckets=3, clock=lambda: now[0])
    assert [lim.take("a", 2.0, 3) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert lim.take("a", 2.0, 3) == pytest.approx(0.5)  # empty: one token in 1/rate s
    assert lim.take("b", 2.0, 3) == 0.0  # another caller has its own bucket
    now[0] = 0.5
    assert lim.take("a", 2.0, 3) == 0.0
    now[0] = 100.0  # every bucket refilled: forgotten as they are met, at most 3 kept
    for i in range(10):
        lim.take(f"c{i}", 2.0, 3)
    assert len(lim) <= 3
