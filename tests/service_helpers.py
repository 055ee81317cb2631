"""Fixtures and helpers of the service tests: a real uvicorn subprocess on a free loopback
port with a temporary data directory, generated animations written as real files."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os
import socket
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.conftest import DATA_DIR

REPO = Path(__file__).resolve().parents[1]
DATA = DATA_DIR  # the real sequences (tests.conftest.real_data_dir)
KEY = "service-test-key-0001"
OTHER_KEY = "service-test-key-0002"


def codec_ready() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("codec.coder", "codec.container"))


needs_codec = pytest.mark.skipif(
    not codec_ready(), reason="codec.coder / codec.container have not landed yet"
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Server:
    """A `python -m service.server` process we started."""

    data_dir: Path
    env: dict[str, str]
    workers: int = 1
    port: int = 0
    proc: subprocess.Popen[bytes] | None = None
    log_path: Path | None = None
    _log: Any = field(default=None, repr=False)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30.0) -> None:
        self.port = free_port()
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}-server.log"
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        cmd = [sys.executable, "-m", "service.server", "--host", "127.0.0.1",
               "--port", str(self.port), "--data-dir", str(self.data_dir),
               "--workers", str(self.workers)]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, env=self.env, stdout=self._log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise TimeoutError(f"server not ready after {timeout} s:\n{self.log()}")

    def stop(self, sig_kill: bool = False) -> None:
        if self.proc is not None and self.proc.poll() is None:
            if sig_kill:
                self.proc.kill()
            else:
                self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log is not None:
            self._log.close()
            self._log = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""

    def client(self, key: str | None = KEY, **kw: Any) -> httpx.Client:
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60.0, **kw)


def server_env(**settings: str) -> dict[str, str]:
    """The test process's environment without MESHWAVE_*, plus the given settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["MESHWAVE_LOG_LEVEL"] = "info"
    # a stop (SIGTERM) lets running jobs finish this long (the default, 25 s, would make every
    # test that ends with a job running wait for it); tests of shutdown set their own
    env["MESHWAVE_SHUTDOWN_GRACE_S"] = "3"
    for k, v in settings.items():
        env[f"MESHWAVE_{k.upper()}"] = v
    return env


@contextlib.contextmanager
def running_server(data_dir: Path, workers: int = 1, **settings: str) -> Iterator[Server]:
    srv = Server(data_dir=data_dir, env=server_env(**settings), workers=workers)
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


# -- generated animations ---------------------------------------------------------------------


def grid_animation(nx: int = 10, ny: int = 20, frames: int = 20, seed: int = 0) -> Any:
    """A waving nx*ny grid (default 200 vertices x 20 frames) as a codec Animation."""
    from codec.animation import Animation, Faces

    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 2, ny), indexing="ij")
    base = np.stack([u.ravel(), v.ravel(), np.zeros(nx * ny)], axis=1)
    t = np.arange(frames)[:, None] / frames
    pos = np.repeat(base[None], frames, axis=0)
    phase = rng.uniform(0, 2 * np.pi)
    pos[:, :, 2] = 0.25 * np.sin(2 * np.pi * (base[None, :, 0] + t) + phase) * base[None, :, 1]
    pos[:, :, 0] += 0.3 * t
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [(a, b, c), (a, c, d)]
    return Animation(pos.astype(np.float32), Faces.from_triangles(np.array(tris)), fps=25.0)


def obj_text(positions: np.ndarray, faces: list[list[int]]) -> bytes:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in positions]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


def obj_frames(anim: Any) -> list[tuple[str, bytes]]:
    """(file name, OBJ bytes) per frame, names `frame_1.obj`.."""
    faces = anim.faces.as_lists()
    return [(f"frame_{t + 1}.obj", obj_text(anim.positions[t], faces)) for t in range(anim.frames)]


def zip_bytes(entries: list[tuple[str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def upload(
    client: httpx.Client,
    files: list[tuple[str, bytes]],
    *,
    mesh: tuple[str, bytes] | None = None,
    **fields: Any,
) -> httpx.Response:
    parts: list[tuple[str, tuple[str, bytes, str]]] = [
        ("file", (name, data, "application/octet-stream")) for name, data in files
    ]
    if mesh is not None:
        parts.append(("mesh", (mesh[0], mesh[1], "application/octet-stream")))
    data = {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in fields.items()}
    return client.post("/v1/animations", files=parts, data=data)


def wait_job(
    client: httpx.Client, anim_id: str, timeout: float = 60.0, params: dict[str, str] | None = None
) -> dict[str, Any]:
    """Poll the status until done or failed."""
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/animations/{anim_id}", params=params)
        assert r.status_code == 200, r.text
        st: dict[str, Any] = r.json()
        if st["status"] in ("done", "failed"):
            return st
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {anim_id} still {st['status']} after {timeout} s")
        time.sleep(0.05)


def real_sequence(name: str) -> list[Path]:
    """The OBJ frames of a real sequence under DATA (skips when absent)."""
    folder = DATA / name
    if not folder.is_dir():
        pytest.skip(f"real data {folder} not present (see shared/data/SOURCES.md)")
    from codec.io import natural_key

    return sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))


def npz_upload(anim: Any, tmp: Path, name: str = "anim.npz") -> tuple[str, bytes]:
    """`anim` as an uncompressed .npz (`positions`, `faces`, `fps`), as an upload part."""
    buf = io.BytesIO()
    np.savez(
        buf,
        positions=np.asarray(anim.positions, dtype=np.float32),
        faces=anim.faces.indices.reshape(-1, 3).astype(np.int64),
        fps=np.array(anim.fps, dtype=np.float64),
    )
    return name, buf.getvalue()


def job_row(srv: Server, anim_id: str) -> dict[str, Any]:
    """The job's row in the server's SQLite file (read-only), e.g. its worker pid."""
    import sqlite3

    uri = f"file:{srv.data_dir / 'meshwave.sqlite3'}?mode=ro"
    with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=10)) as conn:
        conn.row_factory = sqlite3.Row
        row = conn.execute("SELECT * FROM animations WHERE id = ?", (anim_id,)).fetchone()
    return dict(row) if row else {}


def wait_running(
    srv: Server,
    client: httpx.Client,
    anim_id: str,
    min_progress: float = 0.0,
    timeout: float = 30.0,
) -> tuple[int, float]:
    """Wait until the job runs in a worker with progress >= min_progress: (pid, progress)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = client.get(f"/v1/animations/{anim_id}").json()
        assert st["status"] in ("queued", "running"), st
        pid = job_row(srv, anim_id).get("worker_pid")
        if st["status"] == "running" and pid and st["progress"] >= min_progress:
            return int(pid), float(st["progress"])
        time.sleep(0.03)
    raise TimeoutError(f"job {anim_id} not running after {timeout} s")


def temp_files(srv: Server) -> list[str]:
    """Temporary files the server left: in its scratch space (`<data_dir>/tmp`, one directory
    per process) and in the blob store's own temp directory."""
    roots = [srv.data_dir / "tmp", srv.data_dir / "blobs" / ".tmp"]
    return sorted(str(p) for root in roots if root.is_dir() for p in root.rglob("*") if p.is_file())


def pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def wait_gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not pid_alive(pid):
            return True
        time.sleep(0.05)
    return False


def in_parallel(*calls: Any) -> None:
    """Call every function in `calls` at once, each in its own thread, and wait for all; the
    first exception raised by one of them is raised here (after all have returned)."""
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(len(calls), 1)) as pool:
        futures = [pool.submit(c) for c in calls]
    for f in futures:
        f.result()


def start_all(*starts: Any) -> None:
    """Start processes (`srv.start`, `worker.start`, a lambda) in parallel: servers that load
    the codec in their forkservers start side by side instead of one after the other."""
    in_parallel(*starts)


def stop_all(*stops: Any) -> None:
    """Stop processes (`srv.stop`, `worker.stop`) in parallel: each may wait out its grace."""
    in_parallel(*stops)
