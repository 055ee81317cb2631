"""Load time of each real OBJ sequence: codec.io's parser against trimesh (frames per second).

Usage: python benchmarks/bench_io.py [DATA_DIR] [--trimesh-frames N] [--json OUT]
       python benchmarks/bench_io.py --large [--vertices N]

`--large` measures, each in a fresh child process (peak RSS: its VmHWM), a generated
single-frame OBJ of N vertices (default 2 M) parsed whole (`parse_obj` on the file's bytes) and
piece by piece (`parse_obj_stream`), and a 256 MiB `v 0 0 0` deflate zip bomb read with the
default limits (refused: time and peak RSS until the refusal).

DATA_DIR defaults to ../shared/data beside the repo. trimesh is timed on the first N frames of
each sequence (default 8) with `process=False, maintain_order=True`, which keeps the file's
vertex order like our reader does (trimesh's import cost is paid before timing). Times are CPU
seconds of this process (`time.process_time`), so other load on a shared machine does not
count; wall-clock seconds are reported too. Also times a GLB write + read of each sequence.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.data import data_dir  # noqa: E402
from codec.io import natural_key, read_animation, write_animation  # noqa: E402


def _frames(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.obj"), key=lambda p: natural_key(p.name))


def bench_sequence(folder: Path, trimesh_frames: int) -> dict[str, float | int | str]:
    files = _frames(folder)
    size = sum(p.stat().st_size for p in files)
    for p in files:  # warm the page cache so both readers see the same conditions
        p.read_bytes()
    w0, t0 = time.perf_counter(), time.process_time()
    anim = read_animation(folder)
    ours, ours_wall = time.process_time() - t0, time.perf_counter() - w0
    row: dict[str, float | int | str] = {
        "sequence": folder.name, "frames": anim.frames, "vertices": anim.vertices,
        "faces": anim.faces.count, "megabytes": round(size / 1e6, 1),
        "ours_cpu_s": round(ours, 3), "ours_wall_s": round(ours_wall, 3),
        "ours_fps": round(anim.frames / ours, 1),
        "ours_MBps": round(size / 1e6 / ours, 1),
    }
    try:
        import trimesh
    except ImportError:
        return row
    sub = files[:trimesh_frames]
    trimesh.load(sub[0], process=False, maintain_order=True)  # import and warm-up
    t0 = time.process_time()
    for p in sub:
        trimesh.load(p, process=False, maintain_order=True)
    tm = time.process_time() - t0
    row["trimesh_fps"] = round(len(sub) / tm, 1)
    row["speedup"] = round(float(row["ours_fps"]) / float(row["trimesh_fps"]), 1)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "a.glb"
        t0 = time.process_time()
        write_animation(anim, out)
        row["glb_write_cpu_s"] = round(time.process_time() - t0, 3)
        t0 = time.process_time()
        read_animation(out)
        row["glb_read_cpu_s"] = round(time.process_time() - t0, 3)
        row["glb_MB"] = round(out.stat().st_size / 1e6, 1)
    return row


_CHILD = """
import json, sys, time
from pathlib import Path
from codec.errors import InputError
from codec.io.obj import parse_obj, parse_obj_stream
from codec.io.obj_sequence import file_chunks
from codec.io import read_animation
mode, path = sys.argv[1], Path(sys.argv[2])
t0 = time.process_time()
err = None
try:
    if mode == "whole":
        n = len(parse_obj(path.read_bytes(), str(path)).positions)
    elif mode == "pieces":
        n = len(parse_obj_stream(file_chunks(path), str(path)).positions)
    else:
        n = read_animation(path).vertices
except InputError as e:
    err, n = str(e), 0
print(json.dumps({"mode": mode, "vertices": n, "cpu_s": round(time.process_time() - t0, 2),
                  # VmHWM: ru_maxrss would carry the parent's peak over exec
                  "peak_rss_MB": round(int([ln for ln in open("/proc/self/status")
                                            if ln.startswith("VmHWM")][0].split()[1]) / 1024),
                  "error": err}))
"""


def _child(mode: str, path: Path) -> dict[str, object]:
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _CHILD, mode, str(path)], cwd=root,
                         capture_output=True, text=True, check=True)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def bench_large(vertices: int) -> list[dict[str, object]]:
    """Peak RSS and CPU of parsing a large OBJ whole vs piece by piece, and of a zip bomb."""
    import zipfile

    import numpy as np

    rows = []
    with tempfile.TemporaryDirectory() as d:
        big = Path(d) / "big.obj"
        rng = np.random.default_rng(0)
        with open(big, "w") as f:
            for k in range(0, vertices, 1 << 18):
                pos = rng.normal(size=(min(1 << 18, vertices - k), 3))
                f.write("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pos.tolist()))
            tri = np.arange(vertices - 2)
            for k in range(0, len(tri), 1 << 18):
                t = tri[k : k + (1 << 18)] + 1
                f.write("".join(f"f {a} {a + 1} {a + 2}\n" for a in t.tolist()))
        mb = round(big.stat().st_size / 1e6, 1)
        for mode in ("whole", "pieces"):
            rows.append({**_child(mode, big), "file_MB": mb})
        bomb = Path(d) / "bomb.zip"
        block = b"v 0 0 0\n" * (1 << 17)
        with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf, \
                zf.open("f.obj", "w", force_zip64=True) as fp:
            for _ in range(256):
                fp.write(block)
        rows.append({**_child("read", bomb), "file_MB": round(bomb.stat().st_size / 1e6, 2)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", type=Path, default=data_dir())
    ap.add_argument("--trimesh-frames", type=int, default=8)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--large", action="store_true", help="large-file and zip-bomb memory")
    ap.add_argument("--vertices", type=int, default=2_000_000)
    args = ap.parse_args()
    if args.large:
        for row in bench_large(args.vertices):
            print(json.dumps(row))
        return
    if not args.data.is_dir():
        sys.exit(f"{args.data}: data folder absent (see shared/data/SOURCES.md)")
    rows = [bench_sequence(d, args.trimesh_frames)
            for d in sorted(args.data.iterdir()) if d.is_dir() and any(d.glob("*.obj"))]
    keys = list(rows[0])
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(str(r.get(k, "")) for k in keys))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
