"""Rate-distortion, speed and memory benchmark of meshwave against the baselines.

    python -m benchmarks.run [--quick] [--sequences NAME ...] [--out benchmarks/out]
                             [--data ../shared/data] [--no-meshwave] [--resume]

For every sequence folder (OBJ frames, natural order) it finds, per codec, the smallest stream
with KG <= each target (0.05, 0.1, 0.3, 1 %; plus 0.03 and 2 % for the plots), measures
encode/decode throughput (vertex-frames per second) at KG 0.1 % and meshwave's peak memory
in subprocesses, then prints tables and writes `report.md`, `results.json` and one R-D plot
(`rd_<sequence>.png`, KG % vs bpvf) per sequence into `--out`. `--resume` reuses the points
already in `results.json`. Timings are wall clock on a possibly shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import baselines as bl
from benchmarks.data import data_dir
from benchmarks.objload import frame_files, natural_key, read_animation
from codec.animation import Animation
from codec.metrics import bpvf, kg_error

TABLE_TARGETS = (0.05, 0.1, 0.3, 1.0)
PLOT_EXTRA = (0.03, 2.0)
SCHEMES = ("2,0", "2,2", "4,2", "6,2")
QUICK_SEQUENCES = ("walking-cat",)
THROUGHPUT_KG = 0.1


# ============================================================================ records
@dataclass
class RDPoint:
    """One codec at one KG target: the stream found and what it achieved."""

    codec: str
    target: float
    n_bytes: int | None  # None: target not reached
    bpvf: float | None
    kg: float | None
    param: str = ""
    enc_s: float | None = None  # encode wall time (without parameter search), s
    dec_s: float | None = None
    enc_cpu: float | None = None  # the same in process CPU time, s
    dec_cpu: float | None = None


def machine_info() -> dict[str, str]:
    """CPU model, cores, RAM, Python and numpy versions."""
    cpu = "unknown"
    try:
        for ln in Path("/proc/cpuinfo").read_text().splitlines():
            if ln.startswith("model name"):
                cpu = ln.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    ram = "unknown"
    try:
        for ln in Path("/proc/meminfo").read_text().splitlines():
            if ln.startswith("MemTotal"):
                ram = f"{int(ln.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    load = "n/a"
    try:
        load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        pass
    head = "unknown"
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).resolve().parent,
                              timeout=10).stdout.strip() or head
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "git HEAD": head,
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "ram": ram,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load average at start": load,
    }


def meshwave_available() -> str | None:
    """None if `codec.coder` imports, else the reason."""
    try:
        from codec.coder import decode, encode  # noqa: F401
    except Exception as e:  # noqa: BLE001 - any import failure means: skip meshwave
        return f"{type(e).__name__}: {e}"
    return None


# ============================================================================ codecs
_LAST_CPU = [0.0]


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(fn(), wall seconds); the CPU seconds of the call are left in `_LAST_CPU[0]`."""
    c0 = time.process_time()
    t0 = time.perf_counter()
    out = fn()
    _LAST_CPU[0] = time.process_time() - c0
    return out, time.perf_counter() - t0


def _point(codec: str, target: float, anim: Animation, n: int | None, kg: float | None,
           param: str = "") -> RDPoint:
    b = bpvf(n, anim.frames, anim.vertices) if n is not None else None
    return RDPoint(codec, target, n, b, kg, param)


def run_pca(anim: Animation, targets: list[float], quick: bool,
            log: Callable[[str], None], plain: bool = False) -> list[RDPoint]:
    """PCA at each target; `plain`: the textbook variant only ((T, 3V) layout, per-frame
    centroid removed, no basis prediction), to compare with other measurements."""
    models: dict[tuple[str, bool], bl.PCAModel] = {}
    name = "PCA plain (T,3V)" if plain else "PCA"
    kw: dict[str, Any] = {"layouts": ["T3V"], "centers": [True], "spatial": False} if plain \
        else {}
    out = []
    for t in targets:
        try:
            r, dt = _timed(partial(bl.pca_search, anim, t, models=models, quick=quick, **kw))
        except ValueError as e:
            log(f"    {name} KG {t}: {e}")
            out.append(_point(name, t, anim, None, None))
            continue
        p = r.params
        if r.kg > t:
            log(f"    PCA KG {t}: decoded KG {r.kg:.5f} exceeds the target (float32 output)")
        pt = _point(name, t, anim, r.n_bytes, r.kg,
                    f"{p.layout} center={p.center} K={p.K} qc={p.q_coef:.3g} "
                    f"qb/qc={p.q_basis / p.q_coef:.2g} spatial={p.spatial}")
        if t == THROUGHPUT_KG:
            # encode includes the SVD, not the search
            data, pt.enc_s = _timed(partial(bl.pca_encode, anim, p))
            pt.enc_cpu = _LAST_CPU[0]
            _, pt.dec_s = _timed(partial(bl.pca_decode, data))
            pt.dec_cpu = _LAST_CPU[0]
        log(f"    {name:<10} KG<={t:<5} {pt.bpvf:7.3f} bpvf  KG {r.kg:.4f}  "
            f"[{pt.param}]  search {dt:.0f}s")
        out.append(pt)
    return out


def run_delta(anim: Animation, targets: list[float], compressor: str,
              log: Callable[[str], None]) -> tuple[list[RDPoint], list[bl.Point]]:
    name = f"delta+{compressor}"

    # quality parameter: bits = -log2(step / bbox diagonal)
    def fn(a: Animation, bits: float) -> tuple[int, np.ndarray]:
        return bl.delta_baseline(a, 2.0**-bits, compressor)

    def dist(a: Animation, bits: float) -> float:
        return bl.delta_distortion(a, 2.0**-bits)

    out, sweep = [], []
    for t in targets:
        r = bl.bisect_to_kg(fn, anim, t, 2.0, 26.0, log=False, distortion=dist, scan=13,
                            iters=30, rel_tol=0.002)
        sweep += r.evaluated
        if r.best is None:
            out.append(_point(name, t, anim, None, None))
            continue
        step = 2.0**-r.best.param
        pt = _point(name, t, anim, r.best.n_bytes, r.best.kg, f"step={step:.3g}*diag")
        if t == THROUGHPUT_KG:
            data, pt.enc_s = _timed(partial(bl.delta_encode, anim, step, compressor,
                                            layout=bl.delta_best_layout(anim, compressor)))
            pt.enc_cpu = _LAST_CPU[0]
            _, pt.dec_s = _timed(partial(bl.delta_decode, data))
            pt.dec_cpu = _LAST_CPU[0]
        log(f"    {name:<10} KG<={t:<5} {pt.bpvf:7.3f} bpvf  KG {pt.kg:.4f}  [{pt.param}]")
        out.append(pt)
    return out, sweep


def run_draco(anim: Animation, targets: list[float],
              log: Callable[[str], None]) -> tuple[list[RDPoint], list[bl.Point]]:
    out, sweep = [], []
    memo: dict[float, tuple[bl.Point, np.ndarray | None]] = {}
    for t in targets:
        r = bl.bisect_to_kg(bl.draco_baseline, anim, t, 6.0, 22.0, log=False, scan=5,
                            iters=9, rel_tol=0.01, memo=memo)
        sweep += r.evaluated
        if r.best is None:
            out.append(_point("Draco/frame", t, anim, None, None))
            continue
        pt = _point("Draco/frame", t, anim, r.best.n_bytes, r.best.kg,
                    f"eff_bits={r.best.param:.2f}")
        if t == THROUGHPUT_KG:
            frames, pt.enc_s = _timed(partial(bl.draco_encode, anim, r.best.param))
            pt.enc_cpu = _LAST_CPU[0]
            # decode alone (the vertex matching for the error is not part of a decoder)
            _, pt.dec_s = _timed(partial(_draco_decode_all, frames))
            pt.dec_cpu = _LAST_CPU[0]
        log(f"    Draco/frame KG<={t:<5} {pt.bpvf:7.3f} bpvf  KG {pt.kg:.4f}  [{pt.param}]")
        out.append(pt)
    return out, sweep


def _draco_decode_all(frames: list[bytes]) -> list[Any]:
    import DracoPy

    return [DracoPy.decode(f) for f in frames]


def run_gltfpack(anim: Animation, targets: list[float],
                 log: Callable[[str], None]) -> tuple[list[RDPoint], list[bl.Point]]:
    """gltfpack -cc at the smallest integer -vp (position bits, <= 16) meeting each target."""
    from benchmarks.gltfpack_baseline import gltfpack_baseline

    out, sweep = [], []
    memo: dict[float, tuple[bl.Point, np.ndarray | None]] = {}
    for t in targets:
        r = bl.bisect_to_kg(gltfpack_baseline, anim, t, 4, 16, integer=True, log=False, scan=4,
                            iters=6, memo=memo)
        sweep += r.evaluated
        if r.best is None:
            log(f"    gltfpack    KG<={t}: not reached with -vp <= 16")
            out.append(_point("gltfpack -cc", t, anim, None, None))
            continue
        pt = _point("gltfpack -cc", t, anim, r.best.n_bytes, r.best.kg,
                    f"-vp {int(r.best.param)}")
        log(f"    gltfpack    KG<={t:<5} {pt.bpvf:7.3f} bpvf  KG {pt.kg:.4f}  [{pt.param}]")
        out.append(pt)
    return out, sweep


def meshwave_name(scheme: str, spatial: bool) -> str:
    return f"meshwave [{scheme}] {'spatial' if spatial else 'iid'}"


def run_meshwave(anim: Animation, targets: list[float], scheme: str, spatial: bool,
                 log: Callable[[str], None]) -> list[RDPoint]:
    """`encode(anim, kg=target)`; if the decoded KG overshoots, the request is lowered by the
    overshoot ratio (at most 4 tries) and the best feasible stream kept."""
    import codec.coder
    from codec.coder import decode, encode

    def cold() -> None:  # time every call with empty memo caches (e.g. decoded connectivity)
        for f in vars(codec.coder).values():
            if callable(getattr(f, "cache_clear", None)):
                f.cache_clear()

    name = meshwave_name(scheme, spatial)
    out = []
    for t in targets:
        req = t
        best: tuple[int, float, float, float, float, float, float] | None = None
        tries = []
        for _ in range(4):
            try:
                cold()
                data, te = _timed(partial(encode, anim, kg=req, scheme=scheme,
                                          spatial=spatial))
                ce = _LAST_CPU[0]
                cold()
                dec, td = _timed(partial(decode, data))
                cd = _LAST_CPU[0]
            except Exception as e:  # noqa: BLE001 - record and go on with the other points
                log(f"    {name} KG {t}: encode/decode failed: {type(e).__name__}: {e}")
                break
            kg = kg_error(anim.positions, dec.positions)
            tries.append((req, len(data), kg))
            if kg <= t * (1 + 1e-9):
                if best is None or len(data) < best[0]:
                    best = (len(data), kg, req, te, td, ce, cd)
                break
            req *= 0.99 * t / kg
        if best is None:
            log(f"    {name} KG<={t}: not reached, tries {tries}")
            out.append(_point(name, t, anim, None, None))
            continue
        pt = _point(name, t, anim, best[0], best[1], f"kg request {best[2]:.4g}")
        pt.enc_s, pt.dec_s, pt.enc_cpu, pt.dec_cpu = best[3:]
        log(f"    {name:<24} KG<={t:<5} {pt.bpvf:7.3f} bpvf  KG {pt.kg:.4f}  enc {best[3]:.1f}s "
            f"dec {best[4]:.1f}s (cpu {best[5]:.1f}s, {best[6]:.1f}s)")
        out.append(pt)
    return out


def memory_probe(anim: Animation, workdir: Path, scheme: str = "4,2",
                 spatial: bool = True) -> dict[str, Any]:
    """Peak RSS of meshwave encode (kg 0.1) and decode, each in a fresh subprocess."""
    workdir.mkdir(parents=True, exist_ok=True)
    npz = workdir / "probe_input.npz"
    mwv = workdir / "probe.mwv"
    np.savez(npz, positions=np.asarray(anim.positions, dtype=np.float32),
             indices=anim.faces.indices, sizes=anim.faces.sizes)
    res: dict[str, Any] = {"input_f32": int(anim.frames * anim.vertices * 12)}
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + \
        env.get("PYTHONPATH", "")
    cmds = {
        "encode": [sys.executable, "-m", "benchmarks.memprobe", "encode", str(npz), str(mwv),
                   "--kg", str(THROUGHPUT_KG), "--scheme", scheme] +
                  ([] if spatial else ["--no-spatial"]),
        "decode": [sys.executable, "-m", "benchmarks.memprobe", "decode", str(mwv)],
    }
    for k, cmd in cmds.items():
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
        if p.returncode != 0:
            res[k] = {"error": p.stderr.strip().splitlines()[-1] if p.stderr else "failed"}
            continue
        res[k] = json.loads(p.stdout.strip().splitlines()[-1])
    for f in (npz, mwv):
        f.unlink(missing_ok=True)
    return res


# ============================================================================ output
def _fmt(x: float | None, nd: int = 2) -> str:
    return "—" if x is None else f"{x:.{nd}f}"


def rd_table(points: list[RDPoint], targets: tuple[float, ...]) -> list[list[str]]:
    codecs = list(dict.fromkeys(p.codec for p in points))
    rows = []
    for c in codecs:
        row = [c]
        for t in targets:
            hit = [p for p in points if p.codec == c and p.target == t]
            row.append(_fmt(hit[0].bpvf) if hit else "")
        rows.append(row)
    return rows


def md_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def text_table(header: list[str], rows: list[list[str]]) -> str:
    w = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    line = "  ".join(h.ljust(w[i]) if i == 0 else h.rjust(w[i]) for i, h in enumerate(header))
    body = ["  ".join(x.ljust(w[i]) if i == 0 else x.rjust(w[i]) for i, x in enumerate(r))
            for r in rows]
    return "\n".join([line, "-" * len(line), *body])


def plot_rd(seq: str, points: list[RDPoint], sweeps: dict[str, list[list[float]]],
            frames: int, vertices: int, path: Path) -> None:
    """KG % vs bpvf (log-log) of every codec's target points, plus sweep points
    `sweeps[codec] = [[bpvf, kg], ...]`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    codecs = list(dict.fromkeys(p.codec for p in points))
    colors: dict[str, Any] = {}
    kgs = [p.kg for p in points if p.kg]
    lo, hi = (min(kgs) / 1.5, max(kgs) * 1.5) if kgs else (1e-2, 3.0)
    cmap = plt.get_cmap("tab20")
    for i, c in enumerate(codecs):
        pts = sorted((p.bpvf, p.kg) for p in points if p.codec == c and p.bpvf is not None
                     and p.kg is not None)
        if not pts:
            continue
        style = "-o" if c.startswith("meshwave") else "--s"
        if c.startswith("meshwave") and "iid" in c:
            style = ":^"
        (line,) = ax.plot([x for x, _ in pts], [y for _, y in pts], style, label=c, ms=4,
                          color=cmap(i % 20), lw=1.2)
        colors[c] = line.get_color()
    for c, sw in sweeps.items():
        sw = [q for q in sw if lo <= q[1] <= hi]
        if sw:
            ax.scatter([x for x, _ in sw], [y for _, y in sw], s=8, alpha=0.35,
                       color=colors.get(c, "gray"))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(lo, hi)
    ax.set_xlabel("rate (bits per vertex per frame, everything counted)")
    ax.set_ylabel("KG error (%)")
    ax.set_title(f"{seq}  (T={frames}, V={vertices})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.text(0.99, 0.01, "dots: other evaluated points of the searches", fontsize=6,
            ha="right", va="bottom", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ============================================================================ main
def find_sequences(data: Path, names: list[str] | None) -> list[Path]:
    dirs = sorted((d for d in data.iterdir() if d.is_dir() and frame_files(d)),
                  key=lambda d: natural_key(d.name))
    if names:
        by = {d.name: d for d in dirs}
        missing = [n for n in names if n not in by]
        if missing:
            raise SystemExit(f"unknown sequences {missing}; have {sorted(by)}")
        dirs = [by[n] for n in names]
    return dirs


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one small sequence, 2 targets")
    ap.add_argument("--sequences", nargs="*", help="sequence folder names (default: all)")
    ap.add_argument("--out", type=Path, default=here / "out")
    ap.add_argument("--data", type=Path, default=data_dir())
    ap.add_argument("--no-meshwave", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--codecs", nargs="*",
                    help="subset of: pca pca-plain delta-xz delta-zstd draco gltfpack meshwave "
                         "memory (meshwave peak memory only)")
    ap.add_argument("--resume", action="store_true", help="reuse points in results.json")
    ap.add_argument("--merge", nargs="*", type=Path, default=[],
                    help="also read results.json of these output folders (for parallel runs)")
    ap.add_argument("--report-only", action="store_true",
                    help="no measurements: plots and report from results.json (+ --merge)")
    a = ap.parse_args(argv)

    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    logf = (out / "run.log").open("a")

    def log(msg: str) -> None:
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    info = machine_info()
    log("== machine: " + "; ".join(f"{k}: {v}" for k, v in info.items()))
    log(f"== baselines' connectivity coder: {bl.connectivity_method()}")
    why = None if a.no_meshwave else meshwave_available()
    if a.no_meshwave:
        why = "--no-meshwave"
    if why:
        log(f"== meshwave SKIPPED: codec.coder unavailable ({why})")

    seqs = find_sequences(a.data, a.sequences or (list(QUICK_SEQUENCES) if a.quick else None))
    targets = list(TABLE_TARGETS) + list(PLOT_EXTRA)
    if a.quick:
        targets = [0.1, 1.0]
    configs = [(s, sp) for s in SCHEMES for sp in (True, False)]
    if a.quick:
        configs = [("4,2", True), ("4,2", False)]
    want = set(a.codecs or ["pca", "pca-plain", "delta-xz", "delta-zstd", "draco", "gltfpack",
                            "meshwave"])

    res_path = out / "results.json"
    results: dict[str, Any] = json.loads(res_path.read_text()) if (a.resume or a.report_only) \
        and res_path.exists() else {}
    for d in a.merge:
        merge_results(results, json.loads((d / "results.json").read_text()))
    if a.report_only:
        results.setdefault("machine", info)
        results.setdefault("connectivity", bl.connectivity_method())
        finish(results, out, log)
        return 0
    results["machine"] = info
    results["connectivity"] = bl.connectivity_method()

    def save() -> None:
        res_path.write_text(json.dumps(results, indent=1))

    for d in seqs:
        seq = d.name
        t0 = time.perf_counter()
        anim = read_animation(d)
        log(f"\n== {seq}: T={anim.frames} V={anim.vertices} F={anim.faces.count} "
            f"(loaded in {time.perf_counter() - t0:.1f}s)")
        rec = results.setdefault("sequences", {}).setdefault(seq, {})
        rec.update({"frames": anim.frames, "vertices": anim.vertices, "faces": anim.faces.count})
        pts: dict[str, list[dict[str, Any]]] = rec.setdefault("points", {})
        sweeps: dict[str, list[list[float]]] = rec.setdefault("sweeps", {})

        def sweep_of(sw: list[bl.Point], anim: Animation = anim) -> list[list[float]]:
            return [[bpvf(p.n_bytes, anim.frames, anim.vertices), p.kg] for p in sw
                    if p.n_bytes > 0 and p.kg > 0]

        def done(key: str, pts: dict[str, list[dict[str, Any]]] = pts) -> bool:
            have = {p["target"] for p in pts.get(key, []) if p["n_bytes"] is not None}
            need = targets if "iid" not in key else [t for t in targets if t in TABLE_TARGETS]
            return a.resume and all(t in have for t in need)

        def store(key: str, lst: list[RDPoint],
                  pts: dict[str, list[dict[str, Any]]] = pts) -> None:
            pts[key] = [asdict(p) for p in lst]
            save()

        if "pca" in want and not done("PCA"):
            store("PCA", run_pca(anim, targets, a.quick, log))
        if "pca-plain" in want and not done("PCA plain (T,3V)"):
            store("PCA plain (T,3V)", run_pca(anim, targets, a.quick, log, plain=True))
        for comp in ("xz", "zstd"):
            if f"delta-{comp}" in want and not done(f"delta+{comp}"):
                lst, sw = run_delta(anim, targets if comp == "xz" or not a.quick else [0.1],
                                    comp, log)
                sweeps[f"delta+{comp}"] = sweep_of(sw)
                store(f"delta+{comp}", lst)
        if "draco" in want and not done("Draco/frame"):
            bl.DRACO_STATS.matched_by_ids = bl.DRACO_STATS.matched_by_nearest = 0
            lst, sw = run_draco(anim, targets, log)
            sweeps["Draco/frame"] = sweep_of(sw)
            rec["draco_matching"] = asdict(bl.DRACO_STATS)
            store("Draco/frame", lst)
        if "gltfpack" in want and not done("gltfpack -cc"):
            from benchmarks.gltfpack_baseline import available

            gwhy = available()
            if gwhy:
                log(f"    gltfpack skipped: {gwhy}")
            else:
                lst, sw = run_gltfpack(anim, targets, log)
                sweeps["gltfpack -cc"] = sweep_of(sw)
                store("gltfpack -cc", lst)
        if "meshwave" in want and not why:
            for scheme, sp in configs:
                key = meshwave_name(scheme, sp)
                # the i.i.d. variants only at the table targets (they are slow and far off)
                tg = targets if sp or a.quick else [t for t in targets if t in TABLE_TARGETS]
                if not done(key):
                    store(key, run_meshwave(anim, tg, scheme, sp, log))
        if ("meshwave" in want or "memory" in want) and not why and not a.no_memory and \
                not (a.resume and "memory" in rec):
            log("    memory probe (subprocesses) ...")
            rec["memory"] = memory_probe(anim, out / "tmp")
            save()
        save()
        del anim

    finish(results, out, log)
    return 0


def merge_results(base: dict[str, Any], other: dict[str, Any]) -> None:
    """Add `other`'s per-sequence points, sweeps and memory into `base` (other wins)."""
    for seq, rec in other.get("sequences", {}).items():
        b = base.setdefault("sequences", {}).setdefault(seq, {})
        for k, v in rec.items():
            if k in ("points", "sweeps"):
                b.setdefault(k, {}).update(v)
            else:
                b[k] = v
    base.setdefault("machine", other.get("machine", {}))
    base.setdefault("connectivity", other.get("connectivity", "?"))
    codecs = sorted({k for rec in other.get("sequences", {}).values()
                     for k in rec.get("points", {})} |
                    ({"memory"} if any("memory" in r for r in
                                       other.get("sequences", {}).values()) else set()))
    base.setdefault("runs", []).append({"codecs": codecs, **other.get("machine", {})})


def finish(results: dict[str, Any], out: Path, log: Callable[[str], None]) -> None:
    """Plots, report.md and the printed tables from `results`."""
    for seq, rec in results.get("sequences", {}).items():
        all_pts = [RDPoint(**p) for lst in rec.get("points", {}).values() for p in lst]
        plot_rd(seq, all_pts, rec.get("sweeps", {}), rec["frames"], rec["vertices"],
                out / f"rd_{seq}.png")
    targets = sorted({p["target"] for rec in results.get("sequences", {}).values()
                      for lst in rec.get("points", {}).values() for p in lst})
    (out / "report.md").write_text(make_report(results, targets))
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print("\n" + report_text(results))
    log(f"\n== wrote {out / 'report.md'}, {out / 'results.json'} and rd_*.png")


def make_report(results: dict[str, Any], targets: list[float]) -> str:
    info = results["machine"]
    tt = tuple(t for t in TABLE_TARGETS if t in targets) or tuple(targets)
    lines = ["# meshwave benchmark report", "",
             "Machine: " + "; ".join(f"{k}: {v}" for k, v in info.items()), ""]
    for run in results.get("runs", []):
        lines += [f"* merged run at git HEAD {run.get('git HEAD', '?')}, load average at start "
                  f"{run.get('load average at start', '?')}: {', '.join(run['codecs'])}"]
    lines += ["",
             f"Baselines' connectivity coder: `{results['connectivity']}`. Sizes count every "
             "byte (header, connectivity, side info); KG from the decoded bytes.", ""]
    lines += ["## bpvf at KG target (smallest stream with KG <= target; — = not reached)", ""]
    for seq, rec in results.get("sequences", {}).items():
        pts = [RDPoint(**p) for lst in rec["points"].values() for p in lst]
        lines += [f"### {seq} (T={rec['frames']}, V={rec['vertices']})", "",
                  md_table(["codec"] + [f"KG {t} %" for t in tt], rd_table(pts, tt)), ""]
        if "draco_matching" in rec:
            lines += [f"Draco vertex matching: {rec['draco_matching']}", ""]
    lines += ["## Throughput at KG 0.1 % (vertex-frames per second, from process CPU time, "
              "BLAS single-threaded; wall-clock figures in brackets are inflated by other "
              "load on the machine). Baseline encode excludes the parameter search (PCA "
              "includes its SVD); meshwave `encode(kg=...)` includes its own rate fit.", ""]
    rows = []

    def rate(vf: int, sec: float | None) -> str:
        return f"{vf / sec:,.0f}" if sec else "—"

    for seq, rec in results.get("sequences", {}).items():
        vf = rec["frames"] * rec["vertices"]
        for lst in rec["points"].values():
            for p in lst:
                if p["target"] == THROUGHPUT_KG and p.get("enc_s"):
                    rows.append([seq, p["codec"],
                                 f"{rate(vf, p.get('enc_cpu'))} [{rate(vf, p['enc_s'])}]",
                                 f"{rate(vf, p.get('dec_cpu'))} [{rate(vf, p.get('dec_s'))}]"])
    lines += [md_table(["sequence", "codec", "encode vf/s", "decode vf/s"], rows), ""]
    rows = []
    for seq, rec in results.get("sequences", {}).items():
        m = rec.get("memory")
        if not m:
            continue
        inp = m["input_f32"]
        goal = 4 * inp + 200 * 2**20
        for k in ("encode", "decode"):
            r = m.get(k, {})
            if "rss_peak" in r:
                private = r["rss_peak"] - r.get("rss_file", 0)
                rows.append([seq, k, f"{inp / 2**20:.1f}", f"{r['rss_imports'] / 2**20:.0f}",
                             f"{r['rss_loaded'] / 2**20:.0f}",
                             f"{r['rss_peak'] / 2**20:.0f}", f"{private / 2**20:.0f}",
                             f"{goal / 2**20:.0f}",
                             "yes" if r["rss_peak"] <= goal else
                             ("private only" if private <= goal else "NO"),
                             rate(rec["frames"] * rec["vertices"], r.get("cpu_seconds"))])
            else:
                rows.append([seq, k, f"{inp / 2**20:.1f}", "", "", r.get("error", "?"), "", "",
                             "", ""])
    if rows:
        lines += ["## meshwave peak memory ([4,2] spatial, KG 0.1 %; peak RSS (VmHWM) of a "
                  "fresh process, MiB; private = peak minus the file-backed pages of shared "
                  "libraries, ~100 MB of them LLVM's for numba)", "",
                  md_table(["sequence", "step", "input f32", "after imports", "after load",
                            "peak", "private peak", "goal 4x+200", "within",
                            "fresh-process vf/s (CPU)"],
                           rows), ""]
    return "\n".join(lines)


def report_text(results: dict[str, Any]) -> str:
    out = []
    for seq, rec in results.get("sequences", {}).items():
        pts = [RDPoint(**p) for lst in rec["points"].values() for p in lst]
        tt = tuple(sorted({p.target for p in pts} & set(TABLE_TARGETS))) or \
            tuple(sorted({p.target for p in pts}))
        out.append(f"{seq}: bpvf at KG target")
        out.append(text_table(["codec"] + [f"{t}%" for t in tt], rd_table(pts, tt)))
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    raise SystemExit(main())
