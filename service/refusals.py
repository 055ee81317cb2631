"""Refusals every HTTP client can read: drain a refused request's body (bounded) first.

A request refused before its body was read (401 without a key, 413, 415, 429, ...) leaves the
body in flight. Closing the connection on unread data makes the kernel send a TCP reset, and a
client that writes its whole body before reading (Python's urllib, which also asks for
`Connection: close`; httpx; a browser's fetch) then gets "connection reset by peer" instead of
the problem+json answer. So before an error response starts, this middleware reads and drops
the rest of the body, up to `max_bytes` and `max_seconds` (with `idle_s` between chunks):

* `Expect: 100-continue` with nothing read yet (curl for bodies over 1 MiB): no drain; the
  answer goes out at once, before any "100 Continue", and the client never sends the body;
* a declared `Content-Length` beyond the bound: no drain (it could not finish), the answer at
  once with `Connection: close`;
* otherwise (the body already started, chunked, or a bounded length): drained, then
  answered; if the bound or the idle time is reached first, answered with `Connection: close`.

Only non-GET requests with a body are wrapped: the streaming hot path pays nothing.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

DRAIN_MAX_BYTES = 32 << 20
"""Most body bytes read and dropped to deliver one refusal."""
DRAIN_MAX_S = 10.0
"""Most time spent draining one refused body, seconds."""
DRAIN_IDLE_S = 1.0
"""A client silent this long while its refused body drains is given the answer anyway."""
_NO_BODY = frozenset({"GET", "HEAD", "OPTIONS"})


class DrainRefusedBodies:
    """ASGI middleware: see the module docstring."""

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int = DRAIN_MAX_BYTES,
        max_seconds: float = DRAIN_MAX_S,
        idle_s: float = DRAIN_IDLE_S,
    ) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        self.idle_s = idle_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in _NO_BODY:
            await self.app(scope, receive, send)
            return
        declared: int | None = None
        chunked = expect = False
        for name, value in scope["headers"]:
            if name == b"content-length" and value.strip().isdigit():
                declared = int(value)
            elif name == b"transfer-encoding":
                chunked = True
            elif name == b"expect" and value.strip().lower() == b"100-continue":
                expect = True
        if not chunked and not declared:
            await self.app(scope, receive, send)
            return
        state = {"ended": False, "started": False, "read": 0}

        async def tracked_receive() -> Message:
            message = await receive()
            if message["type"] == "http.request":
                state["started"] = True
                state["read"] += len(message.get("body", b""))
                if not message.get("more_body", False):
                    state["ended"] = True
            elif message["type"] == "http.disconnect":
                state["ended"] = True
            return message

        async def guarded_send(message: Message) -> None:
            if (
                message["type"] == "http.response.start"
                and message["status"] >= 400
                and not state["ended"]
            ):
                complete = False
                if not (expect and not state["started"]):
                    remaining = None if declared is None else declared - int(state["read"])
                    if remaining is None or remaining <= self.max_bytes:
                        complete = await self._drain(tracked_receive, state)
                if not complete:
                    headers = [(k, v) for k, v in message.get("headers", []) if k != b"connection"]
                    message = {**message, "headers": [*headers, (b"connection", b"close")]}
            await send(message)

        await self.app(scope, tracked_receive, guarded_send)

    async def _drain(self, receive: Receive, state: dict[str, Any]) -> bool:
        """Read and drop the rest of the body; True when it ended within the bounds."""
        deadline = time.monotonic() + self.max_seconds
        dropped = 0
        while not state["ended"]:
            left = deadline - time.monotonic()
            if left <= 0 or dropped > self.max_bytes:
                return False
            try:
                message = await asyncio.wait_for(receive(), timeout=min(self.idle_s, left))
            except TimeoutError:
                return False
            dropped += len(message.get("body", b""))
        return dropped <= self.max_bytes
