"""Jobs per minute through the task queue with 1, 2 and 4 `meshwave worker` processes, beside
the embedded server (`meshwave serve --workers 1`, its own SQLite queue) measured in the same
run: real processes on loopback (an API process, N workers of one encoder process each,
Redis or RabbitMQ), the same generated uploads each time.

    python -m benchmarks.bench_queue_workers [--queue redis://127.0.0.1:6379/0] [--jobs 12]
    python -m benchmarks.bench_queue_workers --long 2048 [--segment-frames 256]

`--long T`: instead, one long job (T frames, several segments) split into segment tasks
over 1 and 2 workers (service/jobs/segtasks.py), beside the embedded server (not split: its
one worker encodes the segments, in child processes for its idle slots) and the same job as
one stream by `meshwave encode` in one process: wall time of each and the load.

Prints per configuration: wall seconds from the first upload to the last job done, jobs per
minute, the 1-minute load average before and after (the machine may be shared), and the CPU
seconds used meanwhile by the API and worker processes and everything under them (encoders
included: user + system time of each live process plus what it reaped, from /proc)."""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEY = "bench-key-000001"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _npz(seed: int, nx: int, ny: int, frames: int) -> bytes:
    """A waving nx*ny grid as an uncompressed npz upload."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 2, ny), indexing="ij")
    base = np.stack([u.ravel(), v.ravel(), np.zeros(nx * ny)], axis=1)
    t = np.arange(frames)[:, None] / frames
    pos = np.repeat(base[None], frames, axis=0)
    phase = rng.uniform(0, 2 * np.pi)
    pos[:, :, 2] = 0.25 * np.sin(2 * np.pi * (base[None, :, 0] + t) + phase) * base[None, :, 1]
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [(a, b, c), (a, c, d)]
    buf = io.BytesIO()
    np.savez(buf, positions=pos.astype(np.float32), faces=np.array(tris, np.int64),
             fps=np.array(30.0))  # fmt: skip
    return buf.getvalue()


def _tree_cpu(pids: list[int]) -> float:
    """CPU seconds of the processes `pids` and all their descendants (live ones' own time
    plus their reaped children's)."""
    from service.jobs.runner import process_tree

    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for root in pids:
        for pid in process_tree(root):
            try:
                with open(f"/proc/{pid}/stat") as fh:
                    f = fh.read().rsplit(")", 1)[1].split()
                total += sum(int(x) for x in f[11:15])  # utime stime cutime cstime
            except (OSError, ValueError, IndexError):
                pass
    return total / tick


def _env(data: Path, **settings: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(
        {
            "MESHWAVE_API_KEYS": KEY,
            "MESHWAVE_LOG_LEVEL": "warning",
            "MESHWAVE_DATA_DIR": str(data),
            "MESHWAVE_KEY_MAX_CONCURRENT_JOBS": "1000",
        }
    )
    env.update({f"MESHWAVE_{k.upper()}": v for k, v in settings.items()})  # fmt: skip
    return env


def run(queue: str | None, workers: int, uploads: list[bytes], tmp: Path,
        fields: dict[str, str] | None = None) -> dict[str, float]:  # fmt: skip
    """One configuration: returns wall seconds, jobs per minute and load averages
    (`fields`: the upload's encoder parameters, default kg 0.5, 3 levels)."""
    fields = fields or {"kg": "0.5", "levels": "3"}
    data = tmp / f"data-{uuid.uuid4().hex[:6]}"
    name = f"bench-{uuid.uuid4().hex[:8]}"
    settings = {"queue_url": queue, "queue_name": name} if queue else {}
    env = _env(data, **settings)
    port = _free_port()
    log = open(tmp / "bench.log", "ab")  # noqa: SIM115 - closed below
    procs = [subprocess.Popen(
        [sys.executable, "-m", "service.server", "--port", str(port), "--data-dir", str(data),
         "--workers", str(workers)], cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
    )]  # fmt: skip
    if queue:
        procs += [subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--workers", "1"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
        ) for _ in range(workers)]  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit((tmp / "bench.log").read_text()[-3000:])
            time.sleep(0.1)
        time.sleep(3.0)  # the workers' forkservers warm up (not part of the throughput)
        load0 = os.getloadavg()[0]
        cpu0 = _tree_cpu([p.pid for p in procs])
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {KEY}"},
                          timeout=60) as c:  # fmt: skip
            t0 = time.monotonic()
            ids = []
            for i, body in enumerate(uploads):
                r = c.post("/v1/animations", files={"file": (f"a{i}.npz", body)},
                           data=fields)  # fmt: skip
                r.raise_for_status()
                ids.append(r.json()["id"])
            pending = set(ids)
            while pending:
                for aid in list(pending):
                    st = c.get(f"/v1/animations/{aid}").json()
                    if st["status"] == "failed":
                        raise SystemExit(f"job failed: {st['error']}")
                    if st["status"] == "done":
                        pending.discard(aid)
                time.sleep(0.05)
            wall = time.monotonic() - t0
        cpu = _tree_cpu([p.pid for p in procs]) - cpu0
        return {"wall": wall, "per_min": 60 * len(uploads) / wall, "load0": load0,
                "load1": os.getloadavg()[0], "cpu": cpu}  # fmt: skip
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
        log.close()
        if queue:
            from service.jobs.queue import make_broker

            b = make_broker(queue, name, 30.0)
            if queue.startswith("redis"):
                keys = list(b.client.scan_iter(f"{name}:*"))
                if keys:
                    b.client.delete(*keys)
            else:
                b.channel.queue_delete(name)
            b.close()


def one_process(body: bytes, tmp: Path, fields: dict[str, str]) -> dict[str, float]:
    """The same job by `meshwave encode` in one process (--jobs 1): wall and CPU seconds."""
    src = tmp / "long.npz"
    src.write_bytes(body)
    cmd = [sys.executable, "-m", "codec.cli", "encode", str(src), str(tmp / "long.mwv"),
           "--jobs", "1"] + [a for k, v in fields.items() for a in (f"--{k.replace('_', '-')}", v)]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1"}
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    r0 = os.times()
    subprocess.run(cmd, cwd=REPO, env=env, check=True, capture_output=True)
    r1 = os.times()
    return {"wall": time.monotonic() - t0, "cpu": (r1.children_user - r0.children_user)
            + (r1.children_system - r0.children_system), "load0": load0,
            "load1": os.getloadavg()[0]}  # fmt: skip


def long_job(args: argparse.Namespace) -> None:
    """One long job split into segment tasks over 1 and 2 workers (see the module)."""
    nx, ny, _ = args.size
    body = _npz(0, nx, ny, args.long)
    fields = {"kg": "0.5", "levels": "3", "segment_frames": str(args.segment_frames)}
    n_seg = max(1, args.long // args.segment_frames)
    print(f"one job of {args.long} frames x {nx * ny} vertices (kg 0.5 %, {n_seg} segments of "
          f"{args.segment_frames}), {os.cpu_count()} cores; queue {args.queue.split('://')[0]}")
    with tempfile.TemporaryDirectory() as tmp:
        res = one_process(body, Path(tmp), fields)
        print(f"{'meshwave encode --jobs 1':28s} {res['wall']:6.1f} s  CPU {res['cpu']:6.1f} s  "
              f"load {res['load0']:.1f} -> {res['load1']:.1f}")
        for queue, n in [(None, 1)] + [(args.queue, n) for n in args.workers]:
            res = run(queue, n, [body], Path(tmp), fields)
            what = "embedded serve --workers 1" if queue is None else f"split, {n} worker(s)"
            print(f"{what:28s} {res['wall']:6.1f} s  CPU {res['cpu']:6.1f} s  "
                  f"load {res['load0']:.1f} -> {res['load1']:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--long", type=int, default=0, metavar="T",
                    help="one long job of T frames split over the workers instead")
    ap.add_argument("--segment-frames", type=int, default=256)
    ap.add_argument("--queue", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--jobs", type=int, default=12)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--size", type=int, nargs=3, default=[40, 50, 96], metavar=("NX", "NY", "T"))
    args = ap.parse_args()
    if args.long:
        if args.workers == [1, 2, 4]:
            args.workers = [1, 2]
        long_job(args)
        return
    nx, ny, t = args.size
    uploads = [_npz(s, nx, ny, t) for s in range(args.jobs)]
    print(f"{args.jobs} jobs of {t} frames x {nx * ny} vertices (kg 0.5 %), {os.cpu_count()} "
          f"cores; queue {args.queue.split('://')[0]}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        configs: list[tuple[str | None, int]] = [(None, 1)] + [
            (args.queue, n) for n in args.workers
        ]
        for queue, n in configs:
            res = run(queue, n, uploads, Path(tmp))
            cpu = res["cpu"]
            what = "embedded serve --workers 1" if queue is None else f"queue, {n} worker(s)"
            print(
                f"{what:28s} {res['wall']:6.1f} s  {res['per_min']:6.1f} jobs/min  "
                f"CPU {cpu:6.1f} s  load {res['load0']:.1f} -> {res['load1']:.1f}"
            )


if __name__ == "__main__":
    main()
