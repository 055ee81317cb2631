"""Encode / decode throughput of meshwave against Draco per frame, measured in the same run.

    python -m benchmarks.bench_speed [--data ../shared/data] [--sequences NAME ...] [--repeat 3]

For every sequence folder (OBJ frames, natural order): meshwave `encode(kg=0.1)` (default
settings) and `decode` of the whole stream and of the LF prefix alone (what a progressive
client decodes first), each with empty per-stream caches; Draco per frame (DracoPy,
compression level 10, 11 quantization bits: about the same KG on these sequences) encoding and
decoding every frame. Times are process CPU seconds (the machine may be shared; CPU time is
what a second core would not change), best of `--repeat`, one BLAS thread, with the numba
kernels already loaded (`codec.jit.warm_up`: a once-per-process cost, reported apart).
Throughput is vertex-frames per second (T x V / s). Prints a table and writes
`benchmarks/out/speed.json`. Goals (issue 2): encode >= 2 M, decode >= 5 M vf/s.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: one BLAS thread

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.data import data_dir  # noqa: E402
from benchmarks.objload import read_animation  # noqa: E402
from benchmarks.run import find_sequences, machine_info  # noqa: E402

GOAL_ENCODE = 2e6
GOAL_DECODE = 5e6
DRACO_BITS = 11


def _cpu(fn: Callable[[], Any], repeat: int, before: Callable[[], None] | None = None) -> float:
    best = float("inf")
    for _ in range(repeat):
        if before is not None:
            before()
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def _cold() -> None:
    import codec.coder

    codec.coder._mesh_of.cache_clear()


def measure(folder: Path, repeat: int) -> dict[str, Any]:
    import DracoPy

    from codec.coder import decode, encode
    from codec.container import read_stream_info

    anim = read_animation(folder)
    vf = anim.frames * anim.vertices
    data = encode(anim, kg=0.1)
    info = read_stream_info(data)
    lf_end = info.chunks[2].offset + 8 + len(info.chunks[2].payload) + 4
    rec: dict[str, Any] = {
        "frames": anim.frames,
        "vertices": anim.vertices,
        "bytes": len(data),
        "encode_s": _cpu(lambda: encode(anim, kg=0.1), max(1, repeat - 1), _cold),
        "decode_s": _cpu(lambda: decode(data), repeat, _cold),
        "decode_lf_s": _cpu(lambda: decode(data[:lf_end], levels=0), repeat, _cold),
    }
    tri = anim.faces.triangulate().astype(np.uint32)
    frames = [np.ascontiguousarray(p, dtype=np.float32) for p in anim.positions]

    def draco_encode() -> list[bytes]:
        return [
            DracoPy.encode(p, tri, quantization_bits=DRACO_BITS, compression_level=10)
            for p in frames
        ]

    coded = draco_encode()
    rec["draco_bytes"] = sum(len(c) for c in coded)
    rec["draco_encode_s"] = _cpu(draco_encode, repeat)
    rec["draco_decode_s"] = _cpu(lambda: [DracoPy.decode(c) for c in coded], repeat)
    for key in ("encode_s", "decode_s", "decode_lf_s", "draco_encode_s", "draco_decode_s"):
        rec[key.replace("_s", "_vfs")] = vf / rec[key] if rec[key] > 0 else float("inf")
    return rec


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=data_dir())
    ap.add_argument("--sequences", nargs="*")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", type=Path, default=here / "out" / "speed.json")
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        raise SystemExit(f"no data folder {a.data} (see shared/data/SOURCES.md)")
    info = machine_info()
    print("machine: " + "; ".join(f"{k}: {v}" for k, v in info.items()))
    t0 = time.process_time()
    from codec.jit import warm_up

    warm_up()
    warm = time.process_time() - t0
    print(f"numba kernels loaded (or compiled) once per process: {warm:.2f} s CPU\n")
    results = {}
    head = (
        f"{'sequence':<18}{'T x V':>12}{'enc M vf/s':>12}{'dec M vf/s':>12}{'LF-only ms':>12}"
        f"{'Draco enc':>11}{'Draco dec':>11}"
    )
    print(head + "\n" + "-" * len(head))
    for folder in find_sequences(a.data, a.sequences):
        r = measure(folder, a.repeat)
        results[folder.name] = r
        print(
            f"{folder.name:<18}{r['frames']:>5} x {r['vertices']:<5}"
            f"{r['encode_vfs'] / 1e6:>12.2f}{r['decode_vfs'] / 1e6:>12.2f}"
            f"{r['decode_lf_s'] * 1e3:>12.1f}{r['draco_encode_vfs'] / 1e6:>11.2f}"
            f"{r['draco_decode_vfs'] / 1e6:>11.2f}",
            flush=True,
        )
    print(
        f"\ngoals: encode >= {GOAL_ENCODE / 1e6:g} M, decode >= {GOAL_DECODE / 1e6:g} M vf/s "
        f"(CPU time, one thread; Draco per frame at {DRACO_BITS} bits measured in this run)"
    )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps({"machine": info, "warm_up_cpu_s": warm, "sequences": results}, indent=1)
    )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
