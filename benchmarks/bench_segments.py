"""Format v1.1 segments: rate against segment length, seams at segment boundaries, and cost and
memory against length (issue 9).

    python -m benchmarks.bench_segments rate  [--frames 1192] [--kg 0.1]
    python -m benchmarks.bench_segments seams [--frames 1192] [--segment-frames 64 256]
                                              [--overlap 0 4 8 16] [--sequence elastic-cow]
    python -m benchmarks.bench_segments seamfix [--carry 0 8 32] [--overlap 16]
    python -m benchmarks.bench_segments scale [--lengths 1600 18000] [--jobs 1 2] [--bpvf 4]
    python -m benchmarks.bench_segments real  [--kg 0.1 0.3]
    python -m benchmarks.bench_segments startup [--repeat 5]

The long sequence is chicken-crossing (../shared/data, 150 frames, 3030 vertices) played
forward and back (frames 0..149, 148..1, 0.. ...), as in the issue.

* rate: bpvf (everything counted) at a KG target for S = 64 ... 1024 and one segment.
* seams: per-frame KG (`100 ||A_t - D_t|| / ||A_t - E(A_t)||`), per-frame max error and the
  velocity error `||(D_t - D_{t-1}) - (A_t - A_{t-1})||` (a jump when played) on the frames
  next to a segment boundary (the last frame before, the first after and the cross-faded
  ones) against all others, for each S and overlap O (format 1.2's streams).
* seamfix: two ways to hide the seams measured like `seams` (cmd_seamfix): carrying the
  previous segment's error into the next one's first frames (format 1.1 as is) and
  overlapping segments cross-faded (a format change).
* scale: whole-process encode and decode (fresh `python` child each, start-up included) of
  generated sequences of the given lengths, frames made on demand from the 150 real ones (the
  input is never whole in memory), encode written segment by segment to a file, decode segment
  by segment (discarding the frames). Reports wall seconds of the whole child process (start-up
  and exit included), M vertex-frames/s and peak RSS of
  the child (VmHWM; ru_maxrss would include the parent's peak at the fork), the largest of its
  worker processes' with --jobs > 1 (ru_maxrss of the children) and the CPU seconds of the
  process and its workers (this 2-core machine is shared: wall time depends on the load, CPU
  time less). Goals: encode >= 2 M, decode >= 5 M
  vertex-frames/s, time(18000)/time(1600) <= 12, peak RSS <= 4 x one float32 segment + 250 MB.
* startup: `meshwave decode` of a small stream in a fresh process: start-up (to the decoder's
  first step; goal <= 0.4 s) and the whole command, wall and CPU, best of --repeat.
* real: bpvf of the default (v1.1) stream against codec.coder's v1.0 stream on the six
  real sequences (all shorter than the default S: one segment each).

Writes benchmarks/out/segments_<mode>.json.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.data import data_dir  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = data_dir()
OUT = ROOT / "benchmarks" / "out"
SEQ = "chicken-crossing"


def _base(seq: str = SEQ) -> Any:
    from benchmarks.objload import load_sequence

    folder = DATA / seq
    if not folder.is_dir():
        raise SystemExit(f"{folder}: data absent (see shared/data/SOURCES.md)")
    return load_sequence(folder)


def ping_pong(t: np.ndarray, period: int) -> np.ndarray:
    """Frame index of original frame t when `period` frames are played forward and back."""
    k = t % (2 * period - 2)
    return np.where(k < period, k, 2 * period - 2 - k)


def long_animation(frames: int, seq: str = SEQ) -> Any:
    """`seq` (a folder of ../shared/data) played forward and back to `frames` frames."""
    from codec.animation import Animation

    base = _base(seq)
    idx = ping_pong(np.arange(frames), base.frames)
    return Animation(base.positions[idx], base.faces, fps=30.0, name=f"{seq}-x{frames}")


def _bpvf(n: int, anim: Any) -> float:
    return 8.0 * n / (anim.frames * anim.vertices)


def cmd_rate(args: argparse.Namespace) -> list[dict[str, Any]]:
    from codec import segments

    anim = long_animation(args.frames, args.sequence)
    rows: list[dict[str, Any]] = []
    for s in [*args.segment_frames, anim.frames]:
        t0 = time.perf_counter()
        data = segments.encode(anim, kg=args.kg, segment_frames=s, jobs=args.jobs)
        sec = time.perf_counter() - t0
        row: dict[str, Any] = {"S": s if s < anim.frames else "one", "bytes": len(data),
               "bpvf": _bpvf(len(data), anim), "seconds": sec}
        rows.append(row)
        print(f"S={row['S']!s:>5}  {row['bpvf']:.4f} bpvf  {len(data)} bytes  {sec:.1f} s",
              flush=True)
    one = rows[-1]["bpvf"]
    for r in rows:
        r["vs_one"] = r["bpvf"] / one - 1.0
    return rows


def per_frame_errors(ref: np.ndarray, dec: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame KG (percent), max error and velocity error of `(T, V, 3)` decoded positions."""
    a = ref.astype(np.float64)
    d = dec.astype(np.float64)
    c = a - a.mean(axis=1, keepdims=True)
    extent = np.sqrt(np.einsum("tvc,tvc->t", c, c))
    diff = a - d
    kg = 100.0 * np.sqrt(np.einsum("tvc,tvc->t", diff, diff)) / extent
    mx = np.abs(diff).max(axis=(1, 2))
    vel = np.zeros(len(a))
    dv = np.diff(diff, axis=0)
    vel[1:] = np.sqrt(np.einsum("tvc,tvc->t", dv, dv)) / extent[1:]
    return {"kg": kg, "max": mx, "velocity": 100.0 * vel}


def cmd_seams(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The segment encoder's own streams (codec.segments, format 1.2) at each S and overlap O:
    per error kind [mean, max] near the boundaries (the last frame before and, velocity: the
    boundary frame and the O cross-faded ones after it; KG and max error: the O + 1 first
    frames after it) and [mean, max] and p95 over all other frames (_seam_stats)."""
    from codec import segments

    anim = long_animation(args.frames, args.sequence)
    rows = []
    for s in args.segment_frames:
        for o in args.overlap:
            t0 = time.perf_counter()
            data = segments.encode(anim, kg=args.kg, segment_frames=s, overlap=o, jobs=args.jobs)
            sec = time.perf_counter() - t0
            dec = segments.decode(data, full_rate=True).positions
            err = per_frame_errors(anim.positions, dec)
            firsts = np.arange(s, anim.frames - s + 1, s)  # first frame of every later segment
            row: dict[str, Any] = {"sequence": args.sequence, "S": s, "overlap": o,
                                   "boundaries": int(len(firsts)), "bytes": len(data),
                                   "bpvf": _bpvf(len(data), anim), "encode_s": sec}
            row.update(_seam_stats(err, firsts, o + 1))
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


_CHILD_ENCODE = textwrap.dedent(
    """
    import os, resource, sys, time, json
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    t_start = time.perf_counter()
    import numpy as np
    from benchmarks.bench_segments import ping_pong, _base
    from codec import segments

    frames, jobs, rate, value = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
    base = _base()
    period = base.frames

    class Generated:
        def __init__(self):
            self.frames, self.vertices, self.fps = frames, base.vertices, 30.0
            self.faces = base.faces
        def read(self, start, stop):
            return base.positions[ping_pong(np.arange(start, stop), period)]

    with open(sys.argv[5], "wb") as f:
        size = segments.encode_to(Generated(), f, jobs=jobs, **{rate: value})
    wall = time.perf_counter() - t_start
    me = resource.getrusage(resource.RUSAGE_SELF)
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime
    hwm = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) * 1024
    print(json.dumps({"bytes": size, "wall": wall, "cpu": cpu, "rss": hwm,
                      "rss_children": ch.ru_maxrss * 1024}))
    """
)

_CHILD_DECODE = textwrap.dedent(
    """
    import os, resource, sys, time, json
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    t_start = time.perf_counter()
    from pathlib import Path
    from codec import segments
    data = Path(sys.argv[1]).read_bytes()
    n = 0
    for part in segments.iter_decode(data, full_rate=True):
        n += len(part)
    wall = time.perf_counter() - t_start
    me = resource.getrusage(resource.RUSAGE_SELF)
    hwm = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) * 1024
    print(json.dumps({"frames": n, "wall": wall, "cpu": me.ru_utime + me.ru_stime,
                      "rss": hwm}))
    """
)


def _child(code: str, *argv: str) -> dict[str, Any]:
    """Run `code` in a fresh `python` (argv after it); its JSON line, with `process_wall`:
    wall seconds of the whole process (interpreter start-up and exit included) and
    `process_cpu`: CPU seconds of it and every process it waited for (its workers)."""
    import resource

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=3600)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise SystemExit(res.stderr[-3000:])
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    out["process_wall"] = wall
    out["process_cpu"] = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return out


def cmd_scale(args: argparse.Namespace) -> list[dict[str, Any]]:
    from codec.segments import DEFAULT_SEGMENT_FRAMES

    OUT.mkdir(parents=True, exist_ok=True)
    v = _base().vertices
    rows = []
    rates = [("kg", args.kg)] + ([("bpvf", args.bpvf)] if args.bpvf else [])
    for rate, value in rates:
        for jobs in args.jobs:
            for t in args.lengths:
                path = OUT / f"segments_scale_{t}_{os.getpid()}.mwv"  # runs may overlap
                enc = _child(_CHILD_ENCODE, str(t), str(jobs), rate, str(value), str(path))
                dec = _child(_CHILD_DECODE, str(path))
                bound = 4 * DEFAULT_SEGMENT_FRAMES * v * 12 + 250 * 2**20
                row = {
                    "rate": f"{rate} {value:g}", "jobs": jobs, "frames": t, "vertices": v,
                    "bpvf": 8.0 * enc["bytes"] / (t * v),
                    "encode_s": enc["process_wall"],
                    "encode_Mvfs": t * v / enc["process_wall"] / 1e6,
                    "encode_cpu_s": enc["process_cpu"],
                    "encode_rss_MB": enc["rss"] / 2**20,
                    "encode_worker_rss_MB": enc["rss_children"] / 2**20,
                    "decode_s": dec["process_wall"],
                    "decode_Mvfs": t * v / dec["process_wall"] / 1e6,
                    "decode_cpu_s": dec["process_cpu"],
                    "load_avg": os.getloadavg()[0],
                    "decode_rss_MB": dec["rss"] / 2**20, "rss_bound_MB": bound / 2**20,
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
                path.unlink(missing_ok=True)
    return rows


def _seam_stats(
    err: dict[str, np.ndarray], firsts: np.ndarray, span: int
) -> dict[str, list[float]]:
    """Per error kind: [mean, max] over the frames next to a boundary (the last before and
    the `span` first after; the velocity error of the boundary and `span - 1` next frames)
    and [mean, max, p95] over all others."""
    t = len(err["kg"])
    near = np.zeros(t, dtype=bool)
    for f in firsts:
        near[f - 1 : f + span] = True
    out = {}
    for key, v in err.items():
        if key == "velocity":
            at = np.concatenate([v[f : f + span] for f in firsts])
            inner = v[~near][1:]
        else:
            at, inner = v[near], v[~near]
        out[key] = [float(at.mean()), float(at.max()), float(inner.mean()), float(inner.max()),
                    float(np.percentile(inner, 95))]
    return out


def cmd_seamfix(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Two ways to hide the seams, each segment coded by codec.coder as the segment encoder
    does (docs/format.md 10.8): `carry F` (format 1.1 as is) adds the previous segment's
    decoded error at its last frame to this segment's first F input frames, fading out
    linearly (segments then depend on each other: no parallel encoding); `overlap O` (a format
    change) codes every segment but the last with the next segment's first O frames too and
    cross-fades the two decodes over them (weights (i + 1) / (O + 1))."""
    from codec import coder
    from codec.animation import Animation
    from codec.container import plan_segments

    anim = long_animation(args.frames, args.sequence)
    pos = np.asarray(anim.positions, dtype=np.float32)
    t, s_len = anim.frames, args.segment_frames
    plan = plan_segments(t, s_len)
    firsts = np.array([first for first, _ in plan[1:]])
    rows = []
    for kind, n in [("carry", f) for f in args.carry] + [("overlap", o) for o in args.overlap]:
        out = np.zeros(pos.shape, dtype=np.float64)
        total, carry, tail = 0, None, None
        for i, (first, count) in enumerate(plan):
            stop = first + count
            ext = stop + n if kind == "overlap" and i < len(plan) - 1 else stop
            x = pos[first:ext].astype(np.float64)
            if kind == "carry" and carry is not None and n:
                w = np.clip(1.0 - np.arange(count) / n, 0.0, 1.0)
                x += w[:, None, None] * carry[None]
            data = coder.encode(Animation(x.astype(np.float32), anim.faces, fps=30.0), kg=args.kg)
            total += len(data)
            dec = coder.decode(data).positions.astype(np.float64)
            out[first:stop] = dec[:count]
            if kind == "overlap" and tail is not None:
                w = (np.arange(n) + 1.0) / (n + 1.0)
                out[first : first + n] = (1 - w)[:, None, None] * tail + w[:, None, None] * dec[:n]
            tail = dec[count:] if ext > stop else None
            carry = dec[count - 1] - pos[stop - 1]
        err = per_frame_errors(pos, out.astype(np.float32))
        span = n + 1 if kind == "overlap" else 1
        row: dict[str, Any] = {"S": s_len, kind: n, "bpvf": _bpvf(total, anim)}
        row.update(_seam_stats(err, firsts, span))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def cmd_real(args: argparse.Namespace) -> list[dict[str, Any]]:
    from benchmarks.objload import load_sequence
    from codec import coder, segments

    rows = []
    folders = sorted(d for d in DATA.iterdir() if d.is_dir() and any(d.glob("*.obj")))
    for folder in folders:
        if args.sequences and folder.name not in args.sequences:
            continue
        anim = load_sequence(folder)
        for kg in args.kg:
            v10 = coder.encode(anim, kg=kg)
            v11 = segments.encode(anim, kg=kg)
            row = {"sequence": folder.name, "kg": kg, "v1.0_bpvf": _bpvf(len(v10), anim),
                   "v1.1_bpvf": _bpvf(len(v11), anim), "extra_bytes": len(v11) - len(v10)}
            row["rise"] = row["v1.1_bpvf"] / row["v1.0_bpvf"] - 1.0
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


_CHILD_STARTUP = textwrap.dedent(
    """
    import json, resource, sys, time
    import codec.segments as segments
    began = {}
    real = segments.plan_decode

    def plan_decode(*args, **kwargs):  # the decoder's first step: start-up ends here
        if not began:
            u = resource.getrusage(resource.RUSAGE_SELF)
            began.update(cpu=u.ru_utime + u.ru_stime, at=time.time())
        return real(*args, **kwargs)

    segments.plan_decode = plan_decode
    from codec.cli import main
    code = main(sys.argv[1:])
    u = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"code": code, "began_at": began["at"], "began_cpu": began["cpu"],
                      "cpu": u.ru_utime + u.ru_stime, "ended_at": time.time()}))
    """
)


def cmd_startup(args: argparse.Namespace) -> list[dict[str, Any]]:
    """`meshwave decode` of a small stream (chicken-crossing, 150 frames, KG 0.3 %) in a
    fresh process, best of --repeat: start-up (process start to the decoder's first step,
    `plan_decode`: interpreter, imports, argument parsing, reading the file) and the whole
    command; the kernels' loading falls in the decode (they load on first use)."""
    from codec import segments

    OUT.mkdir(parents=True, exist_ok=True)
    src = OUT / f"startup_{os.getpid()}.mwv"
    dst = OUT / f"startup_{os.getpid()}.npz"
    src.write_bytes(segments.encode(_base(), kg=0.3, jobs=1))
    rows = []
    for _ in range(args.repeat):
        t0 = time.time()
        out = _child(_CHILD_STARTUP, "decode", str(src), str(dst))
        rows.append({"bytes": src.stat().st_size, "startup_s": out["began_at"] - t0,
                     "startup_cpu_s": out["began_cpu"], "whole_s": out["process_wall"],
                     "whole_cpu_s": out["process_cpu"], "load_avg": os.getloadavg()[0]})
        print(json.dumps(rows[-1]), flush=True)
    src.unlink(missing_ok=True)
    dst.unlink(missing_ok=True)
    best = {k: min(r[k] for r in rows) for k in rows[0] if k != "bytes"}
    print("best:", json.dumps(best))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    p = sub.add_parser("rate")
    p.add_argument("--sequence", default=SEQ, help="a ../shared/data sequence, played to and fro")
    p.add_argument("--frames", type=int, default=1192)
    p.add_argument("--kg", type=float, default=0.1)
    p.add_argument("--segment-frames", type=int, nargs="+", default=[64, 128, 256, 512, 1024])
    p.add_argument("--jobs", type=int, default=1)
    p = sub.add_parser("seams")
    p.add_argument("--sequence", default=SEQ, help="a ../shared/data sequence, played to and fro")
    p.add_argument("--frames", type=int, default=1192)
    p.add_argument("--kg", type=float, default=0.1)
    p.add_argument("--segment-frames", type=int, nargs="+", default=[64, 256])
    p.add_argument("--overlap", type=int, nargs="+", default=[0, 4, 8, 16])
    p.add_argument("--jobs", type=int, default=1)
    p = sub.add_parser("seamfix")
    p.add_argument("--sequence", default=SEQ, help="a ../shared/data sequence, played to and fro")
    p.add_argument("--frames", type=int, default=1192)
    p.add_argument("--kg", type=float, default=0.1)
    p.add_argument("--segment-frames", type=int, default=256)
    p.add_argument("--carry", type=int, nargs="*", default=[0, 8, 32])
    p.add_argument("--overlap", type=int, nargs="*", default=[16])
    p = sub.add_parser("scale")
    p.add_argument("--lengths", type=int, nargs="+", default=[1600, 18000])
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    p.add_argument("--kg", type=float, default=0.1)
    p.add_argument("--bpvf", type=float, default=None)
    p = sub.add_parser("real")
    p.add_argument("--kg", type=float, nargs="+", default=[0.1, 0.3])
    p.add_argument("--sequences", nargs="*")
    p = sub.add_parser("startup")
    p.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    modes = {"rate": cmd_rate, "seams": cmd_seams, "seamfix": cmd_seamfix, "scale": cmd_scale,
             "real": cmd_real, "startup": cmd_startup}
    rows = modes[args.mode](args)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"segments_{args.mode}.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
