"""Streaming latency of the scale-out deployment on loopback (bounded in requests and time).

    python benchmarks/bench_scaleout.py [--clients 50] [--rounds 3] [--max-seconds 60]

Starts moto's S3 server, a fresh PostgreSQL database (127.0.0.1:5432), a Redis queue name,
two API processes (`meshwave serve`: PostgreSQL + S3 + Redis) and one `meshwave worker`;
uploads the largest real sequence present (samba or horse-gallop, else a generated one) and
waits for the encode. Then `--clients` concurrent clients, half on each API (one connection
each, in a separate process), stream the manifest and every level `--rounds` times; in the
same run, the baseline: the same load on one embedded server (SQLite + local files).
Reports p50/p99 request latency, requests/s, the first level's p50/p99, and the machine's
load (figures on a shared machine are indicative).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.bench_service import machine, pct, pick_sequence  # noqa: E402

KEY = "bench-key-0123456789"


async def _client(
    base: str, paths: list[str], rounds: int, deadline: float, start: asyncio.Event
) -> tuple[list[float], list[float], int]:
    lat: list[float] = []
    first: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    headers = {"Authorization": f"Bearer {KEY}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=30) as h:
        await start.wait()
        for _ in range(rounds):
            if time.perf_counter() > deadline:
                break
            t_round = time.perf_counter()
            for i, path in enumerate(paths):
                t0 = time.perf_counter()
                try:
                    ok = (await h.get(path)).status_code == 200
                except httpx.HTTPError:
                    ok = False
                if not ok:
                    errors += 1
                    continue
                lat.append(time.perf_counter() - t0)
                if i == 1:
                    first.append(time.perf_counter() - t_round)
    return lat, first, errors


async def _load(bases: list[str], paths: list[str], clients: int, rounds: int, s: float) -> Any:
    start = asyncio.Event()
    t0 = time.perf_counter()
    runs = [_client(bases[i % len(bases)], paths, rounds, t0 + s, start) for i in range(clients)]
    tasks = [asyncio.ensure_future(r) for r in runs]
    await asyncio.sleep(0.5)  # connect
    t0 = time.perf_counter()
    start.set()
    results = await asyncio.gather(*tasks)
    wall = time.perf_counter() - t0
    lat = [x for r in results for x in r[0]]
    first = [x for r in results for x in r[1]]
    return {
        "clients": clients,
        "apis": len(bases),
        "requests": len(lat),
        "errors": sum(r[2] for r in results),
        "rps": round(len(lat) / wall, 1),
        "p50_ms": round(pct(lat, 50) * 1e3, 2),
        "p99_ms": round(pct(lat, 99) * 1e3, 2),
        "first_level_p50_ms": round(pct(first, 50) * 1e3, 2),
        "first_level_p99_ms": round(pct(first, 99) * 1e3, 2),
    }


def run_load(bases: list[str], paths: list[str], clients: int, rounds: int, s: float) -> Any:
    """The load in a child process (its GIL apart from the servers'): its JSON summary."""
    arg = json.dumps([bases, paths, clients, rounds, s])
    out = subprocess.run(
        [sys.executable, __file__, "--load-worker", arg], capture_output=True, text=True
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout)


def _encode(base: str, files: list[Path]) -> tuple[str, list[str]]:
    from service.client import Client

    with Client(base, api_key=KEY, timeout=300.0) as c:
        up = c.upload(files)
        st = c.wait(up.id, timeout=1800)
        assert st["status"] == "done", st
        man = c.manifest(up.id)
    paths = [f"/v1/animations/{up.id}/manifest"] + [lv["url"] for lv in man["levels"]]
    return up.id, paths


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--load-worker":
        print(json.dumps(asyncio.run(_load(*json.loads(argv[1])))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-seconds", type=float, default=60.0)
    ap.add_argument("--sequence")
    args = ap.parse_args(argv)

    from tests.pg_helpers import fresh_database
    from tests.s3_helpers import aws_env, s3_server
    from tests.service_helpers import Server, server_env
    from tests.test_queue_workers import Worker, broker_url, drop_queue

    report: dict[str, Any] = {"machine": machine(), "load_before": os.getloadavg()}
    work = Path(tempfile.mkdtemp(prefix="meshwave-scale-bench-"))
    label, files = pick_sequence(work, args.sequence)
    report["sequence"] = label
    load = (args.clients, args.rounds, args.max_seconds)

    # rate limits off in both configurations: they count per API process, so with them on the
    # one embedded server refuses (429) what two replicas accept, and latency is not compared
    env = server_env(api_keys=KEY, log_level="warning", rate_limit_per_s="0")
    base_srv = Server(data_dir=work / "embedded", env=env)
    base_srv.start()
    try:
        _, paths = _encode(base_srv.url, files)
        report["embedded"] = run_load([base_srv.url], paths, *load)
    finally:
        base_srv.stop()
    print("embedded (SQLite + local files, 1 API):", json.dumps(report["embedded"]))

    queue_url, queue = broker_url("redis"), f"mw-bench-{uuid.uuid4().hex[:8]}"
    with s3_server(work) as s3, aws_env(s3), fresh_database() as db:
        env = server_env(
            api_keys=KEY, log_level="warning", rate_limit_per_s="0", database_url=db,
            queue_url=queue_url,
            queue_name=queue, blob_url=f"s3://{s3.new_bucket()}", token_secret="bench-secret",
        )  # fmt: skip
        apis = [Server(data_dir=work / f"api{i}", env=env) for i in range(2)]
        worker = Worker(work / "worker", {**env, "MESHWAVE_LOG_LEVEL": "info"}, "worker")
        try:
            for a in apis:
                a.start()
            worker.start()
            _, paths = _encode(apis[0].url, files)
            report["scaleout"] = run_load([a.url for a in apis], paths, *load)
        finally:
            for a in apis:
                a.stop()
            worker.stop()
            drop_queue(queue_url, queue)
    print("scale-out (PostgreSQL + S3 + Redis, 2 APIs):", json.dumps(report["scaleout"]))
    report["load_after"] = os.getloadavg()
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
