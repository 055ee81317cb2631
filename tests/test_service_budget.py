"""The worker's memory budget without a server: real counts of every upload format (equal to
what the readers produce), streamed with bounded memory whatever the archive claims, and
refusal of what needs more than the budget."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from codec.errors import MeshwaveError
from service.jobs.budget import (
    BYTES_PER_STREAM_VERTEX_FRAME,
    BYTES_PER_VERTEX_FRAME,
    Counts,
    OverBudget,
    default_worker_budget,
    estimate_bytes,
    probe,
    resident_bytes,
    segment_bound,
)
from tests.service_helpers import REPO, grid_animation, needs_codec, npz_upload, obj_frames

BIG = 64 << 30  # a budget nothing here reaches


def _counts(paths: list[Path], mesh: Path | None = None, **kw: int) -> Counts:
    args = {"budget": BIG, "base": 0, "max_unpacked": 4 << 30, **kw}
    return probe(paths, mesh, **args)  # type: ignore[arg-type]


def _zip(path: Path, entries: list[tuple[str, bytes]], method: int) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return path


@needs_codec
@pytest.mark.parametrize(
    "method", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA]
)
def test_counts_of_obj_zip_equal_the_reader(tmp_path: Path, method: int) -> None:
    from codec.io import read_animation

    anim = grid_animation(nx=6, ny=7, frames=5)
    path = _zip(tmp_path / "f.zip", obj_frames(anim) + [("readme.txt", b"v 1 2 3\n")], method)
    c = _counts([path])
    back = read_animation(path)
    assert (c.frames, c.vertices, c.faces) == (back.frames, back.vertices, back.faces.count)
    assert not c.partial


@needs_codec
def test_counts_of_obj_files_across_chunk_boundaries(tmp_path: Path) -> None:
    """Frames over 1 MiB (the probe's piece size): lines split between pieces count once;
    CRLF, CR-only and tab-separated lines count too."""
    anim = grid_animation(nx=150, ny=200, frames=2)
    paths = []
    for i, (name, data) in enumerate(obj_frames(anim)):
        if i == 1:
            data = data.replace(b"\n", b"\r\n")
        paths.append(tmp_path / name)
        paths[-1].write_bytes(data)
    assert paths[0].stat().st_size > 1 << 20  # several pieces
    c = _counts(paths)
    assert (c.frames, c.vertices, c.faces) == (2, 30_000, anim.faces.count)
    odd = tmp_path / "odd.obj"
    odd.write_bytes(b"# c\rv 0 0 0\rv\t1 0 0\rvn 0 0 1\rvt 0 0\rv 0 1 0\rf 1 2 3\r")
    assert (_counts([odd]).vertices, _counts([odd]).faces) == (3, 1)


@needs_codec
def test_counts_of_npz_point_cache_and_gltf(tmp_path: Path) -> None:
    from codec.io import read_animation, write_animation

    anim = grid_animation(nx=5, ny=6, frames=7)
    name, data = npz_upload(anim, tmp_path)
    (tmp_path / name).write_bytes(data)
    c = _counts([tmp_path / name])
    assert (c.frames, c.vertices, c.faces) == (7, 30, anim.faces.count)
    write_animation(anim, tmp_path / "a.pc2")
    mesh = tmp_path / "mesh.obj"
    mesh.write_bytes(obj_frames(anim)[0][1])
    c = _counts([tmp_path / "a.pc2"], mesh)
    assert (c.frames, c.vertices, c.faces) == (7, 30, anim.faces.count)
    write_animation(anim, tmp_path / "a.glb")
    back = read_animation(tmp_path / "a.glb")
    c = _counts([tmp_path / "a.glb"])
    assert c.vertices >= back.vertices and c.frames >= back.frames and c.faces >= 1
    assert c.raw_bytes >= (tmp_path / "a.glb").stat().st_size


def test_truncated_npz_counts_the_real_frames(tmp_path: Path) -> None:
    """A `.npy` header claiming 10 000 frames with 3 behind it: the estimate uses 3."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": (10_000, 50, 3)}
    )
    buf.write(np.zeros((3, 50, 3), np.float32).tobytes())
    path = _zip(tmp_path / "lie.npz", [("positions.npy", buf.getvalue())], zipfile.ZIP_DEFLATED)
    c = _counts([path])
    assert (c.frames, c.vertices) == (3, 50)


def test_pc2_header_cannot_inflate_the_estimate(tmp_path: Path) -> None:
    path = tmp_path / "lie.pc2"
    header = b"POINTCACHE2\0" + np.array([1], "<i4").tobytes()
    header += np.array([100], "<i4").tobytes() + np.array([0, 1], "<f4").tobytes()
    header += np.array([1 << 30], "<i4").tobytes()  # claims 2^30 frames
    path.write_bytes(header + np.zeros((4, 100, 3), "<f4").tobytes())
    assert _counts([path]).frames == 4


def test_over_budget_is_refused_early_with_the_reason(tmp_path: Path) -> None:
    text = b"v 0.5 0.5 0.5\n" * 400_000  # 400 000 vertices, 5.6 MB
    path = _zip(tmp_path / "many.zip", [(f"{i}.obj", text) for i in range(50)],
                zipfile.ZIP_DEFLATED)  # fmt: skip
    budget = 300 << 20
    with pytest.raises(OverBudget) as err:
        _counts([path], budget=budget, base=100 << 20)
    msg = str(err.value)
    assert msg.startswith("many.zip: 0.obj:") and "50 frame(s) x at least" in msg
    assert "300 MiB" in msg and "MESHWAVE_WORKER_MEMORY_BYTES" in msg
    # the same input fits a budget its estimate is under
    need = estimate_bytes(Counts(frames=50, vertices=400_000, largest_text=len(text)), 0)
    assert need > BYTES_PER_VERTEX_FRAME * 50 * 400_000
    assert _counts([path], budget=need + 1).vertices == 400_000


def _lie_about_sizes(path: Path, size: int) -> None:
    """Rewrite every entry's uncompressed size, local and central headers, to `size`."""
    data = bytearray(path.read_bytes())
    for sig, at in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        pos = data.find(sig)
        while pos >= 0:
            data[pos + at : pos + at + 4] = size.to_bytes(4, "little")
            pos = data.find(sig, pos + 4)
    path.write_bytes(bytes(data))


def test_archive_lying_about_its_sizes_is_refused(tmp_path: Path) -> None:
    """Declared sizes are not trusted: the real inflated bytes are counted, and a member that
    inflates past what its header says is refused there (not inflated on)."""
    zeros = b"\0" * (8 << 20)
    path = _zip(tmp_path / "z.zip", [(f"{i}.obj", zeros) for i in range(8)], zipfile.ZIP_DEFLATED)
    _lie_about_sizes(path, 1000)
    assert sum(i.file_size for i in zipfile.ZipFile(path).infolist()) == 8000
    with pytest.raises(MeshwaveError, match="more than the 1000 bytes its header declares"):
        _counts([path])
    honest = _zip(tmp_path / "h.zip", [(f"{i}.obj", zeros[: 4 << 20]) for i in range(4)],
                  zipfile.ZIP_DEFLATED)  # fmt: skip
    with pytest.raises(MeshwaveError, match="16777216 uncompressed bytes, more than the limit"):
        _counts([honest], max_unpacked=8 << 20)
    assert _counts([honest]).largest_text == 4 << 20


@pytest.fixture(scope="module")
def bzip2_bomb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """128 MiB of zeros in a bzip2 member: a few hundred bytes."""
    path = tmp_path_factory.mktemp("bomb") / "bz.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_BZIP2) as zf:
        with zf.open("f.obj", "w", force_zip64=True) as fh:
            for _ in range(8):
                fh.write(b"\0" * (16 << 20))
    assert path.stat().st_size < 10_000
    return path


def test_bzip2_bomb_streams_in_bounded_memory(bzip2_bomb: Path) -> None:
    """`zipfile` inflates a bzip2 member's input in one call (the whole 128 MiB at once, and
    gigabytes for a bigger bomb); the probe holds a piece at a time and stops at the
    compression-ratio limit."""
    code = f"""
from pathlib import Path
import codec.io.zip_archive  # the base: everything imported
from service.jobs.budget import probe, resident_bytes
base = resident_bytes()
try:
    probe([Path({str(bzip2_bomb)!r})], None, budget=1 << 40, base=0, max_unpacked=1 << 40)
except Exception as exc:
    print(type(exc).__name__, str(exc).split(": ")[-1])
hwm = [x for x in open("/proc/self/status") if x.startswith("VmHWM")][0]
print(int(hwm.split()[1]) * 1024 - base)  # (ru_maxrss would keep the pytest parent's peak)
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=120, check=True)  # fmt: skip
    refusal, growth = out.stdout.strip().rsplit("\n", 1)
    assert refusal.startswith("InputError") and "compression ratio above" in refusal, refusal
    assert int(growth) < 48 << 20, growth


def test_default_budget_and_resident_bytes() -> None:
    assert default_worker_budget(2, total=24 << 30) == int((0.8 * (24 << 30) - (512 << 20)) / 2)
    assert default_worker_budget(64, total=4 << 30) == 512 << 20  # never below 512 MiB
    assert 10 << 20 < resident_bytes() < 8 << 30
    assert resident_bytes(2**22 + 12345) == 0  # no such process
    json.dumps(Counts().__dict__)  # plain numbers


def test_estimate_follows_the_segment_not_the_length() -> None:
    """The encoder holds one segment (at most 2S - 1 frames, docs/format.md 10.3): past it,
    a longer animation only adds its stream's bytes."""
    assert segment_bound(100) == 100 and segment_bound(511) == 511 and segment_bound(4000) == 511
    assert segment_bound(4000, 64, levels=3) == 127
    assert segment_bound(4000, levels=9) == 1023  # the default S rounded up to 2^9
    short, long = Counts(frames=511, vertices=3000), Counts(frames=4000, vertices=3000)
    grown = estimate_bytes(long, 0) - estimate_bytes(short, 0)
    assert grown == BYTES_PER_STREAM_VERTEX_FRAME * (4000 - 511) * 3000
    assert estimate_bytes(long, 0, segment_frames=64) < estimate_bytes(long, 0)
    # measured (benchmarks/bench_worker_memory.py, 4000 x 3000, kg 0.1): 517 MiB peak for
    # the worker with a 34 MiB base; the estimate stays above it
    assert estimate_bytes(Counts(frames=4000, vertices=3000, faces=5782), 34 << 20) > 517 << 20
