"""Shared fixtures of the codec tests: small generated animations and a small real sequence.

Everything generated here is deterministic and small (tens to a few hundred vertices, at most
~40 frames) because the encoder's rate allocation is not fast. The real sequences live in
`../shared/data` beside the checkout (override with MESHWAVE_DATA): `real_data_dir()` is the one
place that says so, for every test; tests that need them skip with the reason when it is absent.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from codec.animation import Animation, Faces
from codec.sample import sample_animation


def real_data_dir() -> Path:
    """The folder of the real public sequences (see shared/data/SOURCES.md): $MESHWAVE_DATA,
    else `shared/data` in the checkout's parent folder. It may be absent."""
    env = os.environ.get("MESHWAVE_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA_DIR = real_data_dir()
"""`real_data_dir()`, for modules that need it at import time."""

SCHEMES = ("2,0", "2,2", "4,2", "6,2")


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the codec's numba kernels once, in this process, before any test: the server
    and worker processes the service tests start then load them from the on-disk cache
    instead of each compiling them again (tens of seconds on a fresh clone)."""
    from codec.jit import warm_up

    warm_up()


def need_data(seq: str) -> Path:
    """The folder of a real sequence, or skip the calling test saying why."""
    folder = DATA_DIR / seq
    if not folder.is_dir():
        pytest.skip(f"real data folder {folder} is absent (see shared/data/SOURCES.md)")
    return folder


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The real sequences' folder (`real_data_dir()`), or skip saying why when it is absent."""
    if not DATA_DIR.is_dir():
        pytest.skip(f"real data folder {DATA_DIR} is absent (see shared/data/SOURCES.md)")
    return DATA_DIR


# ------------------------------------------------------------------------------ generators


def regular_grid(nx: int, ny: int) -> Faces:
    """Triangles of an nx x ny vertex grid, two per cell (vertex id i * ny + j)."""
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [[a, b, c], [a, c, d]]
    return Faces.from_lists(tris)


def tube(frames: int = 16, rings: int = 8, segments: int = 12, fps: float = 24.0) -> Animation:
    """The built-in bending tube (`rings * segments + 2` vertices, triangles)."""
    return sample_animation(frames=frames, rings=rings, segments=segments, fps=fps)


def grid_animation(
    nx: int = 10,
    ny: int = 12,
    frames: int = 9,
    *,
    polygons: bool = True,
    isolated: int = 0,
    seed: int = 0,
    fps: float = 25.0,
) -> Animation:
    """A wavy height-field grid of `nx * ny` vertices (+ `isolated` unreferenced ones).

    With `polygons`, faces mix triangles, quads (every third cell) and pentagons (along the
    first column of cells, a quad merged with half of the next cell); else all triangles.
    """
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    base = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1) / max(nx, ny)
    faces: list[list[int]] = []
    for i in range(nx - 1):
        skip = False
        for j in range(ny - 1):
            if skip:
                skip = False
                continue
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            if polygons and i == 0 and j % 4 == 0 and j + 2 < ny:
                c2, d2 = c + 1, d + 1  # the next cell's far corners
                faces += [[a, b, c, c2, d], [d, c2, d2]]
                skip = True
            elif polygons and (i + j) % 3 == 0:
                faces.append([a, b, c, d])
            else:
                faces += [[a, b, c], [a, c, d]]
    extra = rng.normal(size=(isolated, 3)) * 0.3
    t = np.arange(frames, dtype=float)[:, None]
    pos = np.concatenate([base, extra])[None].repeat(frames, axis=0)
    u, v = pos[:, :, 0] * max(nx, ny), pos[:, :, 1] * max(nx, ny)
    pos[:, :, 2] = 0.15 * np.sin(0.45 * u + 0.3 * t) * np.cos(0.3 * v - 0.1 * t)
    pos[:, nx * ny :, :] += 0.05 * np.sin(0.5 * t)[:, :, None]
    return Animation(pos.astype(np.float32), Faces.from_lists(faces), fps=fps, name="grid")


def disconnected_animation(frames: int = 8) -> Animation:
    """Two separate tubes side by side in one mesh (two connected components)."""
    a = tube(frames, rings=5, segments=8)
    b = tube(frames, rings=4, segments=6)
    shift = np.array([1.5, 0.0, 0.0], dtype=np.float32)
    pos = np.concatenate([a.positions, b.positions[:, ::-1] + shift], axis=1)
    flip = b.vertices - 1 - b.faces.indices  # b's vertices were reversed above
    faces = Faces(
        np.concatenate([a.faces.indices, flip + a.vertices]),
        np.concatenate([a.faces.sizes, b.faces.sizes]),
    )
    return Animation(pos, faces, fps=a.fps, name="two-tubes")


def polygon_animation(frames: int = 7, seed: int = 3) -> Animation:
    """A small mixed polygon mesh: triangles, quads, a pentagon, a hexagon, one isolated vertex.

    Face order and winding are deliberately irregular (the codec must keep them as given).
    """
    rng = np.random.default_rng(seed)
    ring = [(np.cos(a), np.sin(a), 0.0) for a in np.linspace(0, 2 * np.pi, 7)[:-1]]
    outer = [(2 * np.cos(a), 2 * np.sin(a), 0.3) for a in np.linspace(0, 2 * np.pi, 13)[:-1]]
    base = np.array([(0.0, 0.0, 0.1), *ring, *outer, (5.0, 5.0, 5.0)])  # 20 vertices
    faces = [
        [1, 2, 3, 4, 5, 6],  # hexagon (vertex 0, the centre, is only in the fan below)
        [0, 2, 1],
        [7, 8, 9, 2, 1],  # pentagon
        [9, 10, 3, 2],
        [10, 11, 12, 3],
        [3, 12, 13, 4],
        [13, 14, 15, 5, 4],  # pentagon
        [15, 16, 6, 5],
        [16, 17, 18, 1, 6],
        [18, 7, 1],
        [0, 4, 3],
    ]  # vertex 19 is isolated
    t = np.arange(frames, dtype=float)[:, None, None]
    wobble = 0.1 * np.sin(0.6 * t + rng.normal(size=(1,) + base.shape))
    pos = (base[None] + wobble).astype(np.float32)
    return Animation(pos, Faces.from_lists(faces), fps=12.0, name="polygons")


def lowrank_animation(frames: int = 24, rank: int = 2) -> Animation:
    """A tube (98 vertices) deformed by `rank` fixed displacement fields with sinusoidal
    weights: motion of exactly rank `rank`, which the trajectory basis captures."""
    a = tube(1, rings=8, segments=12)
    base = a.positions[0].astype(np.float64)
    t = np.arange(frames, dtype=np.float64)[:, None, None]
    pos = base[None].repeat(frames, axis=0)
    for k in range(rank):
        pos += np.sin(0.3 * (k + 1) * t + k) * (0.2 * np.sin(2.0 * (k + 1) * base))[None]
    return Animation(pos.astype(np.float32), a.faces, fps=24.0, name=f"rank{rank}")


def permuted(anim: Animation, seed: int = 0) -> Animation:
    """The same animation with its vertex ids randomly renumbered (faces remapped)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(anim.vertices)  # new id of old vertex i is perm[i]
    pos = np.empty_like(anim.positions)
    pos[:, perm] = anim.positions
    faces = Faces(perm[anim.faces.indices], anim.faces.sizes.copy())
    return Animation(pos, faces, fps=anim.fps, name=anim.name + "-permuted")


# ------------------------------------------------------------------------------ isolation


@dataclass
class Isolated:
    """What `run_isolated` saw: `kind` is "returned", "raised", "timeout" or "crashed"."""

    kind: str
    value: Any = None  # the return value, or the exception's type name
    message: str = ""
    seconds: float = float("nan")  # wall time of the call inside the child


def _vm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _child(conn: Any, fn: Callable[[], Any], extra_memory: int) -> None:
    import resource
    import time

    limit = _vm_bytes() + extra_memory
    resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    t0 = time.perf_counter()
    try:
        value = fn()
        conn.send(Isolated("returned", value, "", time.perf_counter() - t0))
    except BaseException as exc:  # report every failure, the parent judges it
        conn.send(Isolated("raised", type(exc).__name__, str(exc), time.perf_counter() - t0))
    conn.close()


def run_isolated(
    fn: Callable[[], Any], *, timeout: float = 2.0, extra_memory: int = 1 << 30
) -> Isolated:
    """Run `fn()` in a forked child limited to `extra_memory` more address space and killed
    after `timeout` seconds: a runaway allocation or a hang in the code under test then
    fails one test instead of exhausting the shared machine or blocking the run.
    `fn` must return something picklable."""
    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, extra_memory), daemon=True)
    proc.start()
    send.close()
    try:
        if recv.poll(timeout):
            try:
                return recv.recv()
            except EOFError:
                pass
        else:
            return Isolated("timeout", None, f"still running after {timeout} s", timeout)
        proc.join(5)
        return Isolated("crashed", proc.exitcode, f"child died with exit code {proc.exitcode}")
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        recv.close()


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="session")
def tube16() -> Animation:
    return tube(16)


@pytest.fixture(scope="session")
def tube_odd() -> Animation:
    return tube(17, rings=6, segments=10)


@pytest.fixture(scope="session")
def tube_t1() -> Animation:
    return tube(1)


@pytest.fixture(scope="session")
def tube_t2() -> Animation:
    return tube(2)


@pytest.fixture(scope="session")
def poly_anim() -> Animation:
    return polygon_animation()


@pytest.fixture(scope="session")
def isolated_anim() -> Animation:
    return grid_animation(9, 11, frames=15, isolated=3)


@pytest.fixture(scope="session")
def disconnected_anim() -> Animation:
    return disconnected_animation()


@pytest.fixture(scope="session")
def real_sequence() -> Animation:
    """walking-cat (1297 vertices, polygon faces, 35 frames), or skip when data is absent."""
    folder = need_data("walking-cat")
    from codec.io import read_animation

    anim = read_animation(folder)
    anim.name = "walking-cat"
    return anim
