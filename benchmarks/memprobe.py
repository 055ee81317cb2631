"""Peak-memory probe, run in a fresh subprocess by `benchmarks.run`.

    python -m benchmarks.memprobe encode IN.npz OUT.mwv --kg 0.1 --scheme 4,2 [--no-spatial]
    python -m benchmarks.memprobe decode IN.mwv

`IN.npz` holds `positions` (T, V, 3) float32, `indices`, `sizes` (the face arrays). Prints one
JSON line: peak resident set size (VmHWM, bytes) after imports (and the numba kernels'
warm-up: loading them from the cache is a per-process cost, not per call), after loading the
input and at the end; the file-backed resident pages at the end (`RssFile`: shared libraries,
mostly LLVM's ~100 MB; shared between processes and reclaimable, so `rss_peak - rss_file` is
the private peak); and the wall and CPU time of the codec call in seconds (cold caches).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path


def _status_bytes(field: str) -> int | None:
    """A size field of Linux /proc/self/status (`VmHWM`, `RssFile`...), bytes; None if absent."""
    try:
        for ln in Path("/proc/self/status").read_text().splitlines():
            if ln.startswith(field + ":"):
                return int(ln.split()[1]) * 1024
    except OSError:
        pass
    return None


def _rss() -> int:
    """Peak RSS of this process image so far, bytes.

    Linux `VmHWM`. Not ru_maxrss: Linux carries the parent's peak RSS at fork over execve into
    the child's ru_maxrss, so a child started by a big parent would report the parent's size.
    Elsewhere falls back to ru_maxrss (KiB on Linux)."""
    peak = _status_bytes("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _rss_file() -> int:
    """File-backed resident pages now (Linux `RssFile`), bytes; 0 where unknown."""
    return _status_bytes("RssFile") or 0


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=["encode", "decode"])
    ap.add_argument("inp")
    ap.add_argument("out", nargs="?")
    ap.add_argument("--kg", type=float, default=0.1)
    ap.add_argument("--scheme", default="4,2")
    ap.add_argument("--no-spatial", action="store_true")
    a = ap.parse_args(argv)

    import numpy as np

    from codec.animation import Animation, Faces
    from codec.coder import decode, encode
    from codec.jit import warm_up

    warm_up()
    rss_imports = _rss()
    if a.mode == "encode":
        z = np.load(a.inp)
        anim = Animation(z["positions"], Faces(z["indices"], z["sizes"]))
        del z
        rss_loaded = _rss()
        c0, t0 = _cpu(), time.perf_counter()
        data = encode(anim, kg=a.kg, scheme=a.scheme, spatial=not a.no_spatial)
        dt, dc = time.perf_counter() - t0, _cpu() - c0
        if a.out:
            Path(a.out).write_bytes(data)
    else:
        data = Path(a.inp).read_bytes()
        rss_loaded = _rss()
        c0, t0 = _cpu(), time.perf_counter()
        decode(data)
        dt, dc = time.perf_counter() - t0, _cpu() - c0
    print(json.dumps({"rss_imports": rss_imports, "rss_loaded": rss_loaded, "rss_peak": _rss(),
                      "rss_file": _rss_file(), "seconds": dt, "cpu_seconds": dc}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
