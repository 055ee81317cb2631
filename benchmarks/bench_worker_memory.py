"""Peak memory of one service encoding job on a long generated input (the worker's code, in a
fresh process, as the service runs it), and the budget's estimate for it.

    python -m benchmarks.bench_worker_memory --frames 4000 --nx 50 --ny 60 [--worker PATH]

`--jobs N` encodes segments 1.. in N forked processes (what a job given N idle worker slots
does; the peak printed is the parent's). `--worker PATH` runs another version of
service/jobs/worker.py (e.g. the one before segment encoding:
`git show REV:service/jobs/worker.py > /tmp/old_worker.py`). Prints frames,
vertices, seconds, the child's peak RSS (VmHWM) and the estimate of service.jobs.budget.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHILD = r"""
import importlib.util, json, sys, time
spec = json.loads(sys.argv[1])
path = sys.argv[2]
if path:
    s = importlib.util.spec_from_file_location("old_worker", path)
    mod = importlib.util.module_from_spec(s); s.loader.exec_module(mod)
else:
    import service.jobs.worker as mod
from service.jobs.budget import resident_bytes
base = resident_bytes()
t0 = time.perf_counter()
import resource
if path:  # an older worker.py: the spec as a dict
    res = mod.encode_job(spec, lambda m: None)
else:  # the typed spec (service.jobs.spec.WorkerSpec)
    from pathlib import Path
    from service.jobs.spec import EncodeParams, WorkerSpec
    ws = WorkerSpec(frames=[Path(f) for f in spec["frames"]], mesh=None,
                    params=EncodeParams.from_dict(spec["params"]), out=Path(spec["out"]),
                    input_dir=Path(spec["out"]).parent, max_unpacked=spec["max_unpacked"],
                    memory_budget=None, memory_limit=None, jobs=spec["jobs"])
    res = mod.encode_job(ws, lambda m: None).to_dict()
dt = time.perf_counter() - t0
ru = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
cpu = sum(r.ru_utime + r.ru_stime for r in ru)
hwm = 0
for line in open("/proc/self/status"):
    if line.startswith("VmHWM:"):
        hwm = int(line.split()[1]) * 1024
print(json.dumps({"seconds": dt, "cpu": cpu, "peak": hwm, "base": base, "bytes": res["bytes"],
                  "kg": res["kg"], "segments": len(res.get("segments") or [1])}))
"""


def generate(path: Path, frames: int, nx: int, ny: int) -> int:
    """A waving nx*ny grid of `frames` frames written as a stored (memory-mappable) npz."""
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 2, ny), indexing="ij")
    base = np.stack([u.ravel(), v.ravel(), np.zeros(nx * ny)], axis=1).astype(np.float32)
    pos = np.empty((frames, nx * ny, 3), np.float32)
    for t in range(frames):
        w = t / 60.0
        pos[t] = base
        pos[t, :, 2] = 0.25 * np.sin(2 * np.pi * (base[:, 0] + w)) * base[:, 1]
        pos[t, :, 0] += 0.1 * np.sin(w)
    tris = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            tris += [(a, b, c), (a, c, d)]
    np.savez(path, positions=pos, faces=np.array(tris, np.int32))
    return nx * ny


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--nx", type=int, default=50)
    ap.add_argument("--ny", type=int, default=60)
    ap.add_argument("--kg", type=float, default=0.1)
    ap.add_argument("--worker", default="", help="another worker.py to run instead")
    ap.add_argument("--jobs", type=int, default=1, help="segment processes (the worker's jobs)")
    args = ap.parse_args()
    from service.jobs.budget import estimate_bytes, probe

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "long.npz"
        v = generate(src, args.frames, args.nx, args.ny)
        counts = probe([src], None, budget=1 << 50, base=0, max_unpacked=1 << 40)
        spec = {
            "frames": [str(src)], "mesh": None, "params": {"kg": args.kg, "levels": 4},
            "out": str(Path(tmp) / "out.mwv"), "max_unpacked": 1 << 40, "jobs": args.jobs,
        }  # fmt: skip
        t0 = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-c", CHILD, json.dumps(spec), args.worker],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        if out.returncode:
            sys.exit(out.stderr[-3000:])
        res = json.loads(out.stdout.strip().splitlines()[-1])
        res["wall"] = time.perf_counter() - t0
    est = estimate_bytes(counts, res["base"])
    print(
        f"{args.frames} frames x {v} vertices ({args.frames * v / 1e6:.1f} M vertex-frames), "
        f"{res['segments']} segment(s), jobs {args.jobs}: encode+verify {res['seconds']:.1f} s "
        f"(CPU {res['cpu']:.1f} s), peak RSS "
        f"{res['peak'] >> 20} MiB (worker base {res['base'] >> 20} MiB), estimate "
        f"{est >> 20} MiB, stream {res['bytes']} bytes, KG {res['kg']:.4f} %"
    )


if __name__ == "__main__":
    _ = importlib.util  # (used by the child)
    main()
