"""Soak: a bounded mixed workload against a real server process, its resources sampled.

    python -m benchmarks.bench_soak [--minutes 20] [--fetchers 4] [--scaleout] [--out DIR]

Starts `python -m service.server` (the embedded default: SQLite + local blobs + local worker
processes; with `--scaleout` two processes sharing PostgreSQL at 127.0.0.1:5432, moto's S3
server and a Redis queue: one API and one `meshwave worker`, as tests/test_s3_scaleout.py sets
them up). For `--minutes` (at most 20), over HTTP on loopback:

* an uploader: small generated sequences (OBJ frames, a .zip of them, .npz) and the first
  frames of small real ones (/work/shared/data, when present), random targets, levels and
  segment lengths; waits for each job; keeps at most `POOL` finished animations and deletes
  the oldest beyond that; now and then deletes a job while it is queued or running, and
  uploads frames whose faces differ (a `failed` job, then deleted);
* `--fetchers` clients, each on its own connection: status, manifest, head, every unit
  (segments/s/units/k: quality layers), every level, a bitstream Range, a 304 revalidation,
  with the key, the read token or no credentials (public animations) at random;
* a bad client: malformed uploads (garbage zip, wrong content type, empty file, bad and
  conflicting parameters), wrong keys, no key, another tenant's key, bad tokens, unknown ids,
  out-of-range levels/units/ranges, oversized headers (raw socket, 431), bodies cut short;
* a sampler, every `--sample-s`: the server's process tree (the API process and its worker
  processes, by /proc) RSS, open file descriptors and threads, and the responses by status.

Prints a table, writes `soak.csv` (one row per sample) and `summary.txt` (and `soak.png` if
matplotlib is importable; it is not a dependency), and checks: no 5xx and no transport error;
no unexpected status (a fetch of an animation not yet deleted must succeed); the API process's
fd count back at its post-warm-up baseline once the clients have closed; its RSS growth after
warm-up under `--rss-bound-mb`. The caches this bounds (service/cache.py, service/settings.py):
the stream cache's level bytes `STREAM_CACHE_BYTES` (64 MiB by default; the soak sets
`--cache-mb`, default 8, so eviction happens) and `MAX_RECORDS` = 4096 finished records
(evicted LRU, each with its derived responses), the rate limiter's `MAX_BUCKETS` callers.
`run_soak` is what tests/test_soak_short.py calls.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import os
import random
import re
import socket
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests.conftest import DATA_DIR  # noqa: E402
from tests.service_helpers import (  # noqa: E402
    Server,
    grid_animation,
    npz_upload,
    obj_frames,
    server_env,
    zip_bytes,
)

KEY = "soak-key-0123456789"
OTHER_KEY = "soak-other-key-0123456789"
POOL = 6
"""Finished animations kept at once (the oldest is deleted beyond it)."""
PAGE = os.sysconf("SC_PAGE_SIZE")
START_TIMEOUT = 300.0
"""Seconds for the server to be ready (its worker processes import the codec: slow on a
loaded machine)."""
REAL = (("walking-cat", 8), ("chicken-crossing", 6), ("elastic-cow", 6))
"""Small real sequences and how many of their first frames are uploaded."""


# -- process sampling (/proc) -----------------------------------------------------------------


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(name))
    return kids


def tree(pid: int) -> list[int]:
    """`pid` and its descendants."""
    kids, out, todo = _children(), [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += kids.get(p, [])
    return out


def fd_targets(pid: int) -> list[str]:
    """What the open fds of `pid` point at (sockets and pipes by inode)."""
    out = []
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
    return out


def proc_stats(pid: int) -> tuple[int, int, int]:
    """(RSS bytes, open fds, threads) of one process; zeros if it is gone."""
    try:
        with open(f"/proc/{pid}/statm") as fh:
            rss = int(fh.read().split()[1]) * PAGE
        fds = len(os.listdir(f"/proc/{pid}/fd"))
        with open(f"/proc/{pid}/status") as fh:
            threads = next(int(ln.split()[1]) for ln in fh if ln.startswith("Threads:"))
        return rss, fds, threads
    except (OSError, StopIteration):
        return 0, 0, 0


@dataclass
class Sample:
    t: float
    """Seconds since the workload started."""
    api_rss: int
    api_fds: int
    api_threads: int
    tree_rss: int
    tree_fds: int
    tree_threads: int
    procs: int
    statuses: dict[str, int]
    """Cumulative responses by status ("err" = transport error)."""
    load1: float


def sample(roots: list[int], t: float, counts: Counter[str]) -> Sample:
    """One sample of the first root (the API process) and of every root's tree."""
    api = proc_stats(roots[0])
    pids = [p for r in roots for p in tree(r)]
    per = [proc_stats(p) for p in pids]
    return Sample(
        t=round(t, 1),
        api_rss=api[0], api_fds=api[1], api_threads=api[2],
        tree_rss=sum(s[0] for s in per), tree_fds=sum(s[1] for s in per),
        tree_threads=sum(s[2] for s in per), procs=len(pids),
        statuses=dict(counts), load1=os.getloadavg()[0],
    )  # fmt: skip


# -- the workload -----------------------------------------------------------------------------


@dataclass
class Live:
    id: str
    token: str | None
    public: bool
    manifest: dict[str, Any]


@dataclass
class Workload:
    base: str
    stop: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    counts: Counter[str] = field(default_factory=Counter)
    by_kind: Counter[str] = field(default_factory=Counter)
    pool: deque[Live] = field(default_factory=deque)
    deleted: set[str] = field(default_factory=set)
    unexpected: list[str] = field(default_factory=list)
    unexpected_by: Counter[str] = field(default_factory=Counter)
    """Unexpected answers by kind, method, route (ids and numbers dropped) and status."""
    errors: list[str] = field(default_factory=list)
    """Transport errors: when, what, on which request."""
    retries: int = 0
    """Idempotent requests retried once after the server closed an idle keep-alive connection
    as they were sent (RemoteProtocolError: the HTTP/1.1 race every client has)."""
    t0: float = field(default_factory=time.monotonic)
    uploads: int = 0
    jobs_failed: int = 0
    deletes: int = 0
    think_s: float = 0.01
    rng_seed: int = 0

    def note(self, kind: str, status: int | str, ok: bool, what: str) -> None:
        with self.lock:
            self.counts[str(status)] += 1
            self.by_kind[kind] += 1
            if not ok:
                route = re.sub(r"/[A-Za-z0-9_-]{16}(?=/|$)", "/ID", what)
                self.unexpected_by[f"{kind} {re.sub(r'[0-9]+', 'N', route)}: {status}"] += 1
                if len(self.unexpected) < 50:
                    self.unexpected.append(f"{kind} {what}: {status}")

    def call(
        self, c: httpx.Client, kind: str, method: str, url: str, expect: tuple[int, ...],
        **kw: Any,
    ) -> httpx.Response | None:
        """One request, counted; `expect`: the statuses that are right for it."""
        try:
            try:
                r = c.request(method, url, **kw)
            except httpx.RemoteProtocolError:
                if method not in ("GET", "DELETE"):
                    raise
                with self.lock:
                    self.retries += 1
                r = c.request(method, url, **kw)
        except httpx.HTTPError as exc:
            with self.lock:
                self.errors.append(f"t={time.monotonic() - self.t0:.0f} s {method} {url}: "
                                   f"{type(exc).__name__} {exc}")  # fmt: skip
            self.note(kind, "err", False, f"{method} {url} {type(exc).__name__}")
            return None
        self.note(kind, r.status_code, r.status_code in expect, f"{method} {url}")
        return r


def _client(base: str, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    return httpx.Client(base_url=base, headers=headers, timeout=60.0, limits=limits)


def _real_frames(name: str, n: int) -> list[tuple[str, bytes]] | None:
    folder = DATA_DIR / name
    if not folder.is_dir():
        return None
    from codec.io import natural_key

    paths = sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))[:n]
    return [(p.name, p.read_bytes()) for p in paths] or None


def _parts(files: list[tuple[str, bytes]]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("file", (n, d, "application/octet-stream")) for n, d in files]


def _random_upload(rng: random.Random, real: list[list[tuple[str, bytes]]]) -> tuple[
    list[tuple[str, bytes]], dict[str, str], str
]:
    """(files, form fields, label) of one valid upload."""
    fields: dict[str, str] = {}
    levels = rng.choice([1, 2, 3])
    fields["levels"] = str(levels)
    if rng.random() < 0.5:
        fields["kg"] = str(rng.choice([0.5, 1.0, 2.0, 4.0]))
    elif rng.random() < 0.5:
        fields["bpvf"] = str(rng.choice([12, 16, 32]))
    if rng.random() < 0.3:
        fields["public"] = "true"
    if real and rng.random() < 0.3:
        files = rng.choice(real)
        return files, fields, "real"
    frames = rng.choice([8, 16, 24, 32])
    nx, ny = rng.randint(5, 14), rng.randint(6, 18)
    anim = grid_animation(nx, ny, frames, seed=rng.randrange(1 << 30))
    if frames >= 16 and rng.random() < 0.4:  # several segments
        fields["segment_frames"] = "8"  # a multiple of 2^levels (levels <= 3)
    how = rng.random()
    if how < 0.4:
        return obj_frames(anim), fields, "obj"
    if how < 0.7:
        return [("frames.zip", zip_bytes(obj_frames(anim)))], fields, "zip"
    return [npz_upload(anim, Path("."))], fields, "npz"


def uploader(w: Workload, seed: int) -> None:
    """Uploads, waits for each job, keeps at most POOL finished animations, deletes the rest."""
    rng = random.Random(seed)
    real = [f for f in (_real_frames(n, k) for n, k in REAL) if f]
    with _client(w.base, KEY) as c:
        while not w.stop.is_set():
            roll = rng.random()
            if roll < 0.08:  # frames whose faces differ: the job fails with the reason
                a, b = grid_animation(5, 6, 8), grid_animation(6, 6, 8)
                files = obj_frames(a)[:4] + [(f"frame_{i + 5}.obj", d)
                                             for i, (_, d) in enumerate(obj_frames(b)[4:])]
                fields, label = {"levels": "1"}, "failing"
            else:
                files, fields, label = _random_upload(rng, real)
            r = w.call(c, "upload", "POST", "/v1/animations", (202,),
                       files=_parts(files), data=fields)  # fmt: skip
            if r is None or r.status_code != 202:
                time.sleep(0.5)
                continue
            body = r.json()
            w.uploads += 1
            if roll > 0.95:  # delete it while it is queued or running
                time.sleep(rng.random() * 0.5)
                if w.call(c, "delete", "DELETE", f"/v1/animations/{body['id']}", (204,)):
                    w.deletes += 1
                continue
            st = _wait(w, c, body["id"])
            if st is None:
                continue
            if st["status"] != "done":
                if label != "failing" and "below the smallest stream" not in str(st.get("error")):
                    w.note("upload", f"job-{st['status']}", False, f"{label} {st.get('error')}")
                w.jobs_failed += 1
                w.call(c, "delete", "DELETE", f"/v1/animations/{body['id']}", (204,))
                continue
            if label == "failing":
                w.note("upload", "job-done", False, "faces differ but the job succeeded")
            m = w.call(c, "fetch", "GET", f"/v1/animations/{body['id']}/manifest", (200,))
            if m is None or m.status_code != 200:
                continue
            live = Live(body["id"], body.get("read_token"), bool(body.get("public")), m.json())
            with w.lock:
                w.pool.append(live)
                old = w.pool.popleft() if len(w.pool) > POOL else None
                if old is not None:
                    w.deleted.add(old.id)
            if old is not None:
                if w.call(c, "delete", "DELETE", f"/v1/animations/{old.id}", (204,)):
                    w.deletes += 1


def _wait(w: Workload, c: httpx.Client, anim_id: str) -> dict[str, Any] | None:
    deadline = time.monotonic() + 300
    while not w.stop.is_set() and time.monotonic() < deadline:
        r = w.call(c, "status", "GET", f"/v1/animations/{anim_id}", (200,))
        if r is None or r.status_code != 200:
            return None
        st: dict[str, Any] = r.json()
        if st["status"] in ("done", "failed"):
            return st
        time.sleep(0.2)
    return None


GONE = (401, 403, 404)
"""A deleted animation's answers: 404 with the key, 401 without credentials, 403 with its
read token (service/README.md: no answer tells a deleted id from one never readable)."""


def fetcher(w: Workload, seed: int) -> None:
    """Progressive fetches of random finished animations, with varied credentials."""
    rng = random.Random(seed)
    keyed, anon = _client(w.base, KEY), _client(w.base, None)
    etags: dict[str, str] = {}
    with keyed, anon:
        while not w.stop.is_set():
            with w.lock:
                live = rng.choice(w.pool) if w.pool else None
            if live is None:
                time.sleep(0.2)
                continue
            how = rng.random()
            c, params = keyed, {}
            if live.public and how < 0.3:
                c = anon
            elif live.token and how < 0.6:
                c, params = anon, {"token": live.token}
            m = live.manifest
            paths = [f"/v1/animations/{live.id}", f"/v1/animations/{live.id}/manifest"]
            if m.get("head"):
                paths.append(m["head"]["url"].split("?")[0])
            paths += [u["url"].split("?")[0] for u in m.get("units") or []]
            paths += [lv["url"].split("?")[0] for lv in m["levels"]]
            for p in paths:
                if w.stop.is_set():
                    break
                headers = {}
                if p in etags and rng.random() < 0.3:
                    headers["If-None-Match"] = etags[p]
                r = w.call(c, "fetch", "GET", p, (200, 304) + GONE, params=params, headers=headers)
                if r is None:
                    continue
                if r.status_code in GONE and live.id not in w.deleted:
                    w.note("fetch", f"{r.status_code}-live", False, p)
                if r.status_code == 200 and "etag" in r.headers:
                    etags[p] = r.headers["etag"]
                    if len(etags) > 500:
                        etags.clear()
                time.sleep(w.think_s)
            size = int(m.get("bytes") or 0)
            if size > 10:
                a = rng.randrange(size - 1)
                r = w.call(c, "fetch", "GET", f"/v1/animations/{live.id}/bitstream", (206,) + GONE,
                           params=params, headers={"Range": f"bytes={a}-{a + 4096}"})  # fmt: skip
                if r is not None and r.status_code in GONE and live.id not in w.deleted:
                    w.note("fetch", f"{r.status_code}-live", False, "bitstream")


def _raw(base: str, payload: bytes, read: bool = True) -> str:
    """Send `payload` on a fresh socket; the status line's code (or 'closed')."""
    host, port = base.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=15) as s:
        try:
            s.sendall(payload)
        except OSError:
            pass
        if not read:
            return "aborted"
        data = b""
        with contextlib.suppress(OSError):
            while b"\r\n" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
    parts = data.split(b" ", 2)
    return parts[1].decode() if len(parts) > 1 else "closed"


def bad_client(w: Workload, seed: int) -> None:
    """Requests that must be refused with a 4xx (never a 5xx, never a hang)."""
    rng = random.Random(seed)
    wrong_key = "wrong-key-" + uuid.uuid4().hex
    keyed, other, wrong, anon = (_client(w.base, k) for k in (KEY, OTHER_KEY, wrong_key, None))
    cases = ["garbage_zip", "content_type", "empty", "bad_kg", "both_targets", "bad_scheme",
             "unknown_field", "wrong_key", "no_key", "other_tenant", "bad_token", "unknown_id",
             "level_range", "unit_range", "range_416", "header_431", "cut_body", "delete_unknown",
             "traversal_zip"]  # fmt: skip
    with keyed, other, wrong, anon:
        while not w.stop.is_set():
            case = rng.choice(cases)
            with w.lock:
                live = rng.choice(w.pool) if w.pool else None
            aid = live.id if live else "AAAAAAAAAAAAAAAA"
            unk = "unknown" + uuid.uuid4().hex[:9]
            up = "/v1/animations"
            if case == "garbage_zip":
                junk = os.urandom(rng.randint(10, 4000))
                parts = _parts([("x.zip", junk)])
                r = w.call(keyed, "bad", "POST", up, (202, 415, 422), files=parts)
                if r is not None and r.status_code == 202:  # refused later, by the worker
                    w.call(keyed, "bad", "DELETE", f"{up}/{r.json()['id']}", (204, 404))
            elif case == "traversal_zip":
                w.call(keyed, "bad", "POST", up, (415, 422),
                       files=_parts([("x.zip", zip_bytes([("../evil.obj", b"v 0 0 0\n")]))]))
            elif case == "content_type":
                w.call(keyed, "bad", "POST", up, (415,), content=b"v 0 0 0\n",
                       headers={"Content-Type": "text/plain"})  # fmt: skip
            elif case == "empty":
                w.call(keyed, "bad", "POST", up, (415, 422), files=_parts([("a.obj", b"")]))
            elif case in ("bad_kg", "both_targets", "bad_scheme", "unknown_field"):
                data = {"bad_kg": {"kg": "-1"}, "both_targets": {"kg": "1", "bpvf": "4"},
                        "bad_scheme": {"scheme": "3,3"}, "unknown_field": {"colour": "red"}}[case]
                files = _parts([("a.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")])
                w.call(keyed, "bad", "POST", up, (400, 422), files=files, data=data)
            elif case == "wrong_key":
                pub = live is not None and live.public  # readable by anyone holding the id
                w.call(wrong, "bad", "GET", f"{up}/{aid}", (200, 401, 403) if pub else (401, 403))
            elif case == "no_key":
                w.call(anon, "bad", "GET", up, (401,))
            elif case == "other_tenant":
                pub = live is not None and live.public  # readable by anyone holding the id
                w.call(other, "bad", "GET", f"{up}/{aid}/manifest", (200, 404) if pub else (404,))
            elif case == "bad_token":
                w.call(anon, "bad", "GET", f"{up}/{aid}/head", (401, 403, 422, 200),
                       params={"token": "x" * rng.randint(1, 300)})  # fmt: skip
            elif case == "unknown_id":
                w.call(keyed, "bad", "GET", f"{up}/{unk}/levels/0", (404,))
            elif case == "level_range":
                w.call(keyed, "bad", "GET", f"{up}/{aid}/levels/{rng.choice([-1, 99, 10**30])}",
                       (404, 422))  # fmt: skip
            elif case == "unit_range":
                w.call(keyed, "bad", "GET", f"{up}/{aid}/segments/{rng.choice([0, 999])}/units/77",
                       (404, 422))  # fmt: skip
            elif case == "range_416":
                w.call(keyed, "bad", "GET", f"{up}/{aid}/bitstream", (416, 404),
                       headers={"Range": "bytes=999999999-"})  # fmt: skip
            elif case == "delete_unknown":
                w.call(keyed, "bad", "DELETE", f"{up}/{unk}", (404,))
            elif case == "header_431":
                big = b"X-Big: " + b"a" * (40 << 10) + b"\r\n"
                code = _raw(w.base, b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + big + b"\r\n")
                w.note("bad", code, code == "431", "oversized header")
            elif case == "cut_body":  # says 100 kB, sends 1 kB, closes
                head = (f"POST {up} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                        "Content-Type: multipart/form-data; boundary=B\r\n"
                        "Content-Length: 100000\r\n\r\n").encode()  # fmt: skip
                body = (b'--B\r\nContent-Disposition: form-data; name="file"; '
                        b'filename="a.obj"\r\n\r\n')
                _raw(w.base, head + body + b"v 0 0 0\n" * 100, read=False)
                with w.lock:
                    w.by_kind["bad"] += 1
                    w.counts["aborted"] += 1
            time.sleep(w.think_s * 5)


# -- servers ----------------------------------------------------------------------------------


@contextlib.contextmanager
def servers(work: Path, scaleout: bool, cache_mb: float, workers: int) -> Iterator[
    tuple[str, list[int], dict[str, Any]]
]:
    """(base URL, pids to sample: the API first, configuration) of the servers started."""
    from service.settings import key_id

    settings = {
        "api_keys": f"{KEY},{OTHER_KEY}",
        "log_level": "warning",
        "stream_cache_bytes": str(int(cache_mb * (1 << 20))),
        # no rate limits (as bench_scaleout): the soak measures resources, not the limiter
        # (tests/test_hostile*.py do); a 20-minute run at load 4-10 with the workload's key
        # alone unthrottled had 3886 fetches by read token or without credentials refused 429
        "rate_limit_per_s": "0",
        "key_limits": json.dumps({key_id(KEY): {"rate_limit_per_s": 0}}),
        "key_max_concurrent_jobs": "8",
    }
    conf: dict[str, Any] = {"configuration": "scaleout" if scaleout else "embedded",
                            "stream_cache_bytes": int(cache_mb * (1 << 20)), "workers": workers}
    if not scaleout:
        srv = Server(data_dir=work / "data", env=server_env(**settings), workers=workers)
        try:
            srv.start(timeout=START_TIMEOUT)
            yield srv.url, [srv.proc.pid], conf  # type: ignore[union-attr]
        finally:
            srv.stop()
        return
    from tests.pg_helpers import fresh_database
    from tests.s3_helpers import aws_env, s3_server
    from tests.test_queue_workers import Worker, broker_url, drop_queue

    class SlowWorker(Worker):
        """Worker with START_TIMEOUT to print its banner (its helper allows 30 s)."""

        def start(self, slots: int = 1) -> None:
            import subprocess

            self.log_path = self.data_dir.parent / f"{self.name}.log"
            self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
            cmd = [sys.executable, "-m", "service.cli", "worker", "--data-dir",
                   str(self.data_dir), "--workers", str(slots)]  # fmt: skip
            self.proc = subprocess.Popen(
                cmd, cwd=REPO, env=self.env, stdout=self._log, stderr=subprocess.STDOUT
            )
            deadline = time.monotonic() + START_TIMEOUT
            while "meshwave worker:" not in self.log():
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"meshwave worker did not start:\n{self.log()}")
                time.sleep(0.1)

    queue_url, queue = broker_url("redis"), f"mw-soak-{uuid.uuid4().hex[:8]}"
    with s3_server(work) as s3, aws_env(s3), fresh_database() as db:
        bucket = f"s3://{s3.new_bucket()}"
        env = server_env(**settings, database_url=db, queue_url=queue_url, queue_name=queue,
                         blob_url=bucket, token_secret="soak-secret")  # fmt: skip
        api = Server(data_dir=work / "api", env=env)
        # the worker's banner ("meshwave worker: ...", waited for) is logged at info
        worker = SlowWorker(work / "worker", {**env, "MESHWAVE_LOG_LEVEL": "info"}, "worker")
        try:
            api.start(timeout=START_TIMEOUT)
            worker.start(slots=workers)
            yield api.url, [api.proc.pid, worker.pid], conf  # type: ignore[union-attr]
        finally:
            api.stop()
            worker.stop()
            drop_queue(queue_url, queue)


# -- run, report, check -----------------------------------------------------------------------


@dataclass
class SoakResult:
    seconds: float
    samples: list[Sample]
    baseline: Sample
    """Idle, after the warm-up (one upload encoded and fetched, clients closed)."""
    start: Sample
    """Idle, right after the server started."""
    end: Sample
    """Idle, after the workload stopped and its clients closed."""
    warm_index: int
    counts: dict[str, int]
    by_kind: dict[str, int]
    unexpected: list[str]
    unexpected_by: dict[str, int]
    errors: list[str]
    retries: int
    uploads: int
    deletes: int
    jobs_failed: int
    conf: dict[str, Any]
    load: tuple[float, float, float]
    settled_s: float
    """Seconds from the workload's end until the API fds were back at the baseline."""
    extra_fds: list[str]
    """What the API process had open at the end that it did not after warm-up."""

    @property
    def requests(self) -> int:
        return sum(v for k, v in self.counts.items() if k.isdigit())

    def fives(self) -> int:
        return sum(v for k, v in self.counts.items() if k.startswith("5"))

    def rss_growth(self) -> int:
        """The API process's peak RSS after warm-up, less its RSS at the end of warm-up."""
        later = [s.api_rss for s in self.samples[self.warm_index:]] + [self.end.api_rss]
        return max(later) - self.samples[self.warm_index].api_rss

    def problems(self, rss_bound: int, fd_slack: int = 2) -> list[str]:
        out = []
        if self.fives():
            out.append(f"{self.fives()} responses 5xx")
        if self.counts.get("err"):
            out.append(f"{self.counts['err']} transport errors: {self.errors[:3]}")
        if self.unexpected_by:
            out.append(f"{sum(self.unexpected_by.values())} unexpected answers: "
                       f"{dict(sorted(self.unexpected_by.items())[:8])}")  # fmt: skip
        if self.end.api_fds > self.baseline.api_fds + fd_slack:
            out.append(f"API fds {self.end.api_fds} at the end, {self.baseline.api_fds} after "
                       "warm-up")  # fmt: skip
        if self.rss_growth() > rss_bound:
            out.append(f"API RSS grew {self.rss_growth() / 2**20:.1f} MiB after warm-up "
                       f"(bound {rss_bound / 2**20:.0f} MiB)")  # fmt: skip
        return out


def run_soak(
    seconds: float,
    *,
    fetchers: int = 4,
    scaleout: bool = False,
    sample_s: float = 5.0,
    warmup_s: float | None = None,
    cache_mb: float = 8.0,
    workers: int = 1,
    think_s: float = 0.01,
    settle_s: float = 30.0,
    seed: int = 0,
    work: Path | None = None,
    progress: Any = None,
) -> SoakResult:
    """Run the workload for `seconds` (after a warm-up upload) and return what was sampled."""
    work = work or Path(tempfile.mkdtemp(prefix="meshwave-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    warmup_s = seconds * 0.2 if warmup_s is None else warmup_s
    with servers(work, scaleout, cache_mb, workers) as (base, roots, conf):
        counts: Counter[str] = Counter()
        start = sample(roots, 0.0, counts)
        # warm-up: one upload encoded and fetched (worker processes and lazy imports exist)
        w0 = Workload(base)
        with _client(base, KEY) as c:
            files = obj_frames(grid_animation(6, 8, 8))
            r = w0.call(c, "upload", "POST", "/v1/animations", (202,), files=_parts(files))
            assert r is not None and r.status_code == 202, r and r.text
            st = _wait(w0, c, r.json()["id"])
            assert st and st["status"] == "done", st
            m = c.get(f"/v1/animations/{r.json()['id']}/manifest").json()
            for u in m.get("units") or []:
                c.get(u["url"])
        time.sleep(1.0)
        baseline = sample(roots, 0.0, counts)
        base_fds = set(fd_targets(roots[0]))
        w = Workload(base, think_s=think_s)
        w.pool.append(Live(r.json()["id"], r.json().get("read_token"), False, m))
        threads = [threading.Thread(target=uploader, args=(w, seed), daemon=True),
                   threading.Thread(target=bad_client, args=(w, seed + 1), daemon=True)]
        threads += [threading.Thread(target=fetcher, args=(w, seed + 2 + i), daemon=True)
                    for i in range(fetchers)]  # fmt: skip
        t0 = time.monotonic()
        for th in threads:
            th.start()
        samples: list[Sample] = []
        warm_index = 0
        while (now := time.monotonic() - t0) < seconds:
            with w.lock:
                snap = Counter(w.counts)
            s = sample(roots, now, snap)
            samples.append(s)
            if now < warmup_s:
                warm_index = len(samples) - 1
            if progress:
                progress(s)
            w.stop.wait(min(sample_s, max(0.0, seconds - now)))
        w.stop.set()
        for th in threads:
            th.join(timeout=120)
        elapsed = time.monotonic() - t0
        # the clients have closed their connections; a job still running holds its pipes and
        # files until it ends: wait (at most settle_s) for the fds to come back to the baseline
        t_end = time.monotonic()
        while True:
            time.sleep(0.5)
            end = sample(roots, elapsed, Counter(w.counts))
            if end.api_fds <= baseline.api_fds or time.monotonic() - t_end > settle_s:
                break
        settled = time.monotonic() - t_end
        extra = sorted(set(fd_targets(roots[0])) - base_fds)
        return SoakResult(
            seconds=round(elapsed, 1), samples=samples, baseline=baseline, start=start, end=end,
            warm_index=min(warm_index + 1, len(samples) - 1), counts=dict(w.counts),
            by_kind=dict(w.by_kind), unexpected=list(w.unexpected), uploads=w.uploads,
            unexpected_by=dict(w.unexpected_by), errors=list(w.errors), retries=w.retries,
            deletes=w.deletes, jobs_failed=w.jobs_failed, conf=conf, load=os.getloadavg(),
            settled_s=round(settled, 1), extra_fds=extra,
        )  # fmt: skip


MB = float(1 << 20)


def table_row(s: Sample, prev: dict[str, int] | None = None) -> str:
    st = s.statuses
    n2 = sum(v for k, v in st.items() if k.startswith("2"))
    n3 = sum(v for k, v in st.items() if k.startswith("3"))
    n4 = sum(v for k, v in st.items() if k.startswith("4"))
    n5 = sum(v for k, v in st.items() if k.startswith("5"))
    return (f"{s.t:7.1f} {s.api_rss / MB:8.1f} {s.tree_rss / MB:9.1f} {s.api_fds:5d} "
            f"{s.tree_fds:6d} {s.api_threads:4d} {s.procs:3d} {n2:7d} {n3:5d} {n4:6d} {n5:4d} "
            f"{st.get('err', 0):4d} {s.load1:5.2f}")  # fmt: skip


HEADER = ("      t  API MiB  tree MiB   fds  tree f  thr  np     2xx   3xx    4xx  5xx  err "
          "load1")


def write_outputs(res: SoakResult, out: Path, rss_bound: int) -> str:
    """soak.csv, summary.txt (returned), soak.png if matplotlib is importable."""
    out.mkdir(parents=True, exist_ok=True)
    keys = sorted({k for s in res.samples for k in s.statuses})
    with open(out / "soak.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["t_s", "api_rss_bytes", "api_fds", "api_threads", "tree_rss_bytes",
                     "tree_fds", "tree_threads", "procs", "load1"] + [f"n_{k}" for k in keys])
        for s in [*res.samples, res.end]:
            wr.writerow([s.t, s.api_rss, s.api_fds, s.api_threads, s.tree_rss, s.tree_fds,
                         s.tree_threads, s.procs, s.load1] + [s.statuses.get(k, 0) for k in keys])
    smp = [*res.samples, res.end]
    warm = res.samples[res.warm_index]
    buf = io.StringIO()
    p = lambda *a: print(*a, file=buf)  # noqa: E731
    p(f"soak {res.conf['configuration']}: {res.seconds:.0f} s, {res.requests} responses "
      f"({res.requests / max(res.seconds, 1e-9):.1f}/s), uploads {res.uploads} "
      f"(jobs failed on purpose or not: {res.jobs_failed}), deletes {res.deletes}; "
      f"stream cache {res.conf['stream_cache_bytes'] / MB:.0f} MiB, workers {res.conf['workers']}")
    p("statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items())))
    p("by kind: " + ", ".join(f"{k} {v}" for k, v in sorted(res.by_kind.items())))
    p(f"retried once (server closed an idle keep-alive connection as a request went out): "
      f"{res.retries}; transport errors: {len(res.errors)} {res.errors[:5]}")
    for name, attr in (("API RSS MiB", "api_rss"), ("tree RSS MiB", "tree_rss")):
        vals = [getattr(s, attr) / MB for s in smp]
        p(f"{name}: fresh {getattr(res.start, attr) / MB:.1f}, after warm-up "
          f"{getattr(warm, attr) / MB:.1f} (t={warm.t:.0f} s), end {vals[-1]:.1f}, "
          f"max {max(vals):.1f}")
    for name, attr in (("API fds", "api_fds"), ("tree fds", "tree_fds"),
                       ("API threads", "api_threads")):
        vals = [getattr(s, attr) for s in smp]
        p(f"{name}: fresh {getattr(res.start, attr)}, idle baseline "
          f"{getattr(res.baseline, attr)}, end (idle) {vals[-1]}, max {max(vals)}")
    p(f"API RSS growth after warm-up: {res.rss_growth() / MB:.1f} MiB (bound {rss_bound / MB:.0f})")
    p(f"fds back at the baseline {res.settled_s} s after the workload stopped; still open then "
      f"and not after warm-up: {res.extra_fds or 'none'}")
    p(f"load average at the end: {' '.join(f'{x:.2f}' for x in res.load)} ({os.cpu_count()} cpus)")
    probs = res.problems(rss_bound)
    p("checks: " + ("passed" if not probs else "FAILED: " + "; ".join(probs)))
    text = buf.getvalue()
    (out / "summary.txt").write_text(text)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return text
    t = [s.t for s in smp]
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ax[0].plot(t, [s.api_rss / MB for s in smp], label="API RSS")
    ax[0].plot(t, [s.tree_rss / MB for s in smp], label="tree RSS")
    ax[0].set_ylabel("MiB")
    ax[0].legend()
    ax[1].plot(t, [s.api_fds for s in smp], label="API fds")
    ax[1].plot(t, [s.api_threads for s in smp], label="API threads")
    ax[1].legend()
    for k in keys:
        ax[2].plot(t, [s.statuses.get(k, 0) for s in smp], label=k)
    ax[2].set_ylabel("responses")
    ax[2].set_xlabel("s")
    ax[2].legend(fontsize=6, ncol=4)
    fig.savefig(out / "soak.png", dpi=80)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=20.0, help="workload length (<= 20)")
    ap.add_argument("--fetchers", type=int, default=4)
    ap.add_argument("--scaleout", action="store_true")
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--cache-mb", type=float, default=8.0, help="STREAM_CACHE_BYTES, MiB")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--think-ms", type=float, default=10.0)
    ap.add_argument("--rss-bound-mb", type=float, default=None,
                    help="default: 2 x the stream cache + 48 MiB")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if not 0 < args.minutes <= 20:
        ap.error("--minutes must be in (0, 20]")
    bound = int((args.rss_bound_mb or 2 * args.cache_mb + 48) * MB)
    out = args.out or Path(tempfile.mkdtemp(prefix="meshwave-soak-out-"))
    print(f"load before: {os.getloadavg()}; output in {out}")
    print(HEADER, flush=True)
    res = run_soak(
        args.minutes * 60, fetchers=args.fetchers, scaleout=args.scaleout,
        sample_s=args.sample_s, cache_mb=args.cache_mb, workers=args.workers,
        think_s=args.think_ms / 1e3, seed=args.seed, work=out / "work",
        progress=lambda s: print(table_row(s), flush=True),
    )  # fmt: skip
    print(table_row(res.end), " (idle, end)")
    text = write_outputs(res, out, bound)
    print(text)
    return 1 if res.problems(bound) else 0


if __name__ == "__main__":
    sys.exit(main())
