"""Load benchmark of the meshwave service on loopback (bounded in requests and in time).

    python benchmarks/bench_service.py [--clients 50] [--rounds 3] [--max-seconds 60]

1. starts `meshwave serve` on a free loopback port with a temp data dir;
2. uploads the largest real sequence present (samba or horse-gallop under ../shared/data,
   else a generated one) and waits for the encode;
3. time to first decoded frame, unloaded: a fresh connection, GET manifest, GET level 0,
   decode the LF prefix (repeated);
4. load: N concurrent clients (one httpx.AsyncClient each, in a separate process so that the
   probes below are not starved by the load generator's GIL), each streaming every level
   (manifest, then levels 0..L in order) for `--rounds` rounds or until `--max-seconds`;
   meanwhile the main process probes the time to first decoded frame under load;
5. baselines in the same run: the same load against plain static-file serving of the same bytes
   (`python -m http.server`), and a single client against meshwave.

Reports requests/s, p50/p99 request latency, p50/p99 time-to-first-LF, and the machine.
Goals: time to first frame < 100 ms on loopback, p99 < 500 ms at 50 concurrent clients.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.data import data_dir  # noqa: E402

DATA = data_dir()
CANDIDATES = ("samba", "horse-gallop")
API_KEY = "bench-key-0123456789"
GOAL_TTFF_MS = 100.0
GOAL_P99_MS = 500.0


# ---- helpers -------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = int(Path("/proc/meminfo").read_text().split("\n")[0].split()[1])
        mem = round(kb / 2**20, 1)
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem,
        "os": platform.platform(),
        "python": platform.python_version(),
        "httpx": httpx.__version__,
        "loadavg_1m_at_start": round(os.getloadavg()[0], 2),
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def wait_up(url: str, proc: subprocess.Popen[bytes], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{url}: process exited with {proc.returncode}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(url, timeout=1.0).status_code < 500:
                return
        time.sleep(0.1)
    raise TimeoutError(url)


@contextlib.contextmanager
def process(
    cmd: list[str], env: dict[str, str], health: str, log: Path
) -> Iterator[subprocess.Popen[bytes]]:
    """Run `cmd` (output to `log`) until the block ends; it must answer on `health`."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        try:
            wait_up(health, proc)
            yield proc
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pick_sequence(work: Path, name: str | None) -> tuple[str, list[Path]]:
    """(label, OBJ frames): the largest real candidate present, else a generated sequence."""
    from service.client import expand_inputs

    names = [name] if name else list(CANDIDATES)
    best: tuple[int, str, list[Path]] | None = None
    for n in names:
        folder = DATA / n
        if not folder.is_dir():
            continue
        files = expand_inputs([folder])
        with open(files[0]) as fh:
            verts = sum(1 for line in fh if line.startswith("v "))
        size = verts * len(files)
        if best is None or size > best[0]:
            best = (size, n, files)
    if best is not None:
        return best[1], best[2]
    return "generated-grid-50x50x48", generate(work / "generated")


def generate(folder: Path, n: int = 50, frames: int = 48) -> list[Path]:
    """A waving n x n grid as OBJ frames (stand-in when no real data is present)."""
    folder.mkdir(parents=True, exist_ok=True)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j + 2, i * n + j + 2
            faces.append(f"f {a} {b} {c}\nf {a} {c} {d}\n")
    tail = "".join(faces)
    out = []
    for t in range(frames):
        z = 0.2 * np.sin(2 * np.pi * (u + t / frames)) * np.cos(np.pi * v)
        rows = np.stack([u + 0.01 * t, v, z], axis=-1).reshape(-1, 3)
        path = folder / f"{t + 1}.obj"
        path.write_text("".join(f"v {x:.6f} {y:.6f} {w:.6f}\n" for x, y, w in rows) + tail)
        out.append(path)
    return out


# ---- load generator (runs in a child process) -------------------------------------------------


async def _one_client(
    http: httpx.AsyncClient, paths: list[str], rounds: int, deadline: float, start: asyncio.Event
) -> tuple[list[float], list[float], int, int]:
    """Stream `paths` in order `rounds` times; (latencies s, first-level times s, bytes, errors)."""
    lat: list[float] = []
    first: list[float] = []
    nbytes = errors = 0
    await start.wait()
    for _ in range(rounds):
        if time.perf_counter() > deadline:
            break
        t_round = time.perf_counter()
        for i, path in enumerate(paths):
            t0 = time.perf_counter()
            try:
                resp = await http.get(path)
                body = resp.content
                ok = resp.status_code == 200
            except httpx.HTTPError:
                ok, body = False, b""
            t1 = time.perf_counter()
            if not ok:
                errors += 1
                continue
            lat.append(t1 - t0)
            nbytes += len(body)
            if i == 1:  # manifest, then level 0: the LF prefix has arrived
                first.append(t1 - t_round)
    return lat, first, nbytes, errors


async def _load(
    base: str, paths: list[str], clients: int, rounds: int, seconds: float, key: str | None
) -> dict[str, Any]:
    """`clients` independent clients (one connection each), all released at the same moment."""
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    ssl_ctx = httpx.create_ssl_context()  # built once: plain http, but httpx makes one per client
    https = [
        httpx.AsyncClient(
            base_url=base, headers=headers, limits=limits, timeout=30.0, verify=ssl_ctx
        )
        for _ in range(clients)
    ]
    start = asyncio.Event()
    try:
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        runs = [_one_client(h, paths, rounds, t0 + seconds, start) for h in https]
        tasks = [asyncio.ensure_future(r) for r in runs]
        start.set()
        results = await asyncio.wait_for(asyncio.gather(*tasks), timeout=seconds + 60)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
    finally:
        for h in https:
            await h.aclose()
    lat = [x for r in results for x in r[0]]
    first = [x for r in results for x in r[1]]
    return {
        "clients": clients,
        "requests": len(lat),
        "errors": sum(r[3] for r in results),
        "bytes": sum(r[2] for r in results),
        "wall_s": wall,
        "client_cpu_ms_per_req": cpu * 1e3 / max(1, len(lat)),
        "rps": len(lat) / wall,
        "mbps": sum(r[2] for r in results) / wall / 1e6,
        "p50_ms": pct(lat, 50) * 1e3,
        "p99_ms": pct(lat, 99) * 1e3,
        "max_ms": max(lat, default=float("nan")) * 1e3,
        "first_level_p50_ms": pct(first, 50) * 1e3,
        "first_level_p99_ms": pct(first, 99) * 1e3,
    }


def load_worker(argv: list[str]) -> int:
    """Child-process entry: run one load and print its JSON summary."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--base")
    ap.add_argument("--paths", nargs="+")
    ap.add_argument("--clients", type=int)
    ap.add_argument("--rounds", type=int)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--key")
    a = ap.parse_args(argv)
    print(json.dumps(asyncio.run(_load(a.base, a.paths, a.clients, a.rounds, a.seconds, a.key))))
    return 0


def run_load(
    base: str,
    paths: list[str],
    clients: int,
    rounds: int,
    seconds: float,
    key: str | None,
    server_pid: int | None = None,
    probe: Any = None,
) -> tuple[dict[str, Any], list[tuple[float, float]]]:
    """Run the load in a child process; call `probe()` repeatedly meanwhile (its results).

    With `server_pid`, the server's CPU time per request is added (probe requests included).
    """
    cpu0 = cpu_seconds(server_pid) if server_pid else float("nan")
    cmd = [sys.executable, __file__, "--load-worker", "--base", base, "--clients", str(clients)]
    cmd += ["--rounds", str(rounds), "--seconds", str(seconds), "--paths", *paths]
    if key:
        cmd += ["--key", key]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    probes: list[tuple[float, float]] = []
    time.sleep(0.3)  # let the clients connect
    while probe is not None and proc.poll() is None and len(probes) < 200:
        probes.append(probe())
        time.sleep(0.2)
    out, _ = proc.communicate(timeout=seconds + 60)
    if proc.returncode != 0:
        raise RuntimeError(f"load worker failed with {proc.returncode}")
    res: dict[str, Any] = json.loads(out)
    if server_pid:
        res["server_cpu_ms_per_req"] = (
            (cpu_seconds(server_pid) - cpu0) * 1e3 / max(1, res["requests"] + 2 * len(probes))
        )
    return res, probes


# ---- time to first decoded frame -------------------------------------------------------------


def forget_decoded_meshes() -> None:
    """Drop the codec's in-process cache of decoded connectivity, so that each probe is a
    first-time viewer (the cache only helps a client decoding prefix after prefix)."""
    from codec import coder

    cached = getattr(coder, "_mesh_of", None)
    if cached is not None and hasattr(cached, "cache_clear"):
        cached.cache_clear()


def ttff(base: str, anim_id: str, key: str | None) -> tuple[float, float]:
    """(seconds to the LF bytes, seconds to the decoded LF animation) from the first request.

    What `meshwave fetch --progressive` does, stopped after level 0, for a new viewer: a fresh
    Client (new connection), cold decoder cache, manifest and level 0 requested together, then
    the LF prefix decoded.
    """
    from service.client import Client, LevelTiming

    forget_decoded_meshes()
    timings: list[LevelTiming] = []
    with Client(base, api_key=key) as c:
        c.fetch_progressive(anim_id, levels=0, timings=timings)
    assert timings and timings[0].frames >= 1
    return timings[0].received_s, timings[0].decoded_s


def ttff_summary(samples: list[tuple[float, float]]) -> dict[str, float]:
    """Percentiles (ms) of ttff() samples: bytes = LF bytes arrived, p50/p99 = decoded."""
    got = [b * 1e3 for b, _ in samples]
    done = [d * 1e3 for _, d in samples]
    return {
        "n": len(samples),
        "bytes_p50": pct(got, 50),
        "bytes_p99": pct(got, 99),
        "p50": pct(done, 50),
        "p99": pct(done, 99),
    }


# ---- main ------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--load-worker":
        return load_worker(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3, help="full streams per client")
    ap.add_argument("--max-seconds", type=float, default=60.0, help="cap of each load run")
    ap.add_argument("--probes", type=int, default=20, help="unloaded time-to-first-frame runs")
    ap.add_argument("--sequence", help=f"one of {CANDIDATES} (default: the largest present)")
    ap.add_argument("--workers", type=int, default=1, help="server encode workers")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)

    from codec.coder import decode
    from service.client import Client

    report: dict[str, Any] = {"machine": machine()}
    print("machine:", json.dumps(report["machine"]))
    work = Path(tempfile.mkdtemp(prefix="meshwave-bench-"))
    try:
        label, files = pick_sequence(work, args.sequence)
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
        env |= {"MESHWAVE_API_KEYS": API_KEY, "MESHWAVE_LOG_LEVEL": "warning"}
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        serve = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1"]
        serve += ["--port", str(port), "--data-dir", str(work / "data")]
        serve += ["--workers", str(args.workers)]
        with process(serve, env, base + "/healthz", work / "server.log") as srv:
            with Client(base, api_key=API_KEY, timeout=300.0) as c:
                up_bytes = sum(p.stat().st_size for p in files)
                t0 = time.perf_counter()
                up = c.upload(files)
                t_up = time.perf_counter() - t0
                st = c.wait(up.id, timeout=1800)
                t_enc = time.perf_counter() - t0 - t_up
                man = c.manifest(up.id)
                levels = [c.fetch_level(up.id, k) for k in range(len(man["levels"]))]
            stream = b"".join(levels)
            report["sequence"] = {
                "name": label,
                "frames": st["frames"],
                "vertices": st["vertices"],
                "obj_bytes": up_bytes,
                "upload_s": round(t_up, 3),
                "encode_s": round(t_enc, 3),
                "stream_bytes": len(stream),
                "bpvf": st.get("bpvf"),
                "kg": st.get("kg"),
                "levels": [
                    {"bytes": len(b), "frames": lv["frames"]}
                    for b, lv in zip(levels, man["levels"], strict=True)
                ],
            }
            print("sequence:", json.dumps(report["sequence"]))
            cold, warm = [], []
            for _ in range(3):
                forget_decoded_meshes()
                t0 = time.perf_counter()
                decode(levels[0], levels=0)
                cold.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                decode(levels[0], levels=0)
                warm.append((time.perf_counter() - t0) * 1e3)
            report["decode_lf_ms"] = min(cold)
            report["decode_lf_warm_ms"] = min(warm)

            un = ttff_summary([ttff(base, up.id, API_KEY) for _ in range(args.probes)])
            report["ttff_unloaded_ms"] = un
            print(
                f"time to first decoded LF frame, unloaded: p50 {un['p50']:.1f} ms, "
                f"p99 {un['p99']:.1f} ms (LF bytes in hand at p50 {un['bytes_p50']:.1f} ms; "
                f"LF decode alone {report['decode_lf_ms']:.1f} ms cold, "
                f"{report['decode_lf_warm_ms']:.1f} ms with the connectivity cached)"
            )

            paths = [f"/v1/animations/{up.id}/manifest"]
            paths += [f"/v1/animations/{up.id}/levels/{k}" for k in range(len(levels))]
            single, _ = run_load(
                base, paths, 1, args.rounds * 5, args.max_seconds, API_KEY, srv.pid
            )
            report["meshwave_1_client"] = single
            loaded, probes = run_load(
                base, paths, args.clients, args.rounds, args.max_seconds, API_KEY, srv.pid,
                probe=lambda: ttff(base, up.id, API_KEY),
            )  # fmt: skip
            report["meshwave_load"] = loaded
            report["ttff_loaded_ms"] = ttff_summary(probes)

        # Baseline: the same bytes as static files behind `python -m http.server`.
        static = work / "static"
        lv_dir = static / "v1" / "animations" / up.id / "levels"
        lv_dir.mkdir(parents=True)
        (static / "v1" / "animations" / up.id / "manifest").write_text(json.dumps(man))
        for k, b in enumerate(levels):
            (lv_dir / str(k)).write_bytes(b)
        sport = free_port()
        sbase = f"http://127.0.0.1:{sport}"
        static_cmd = [sys.executable, "-m", "http.server", "--bind", "127.0.0.1"]
        static_cmd += ["--directory", str(static), str(sport)]
        with process(static_cmd, env, sbase + paths[0], work / "static.log") as st_srv:
            report["static_load"], _ = run_load(
                sbase, paths, args.clients, args.rounds, args.max_seconds, None, st_srv.pid
            )
    finally:
        shutil.rmtree(work, ignore_errors=True)

    report["machine"]["loadavg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print_report(report, args.clients)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


def print_report(r: dict[str, Any], clients: int) -> None:
    m = r["machine"]
    print()
    print(
        f"machine: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB, Python {m['python']}; "
        f"load average {m['loadavg_1m_at_start']} at start, {m['loadavg_1m_at_end']} at end"
    )
    print(f"{'run':<34}{'req':>7}{'err':>5}{'req/s':>9}{'MB/s':>8}{'p50 ms':>9}"
          f"{'p99 ms':>9}{'LF p50':>9}{'LF p99':>9}{'srv cpu':>9}{'cli cpu':>9}")  # fmt: skip
    for name, key in (
        ("meshwave, 1 client", "meshwave_1_client"),
        (f"meshwave, {clients} clients", "meshwave_load"),
        (f"static http.server, {clients} clients", "static_load"),
    ):
        x = r[key]
        print(
            f"{name:<34}{x['requests']:>7}{x['errors']:>5}{x['rps']:>9.1f}{x['mbps']:>8.1f}"
            f"{x['p50_ms']:>9.1f}{x['p99_ms']:>9.1f}{x['first_level_p50_ms']:>9.1f}"
            f"{x['first_level_p99_ms']:>9.1f}{x.get('server_cpu_ms_per_req', float('nan')):>9.2f}"
            f"{x['client_cpu_ms_per_req']:>9.2f}"
        )
    print("(LF = manifest + level 0 per round; cpu = CPU ms per request, server / load generator)")
    print()
    print("time to first decoded LF frame, new viewer (fresh connection, cold decoder cache:"
          " manifest + level 0 + decode)")  # fmt: skip
    print(f"{'':<34}{'n':>5}{'bytes p50':>11}{'bytes p99':>11}{'decoded p50':>13}"
          f"{'decoded p99':>13}")  # fmt: skip
    for name, key in (("unloaded", "ttff_unloaded_ms"), (f"under {clients}-client load",
                                                         "ttff_loaded_ms")):  # fmt: skip
        x = r[key]
        print(f"{name:<34}{x['n']:>5}{x['bytes_p50']:>11.1f}{x['bytes_p99']:>11.1f}"
              f"{x['p50']:>13.1f}{x['p99']:>13.1f}")  # fmt: skip
    un = r["ttff_unloaded_ms"]
    p99 = r["meshwave_load"]["p99_ms"]
    print(f"goals: TTFF < {GOAL_TTFF_MS:.0f} ms unloaded: "
          f"p50 {'met' if un['p50'] < GOAL_TTFF_MS else 'MISSED'}, "
          f"p99 {'met' if un['p99'] < GOAL_TTFF_MS else 'MISSED'}; "
          f"p99 < {GOAL_P99_MS:.0f} ms at {clients} clients: "
          f"{'met' if p99 < GOAL_P99_MS else 'MISSED'}")  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
