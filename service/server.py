"""Run the service under uvicorn (`python -m service.server`, or `meshwave serve`)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import re
import resource
import sys
import time
from pathlib import Path
from typing import Any

import h11
import uvicorn
from pydantic import ValidationError
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.app import create_app
from service.settings import Settings, describe_errors, is_loopback

log = logging.getLogger("meshwave.service")


class _RedactTokens(logging.Filter):
    """Keep read tokens out of the access log."""

    _pat = re.compile(r"(token=)[^&\s\"]+")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(
                self._pat.sub(r"\1REDACTED", a) if isinstance(a, str) else a for a in record.args
            )
        return True


_TIMEOUT_408 = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/problem+json\r\n"
    b"connection: close\r\ncontent-length: %d\r\n\r\n%s"
)
_TOO_LARGE_431 = (
    b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-type: application/problem+json"
    b"\r\nconnection: close\r\ncontent-length: %d\r\n\r\n%s"
)


def _raw_problem(template: bytes, status: int, title: str, detail: str) -> bytes:
    body = json.dumps({"type": "about:blank", "title": title, "status": status,
                       "detail": detail}).encode()  # fmt: skip
    return template % (len(body), body)


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with the limits a public server needs (class attributes, set
    from the settings by `guarded_protocol`):

    * `header_timeout_s`: a request line and headers must be complete this long after the
      connection opened or after their first byte (a keep-alive connection): else 408 and
      closed (slowloris). A connection that sends nothing is closed at the same deadline;
    * `body_timeout_s`: the longest silence while a request body arrives (else 408, closed;
      the time the server itself holds reading paused does not count);
    * `max_header_bytes`: request line + headers beyond this: 431 and closed;
    * `max_connections`: a connection opened beyond this closes the longest-idle connection
      (no request in progress), so idle sockets cannot lock out new clients.
    """

    header_timeout_s = 10.0
    body_timeout_s = 30.0
    max_header_bytes = 32 << 10
    max_connections = 1000

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._guard: asyncio.TimerHandle | None = None
        self._guard_kind = ""
        self._head_bytes = 0
        self._tail = b""
        self._idle_since = time.monotonic()

    # timers
    def _arm(self, kind: str, seconds: float) -> None:
        if self._guard is not None and self._guard_kind == kind and kind == "header":
            return  # the header deadline is not pushed back by more header bytes
        self._disarm()
        self._guard_kind = kind
        self._guard = self.loop.call_later(seconds, self._expired, kind)

    def _disarm(self) -> None:
        if self._guard is not None:
            self._guard.cancel()
            self._guard = None
            self._guard_kind = ""

    def _expired(self, kind: str) -> None:
        self._guard = None
        self._guard_kind = ""
        if self.transport.is_closing():
            return
        if kind == "body" and self.flow.read_paused:  # the server is the slow one: wait on
            self._arm("body", self.body_timeout_s)
            return
        if kind == "header" and self._head_bytes == 0 and self.conn.their_state is h11.IDLE:
            self.transport.close()  # nothing sent: just close
            return
        if self.cycle is None or not self.cycle.response_started:
            what = "request line and headers" if kind == "header" else "request body"
            limit = self.header_timeout_s if kind == "header" else self.body_timeout_s
            detail = (f"the {what} did not arrive in time ({limit:g} s "
                      f"{'allowed' if kind == 'header' else 'of silence allowed'})")  # fmt: skip
            self.transport.write(_raw_problem(_TIMEOUT_408, 408, "Request Timeout", detail))
        self.transport.close()

    # protocol events
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._evict_idle()
        self._arm("header", self.header_timeout_s)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:  # (more of) a request line and headers
            seen = self._tail + data
            end = seen.find(b"\r\n\r\n")
            self._head_bytes += len(data) if end < 0 else end + 4 - len(self._tail)
            self._tail = seen[-3:]
            if self._head_bytes > self.max_header_bytes:
                self._disarm()
                detail = f"request line and headers exceed {self.max_header_bytes} bytes"
                self.transport.write(
                    _raw_problem(_TOO_LARGE_431, 431, "Request Header Fields Too Large", detail)
                )
                self.transport.close()
                return
            self._arm("header", self.header_timeout_s)
        super().data_received(data)
        if self.transport.is_closing():
            self._disarm()
            return
        state = self.conn.their_state
        if state is not h11.IDLE:
            self._head_bytes, self._tail = 0, b""
        if state is h11.SEND_BODY:
            self._arm("body", self.body_timeout_s)  # reset by every chunk of the body
        elif state is not h11.IDLE:
            self._disarm()

    def on_response_complete(self) -> None:
        self._idle_since = time.monotonic()
        super().on_response_complete()
        if self.conn.their_state is h11.IDLE:
            self._disarm()  # the keep-alive timeout governs until the next request starts

    def _idle(self) -> bool:
        return self.conn.their_state is h11.IDLE and (
            self.cycle is None or self.cycle.response_complete
        )

    def _evict_idle(self) -> None:
        if len(self.connections) <= self.max_connections:
            return
        idle = [c for c in self.connections
                if isinstance(c, GuardedH11Protocol) and c is not self and c._idle()]  # fmt: skip
        if idle:
            victim = min(idle, key=lambda c: c._idle_since)
            victim._disarm()
            victim.transport.close()


def guarded_protocol(settings: Settings) -> type[GuardedH11Protocol]:
    """`GuardedH11Protocol` with the limits of `settings` (max_connections capped at half the
    process's open-file limit, so that the server keeps descriptors for its own files)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    cap = settings.max_connections if soft == resource.RLIM_INFINITY else min(
        settings.max_connections, max(8, soft // 2)
    )
    attrs = {
        "header_timeout_s": settings.header_timeout_s,
        "body_timeout_s": settings.body_timeout_s,
        "max_header_bytes": settings.max_header_bytes,
        "max_connections": cap,
    }
    return type("GuardedH11Protocol", (GuardedH11Protocol,), attrs)


class GracefulServer(uvicorn.Server):
    """uvicorn's server, whose first SIGTERM/SIGINT also starts draining the job runner at
    once (no new job is claimed; running ones may finish within the grace period) while
    uvicorn stops accepting connections and lets the requests in flight finish within the
    same period (`timeout_graceful_shutdown`); the lifespan's shutdown then stops what is
    still running and gives its jobs back to the queue (service/jobs/runner.py `stop`)."""

    def __init__(self, config: uvicorn.Config, app: Any, grace_s: float) -> None:
        super().__init__(config)
        self.app = app
        self.grace_s = grace_s

    def handle_exit(self, sig: int, frame: Any) -> None:
        first = not self.should_exit
        super().handle_exit(sig, frame)
        services = getattr(self.app.state, "services", None)
        if services is None:
            return
        if first:
            log.info("signal %d: stopping; requests in flight and running jobs have %g s "
                     "(MESHWAVE_SHUTDOWN_GRACE_S)", sig, self.grace_s)  # fmt: skip
            services.runner.drain(time.monotonic() + self.grace_s)
        else:  # a second signal: no more waiting for jobs
            services.runner.drain(time.monotonic())


def load_settings(data_dir: Path | None = None, workers: int | None = None) -> Settings:
    """Settings from the environment plus overrides; exits with the reasons when invalid."""
    overrides: dict[str, object] = {}
    if data_dir is not None:
        overrides["data_dir"] = Path(data_dir)
    if workers is not None:
        overrides["workers"] = workers
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        lines = describe_errors(exc)
        for field in overrides:  # an override came from the command line, not the environment
            env = f"MESHWAVE_{field.upper()}"
            lines = [f"--{field.replace('_', '-')}" + ln[len(env) :] if ln.startswith(env) else ln
                     for ln in lines]  # fmt: skip
        raise SystemExit("meshwave: invalid settings:\n  " + "\n  ".join(lines)) from None


def check_bind(host: str, settings: Settings) -> None:
    """Refuse a non-loopback address when no API key is configured."""
    if settings.open_mode and not is_loopback(host):
        raise SystemExit(
            f"meshwave: refusing to listen on {host!r} without API keys; set MESHWAVE_API_KEYS "
            "or bind to 127.0.0.1"
        )


def run(host: str, port: int, data_dir: Path | None, workers: int | None) -> None:
    """Start the service with uvicorn; blocks until it stops."""
    settings = load_settings(data_dir, workers)
    check_bind(host, settings)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s"
    )
    if settings.open_mode:
        log.warning(
            "no API keys configured (MESHWAVE_API_KEYS): running OPEN, without authentication; "
            "listening on loopback %s only",
            host,
        )
    else:
        log.info(
            "API keys configured: %d (ids %s)", len(settings.api_keys), ", ".join(settings.key_ids)
        )
    log.info(
        "data directory %s, %d encoder worker(s)", settings.data_dir.resolve(), settings.workers
    )
    logging.getLogger("uvicorn.access").addFilter(_RedactTokens())
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        log_level=settings.log_level,
        # in-flight requests (uploads, streaming downloads) get this long after SIGTERM
        timeout_graceful_shutdown=math.ceil(settings.shutdown_grace_s),
        http=guarded_protocol(settings),
        timeout_keep_alive=settings.keep_alive_s,  # type: ignore[arg-type]
        # h11's own bound, a backstop above ours (ours answers 431 first)
        h11_max_incomplete_event_size=2 * settings.max_header_bytes,
    )
    server = GracefulServer(config, app, settings.shutdown_grace_s)
    server.run()
    if not server.started:  # start-up failed (uvicorn.run exits so too)
        sys.exit(3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m service.server", description=__doc__)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", type=Path, default=None)
    p.add_argument("--workers", type=int, default=None, help="encoder worker processes")
    args = p.parse_args(argv)
    run(args.host, args.port, args.data_dir, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
