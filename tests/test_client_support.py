"""Shared helpers of the client tests: a real server process on loopback, generated OBJ frames.

No tests here. The fixtures skip (with the reason) only while the server or the codec has not
landed, i.e. while `service.app` / `service.server` / `codec.coder` are not importable.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import DATA_DIR

REPO = Path(__file__).resolve().parents[1]
API_KEY = "test-key-0123456789"
DATA = DATA_DIR  # the real sequences (tests.conftest.real_data_dir)


def require_stack() -> None:
    """Skip unless the server and the codec can be imported."""
    for mod in ("codec.coder", "codec.container", "codec.io", "service.app", "service.server"):
        try:
            importlib.import_module(mod)
        except ImportError as exc:
            pytest.skip(f"{mod} not importable yet ({exc}); the client tests need the real stack")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(url: str, proc: subprocess.Popen[bytes] | None, timeout: float = 30.0) -> None:
    """Poll `url` (a /healthz) until it answers 200; fail with the server's output if it dies."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
            raise RuntimeError(f"server exited with {proc.returncode}:\n{out[-4000:]}")
        try:
            if httpx.get(url, timeout=1.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{url} not healthy after {timeout} s")


def stop(proc: subprocess.Popen[bytes]) -> str:
    """Terminate the process we started (SIGTERM, then SIGKILL); return its output."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.stdout.read().decode(errors="replace") if proc.stdout else ""


@dataclass
class Server:
    url: str
    api_key: str | None
    data_dir: Path
    proc: subprocess.Popen[bytes]


@contextlib.contextmanager
def run_server(
    data_dir: Path, *, api_key: str | None = API_KEY, workers: int = 1
) -> Iterator[Server]:
    """`meshwave serve` (via `python -m service.cli`) on a free loopback port."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHWAVE_")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["MESHWAVE_LOG_LEVEL"] = "warning"
    if api_key:
        env["MESHWAVE_API_KEYS"] = api_key
    cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--data-dir", str(data_dir), "--workers", str(workers)]
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url + "/healthz", proc)
        yield Server(url, api_key, data_dir, proc)
    finally:
        stop(proc)


def write_obj_frames(folder: Path, frames: int = 17, n: int = 9, *, seed: int = 0) -> np.ndarray:
    """A waving n x n grid as OBJ frames 1.obj..; returns the (T, V, 3) positions written."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    base = np.stack([u.ravel(), v.ravel(), np.zeros(n * n)], axis=1)
    phase = rng.uniform(0, 2 * np.pi)
    t = np.arange(frames)[:, None]
    pos = np.repeat(base[None], frames, axis=0)
    pos[:, :, 2] = 0.2 * np.sin(2 * np.pi * (base[None, :, 0] + t / frames) + phase)
    pos[:, :, 0] += 0.05 * t / frames
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    face_lines = "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
    for k in range(frames):
        lines = "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pos[k])
        (folder / f"{k + 1}.obj").write_text(lines + face_lines)
    return pos.astype(np.float32)


def frame_paths(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.obj"), key=lambda p: int(p.stem))
