"""Per-key request rate limits: a token bucket per caller, 429 with Retry-After beyond it.

The caller is the API key presented (`Authorization: Bearer <key>`, by its key id), else the
client's address (anonymous callers, read-token holders, wrong keys: one bucket per address).
Each bucket holds `burst` requests and refills at `rate` per second (settings
`MESHWAVE_RATE_LIMIT_PER_S`, `MESHWAVE_RATE_LIMIT_BURST`; per key `rate_limit_per_s` in
`MESHWAVE_KEY_LIMITS`; a rate of 0 turns limiting off). A request finding its bucket empty is
answered 429 (problem+json) with `Retry-After`: the whole seconds until one request is allowed
again. The probes (/healthz, /readyz) are never limited, so a flood from one key leaves them
and every other caller's requests answering.

The buckets live in the server process (one per uvicorn process; behind several servers each
enforces its own share). Idle buckets are dropped once full again, so their number stays
bounded by the callers active within `burst / rate` seconds (and by `max_buckets`).
"""

from __future__ import annotations

import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

from service.auth import KeyRing
from service.settings import Settings

EXEMPT_PATHS = frozenset({"/healthz", "/readyz"})
"""Never limited: a load balancer's probes must see the server healthy through a flood."""

MAX_BUCKETS = 100_000
"""Most callers tracked at once (the least recently seen are forgotten, i.e. refilled)."""


@dataclass
class Bucket:
    """A token bucket: `tokens` requests available at time `stamp` (monotonic seconds)."""

    tokens: float
    stamp: float
    rate: float
    burst: int

    def full_at(self, now: float) -> bool:
        """True when the bucket has refilled completely by `now` (it holds no state)."""
        return self.tokens + (now - self.stamp) * self.rate >= self.burst


class RateLimiter:
    """Token buckets by caller id; `take(caller, rate, burst)` is all there is to it."""

    def __init__(self, max_buckets: int = MAX_BUCKETS, clock: Any = time.monotonic) -> None:
        self._buckets: OrderedDict[str, Bucket] = OrderedDict()
        self._max = max_buckets
        self._clock = clock

    def take(self, caller: str, rate: float, burst: int) -> float:
        """Spend one request of `caller`'s bucket (`burst` deep, refilled at `rate` per
        second): 0.0 when allowed, else the seconds until one request will be."""
        now = self._clock()
        b = self._buckets.pop(caller, None)
        if b is None:
            b = Bucket(float(burst), now, rate, burst)
        else:
            b.tokens = min(float(burst), b.tokens + (now - b.stamp) * rate)
            b.stamp, b.rate, b.burst = now, rate, burst
        wait = 0.0
        if b.tokens >= 1.0:
            b.tokens -= 1.0
        else:
            wait = (1.0 - b.tokens) / rate
        self._buckets[caller] = b  # most recently seen last
        while len(self._buckets) > self._max:
            self._buckets.popitem(last=False)
        self._prune(now)
        return wait

    def _prune(self, now: float) -> None:
        """Forget up to two of the least recently seen buckets if they have refilled."""
        for _ in range(2):
            caller, b = next(iter(self._buckets.items()))
            if not b.full_at(now):
                return
            del self._buckets[caller]

    def __len__(self) -> int:
        return len(self._buckets)


def _bearer(scope: Scope) -> str | None:
    for name, value in scope["headers"]:
        if name == b"authorization":
            scheme, _, cred = value.decode("latin-1").partition(" ")
            return cred.strip() if scheme.lower() == "bearer" else None
    return None


class RateLimit:
    """ASGI middleware: see the module docstring."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.rate = settings.rate_limit_per_s
        self.burst = settings.rate_limit_burst
        self.per_key = {
            kid: lim.rate_limit_per_s
            for kid, lim in settings.key_limits.items()
            if lim.rate_limit_per_s is not None
        }
        self.keys = KeyRing(settings)
        self.limiter = RateLimiter()

    def _caller(self, scope: Scope) -> tuple[str, float]:
        """(bucket id, rate) of the request's caller."""
        kid = None if self.keys.open else self.keys.match(_bearer(scope))
        if kid is not None:
            return f"key:{kid}", self.per_key.get(kid, self.rate)
        client = scope.get("client")
        return f"addr:{client[0] if client else '?'}", self.rate

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in EXEMPT_PATHS:
            await self.app(scope, receive, send)
            return
        caller, rate = self._caller(scope)
        if rate <= 0:
            await self.app(scope, receive, send)
            return
        burst = max(self.burst, 1)
        wait = self.limiter.take(caller, rate, burst)
        if wait <= 0:
            await self.app(scope, receive, send)
            return
        retry = max(1, math.ceil(wait))
        who = "this API key" if caller.startswith("key:") else "this client address"
        body = json.dumps({
            "type": "about:blank",
            "title": "Too Many Requests",
            "status": 429,
            "detail": f"rate limit of {rate:g} requests/s (bursts of {burst}) exceeded for {who}; "
            f"retry after {retry} s",
            "instance": scope["path"],
        }).encode()
        await send({
            "type": "http.response.start",
            "status": 429,
            "headers": [
                (b"content-type", b"application/problem+json"),
                (b"content-length", str(len(body)).encode()),
                (b"retry-after", str(retry).encode()),
            ],
        })
        await send({"type": "http.response.body", "body": body})
