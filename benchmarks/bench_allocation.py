"""Model-based bit allocation against a brute-force search over quantizer steps at equal rate.

Usage: python -m benchmarks.bench_allocation [--quick] [--sequences S ...] [--targets KG ...]
       [--budget N] [--data DIR] [--out DIR]
       python -m benchmarks.bench_allocation --bpvf-vs-kg [--sequences S ...] [--targets KG ...]

--bpvf-vs-kg: for every sequence (default: all six) and KG target (default 0.05, 0.1, 0.3 %),
`encode(kg=target)` gives a stream of some size; `encode(bpvf=that size)` must reach the same
KG (within 1 %) at that size. Prints both, the ratio and the CPU time of each encode; writes
benchmarks/out/bench_bpvf_vs_kg.json.

For every sequence (`name` or `name:T` for its first T frames) and KG target, the model
allocation runs as the kg mode does (`_encode_kg`: model, lambda for the target error,
`_fit_kg`; `encode` may then keep a trajectory-basis stream instead, not measured here): plans
P0 of real size R0 (bytes of `_assemble`) and exact KG error KG0. The brute force keeps each
band's representation as P0 chose it and searches step multipliers 2^(k/4) by coordinate
descent, phase 1 one multiplier per band (its 3 coordinate steps), phase 2 one per (band,
coordinate). Every candidate is brought back to the size R0 by a common rescale of all steps
(secant on the common factor, real `_assemble` sizes, within --tol, 0.5 %), and its exact KG
is then moved to R0 exactly with the local elasticity d ln KG / d ln bytes measured at P0 (the
remaining size mismatch would otherwise be worth up to ~1 % of KG, as much as the gaps
measured). A move is accepted when that KG at R0 drops by more than 0.1 % (about the jitter
of one encode); passes repeat until none is accepted or the encode budget is spent.

Final numbers: a single encode's KG and size jitter by ~0.1 % with the common factor (on a
small mesh), so the model's P0 and the brute-force best are each evaluated on a least-squares
line ln KG(ln size) through 7 encodes at common factors 2^(x +- 0.04) (about +-1.2 % size),
read at R0. Rate gap: the size at which the model's line (its plans under a common step
factor; bisected further out when needed) reaches the brute-force KG, in % of R0 and bpvf.
Per band, at P0: the real chunk bits against the model's bits, against the order-0 entropy of
the real integer residuals (what the model approximates by rounded float residuals), and the
model's and real d bits / d log2(step) (all steps x 2^(+-1/8); each chunk has its own coder).
Writes benchmarks/out/bench_allocation.png (KG at R0 against encodes, per case) and .json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from benchmarks.data import data_dir
from codec.allocation import BandPlan, RateDistortionModel
from codec.coder import (
    BAND_HEADER,
    _assemble,
    _band_rows,
    _fit_kg,
    _plans_error,
    _prepare,
    _Prepared,
)
from codec.container import read_stream_info
from codec.format import BandMode
from codec.io import read_animation

DEFAULT_SEQUENCES = ["walking-cat", "elastic-cow", "chicken-crossing:40"]
DEFAULT_TARGETS = [0.3, 0.1]
MOVE = 0.25
"""Multiplier step, in log2 units (2^(1/4))."""
MIN_GAIN = 1e-3
"""Relative KG drop a move must bring to be accepted (about the jitter of a single point)."""
MAX_FIT = 6
"""Encodes per size fit at most."""
SPAN = 0.04
FIT_POINTS = 7
"""Final evaluations: a line through 7 encodes at common factors 2^(x +- 0.04) (~ +-1.2 % size)."""


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    try:
        root = Path(__file__).resolve().parent.parent
        git = ["git", "-C", str(root)]
        head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True)
        dirty = subprocess.run([*git, "status", "--porcelain", "codec"], capture_output=True)
        rev = head.stdout.decode().strip() + (" (codec/ modified)" if dirty.stdout.strip() else "")
    except OSError:
        rev = "?"
    return (
        f"CPU {cpu}, {os.cpu_count()} cores, load {load}; Python {platform.python_version()}, "
        f"numpy {np.__version__}; git {rev}"
    )


def load(data: Path, spec: str):  # type: ignore[no-untyped-def]
    name, _, frames = spec.partition(":")
    anim = read_animation(data / name)
    if frames:
        anim = replace(anim, positions=anim.positions[: int(frames)])
    return anim


def model_plans(prep: _Prepared, kg: float) -> tuple[list[BandPlan], RateDistortionModel]:
    """The kg mode's allocation (codec.coder.encode) without the final assembly."""
    model = RateDistortionModel(prep.bands, prep.gains, prep.stencils)
    norm = float(np.linalg.norm(prep.positions - prep.positions.mean(axis=1, keepdims=True)))
    plans, _, _ = model.solve(model.lambda_for_distortion((kg / 100.0 * norm) ** 2))
    return _fit_kg(prep, plans, kg), model


def band_bits(prep: _Prepared, plans: list[BandPlan]) -> np.ndarray:
    """Real bits of every subband chunk (band header excluded, basis included)."""
    chunks = read_stream_info(_assemble(prep, plans, None)).chunks[2:]
    return np.array([8.0 * (len(c.payload) - BAND_HEADER.size) for c in chunks])


def model_bits(model: RateDistortionModel, plans: list[BandPlan]) -> np.ndarray:
    """The model's bits of every subband at the (off-grid) steps of `plans`."""
    lg = np.log2(model.grid)
    out = []
    for reps, rates, plan in zip(model.reprs, model.rate, plans, strict=True):
        ri = next(i for i, r in enumerate(reps) if r is plan.representation)
        out.append(sum(np.interp(np.log2(plan.steps[c]), lg, rates[ri, c]) for c in range(3)))
    return np.array(out)


def h0_int_bits(prep: _Prepared, plan: BandPlan) -> float:
    """Order-0 entropy (bits, per coordinate) of the band's real integer residuals, the
    values the coder codes (the model measures rounded float residuals instead)."""
    _, resid = _band_rows(plan, prep.stencils)
    total = 0.0
    for c in range(3):
        _, counts = np.unique(resid[:, c::3], return_counts=True)
        total -= float((counts * np.log2(counts / counts.sum())).sum())
    return total


def rate_check(
    prep: _Prepared, model: RateDistortionModel, plans: list[BandPlan], h: float = 0.125
) -> dict:
    """Per subband at `plans`: model and real bits, and their slopes d bits / d log2(step)
    (central difference over all steps x 2^(+-h); each chunk has its own coder)."""
    up = [BandPlan(p.representation, p.steps * 2.0**h) for p in plans]
    dn = [BandPlan(p.representation, p.steps * 2.0**-h) for p in plans]
    return {
        "bits_h0_int": [h0_int_bits(prep, p) for p in plans],
        "bits_model": model_bits(model, plans).tolist(),
        "bits_real": band_bits(prep, plans).tolist(),
        "slope_model": ((model_bits(model, up) - model_bits(model, dn)) / (2 * h)).tolist(),
        "slope_real": ((band_bits(prep, up) - band_bits(prep, dn)) / (2 * h)).tolist(),
    }


@dataclass
class Search:
    """Equal-rate evaluation of step multipliers around the model plans."""

    prep: _Prepared
    base: list[BandPlan]
    r0: int
    tol: float
    slope: float = 0.0  # d ln bytes / d log2(common factor), < 0
    elasticity: float = 0.0  # d ln KG / d ln bytes along the common factor, < 0
    encodes: int = 0
    trace: list[tuple[int, float, bool, int]] = field(default_factory=list)
    shifts: dict[tuple[int, int, int], float] = field(default_factory=dict)

    def plans(self, logm: np.ndarray, logf: float) -> list[BandPlan]:
        return [
            BandPlan(p.representation, p.steps * 2.0 ** (m + logf))
            for p, m in zip(self.base, logm, strict=True)
        ]

    def size(self, plans: list[BandPlan], count: bool = True) -> int:
        self.encodes += count
        return len(_assemble(self.prep, plans, None))

    def local_fit(
        self, logm: np.ndarray, x: float, span: float = SPAN, n: int = FIT_POINTS
    ) -> tuple[float, float, float, float]:
        """Least-squares line ln KG = a + e ln(size / R0) over `n` common factors x +- span.

        Returns (a, e, lowest, highest ln(size / R0) sampled): a single encode's KG and size
        jitter by ~0.1 % with the common factor, the line averages that out.
        """
        ls, lk = [], []
        for xi in x + np.linspace(-span, span, n):
            p = self.plans(logm, float(xi))
            ls.append(np.log(self.size(p, count=False) / self.r0))
            lk.append(np.log(_plans_error(self.prep, p)))
        e, a = np.polyfit(ls, lk, 1)
        return float(a), float(e), float(min(ls)), float(max(ls))

    def calibrate(self, h: float = 0.15) -> None:
        zero = np.zeros((len(self.base), 3))
        pts = []
        for x in (-h, h):
            p = self.plans(zero, x)
            pts.append((np.log(self.size(p)), np.log(_plans_error(self.prep, p))))
        (s0, k0), (s1, k1) = pts
        self.slope = (s1 - s0) / (2 * h)
        self.elasticity = (k1 - k0) / (s1 - s0)

    def at_rate(
        self, logm: np.ndarray, logf: float, tol: float | None = None
    ) -> tuple[float, float, float]:
        """(KG at R0, log2 common factor, ln(size / R0)) of multipliers `logm`."""
        tol = self.tol if tol is None else tol
        target = np.log(self.r0)
        pts: list[tuple[float, float]] = []
        x = logf
        for _ in range(MAX_FIT):
            ls = float(np.log(self.size(self.plans(logm, x))))
            pts.append((x, ls))
            if abs(ls - target) <= tol:
                break
            slope = self.slope
            if len(pts) >= 2:
                (xa, la), (xb, lb) = pts[-2], pts[-1]
                if xb != xa:
                    sec = (lb - la) / (xb - xa)
                    if 3.0 * self.slope <= sec <= self.slope / 3.0:
                        slope = sec
            x = x + (target - ls) / slope
        x, ls = min(pts, key=lambda p: abs(p[1] - target))
        kg = _plans_error(self.prep, self.plans(logm, x))
        return float(kg * np.exp(self.elasticity * (target - ls))), x, ls - target

    def descend(
        self, logm: np.ndarray, logf: float, kg: float, per_coord: bool, budget: int, phase: int
    ) -> tuple[np.ndarray, float, float]:
        """Coordinate descent on the multipliers; returns the best (logm, logf, KG at R0)."""
        coords = (
            [(b, c) for b in range(len(self.base)) for c in range(3)]
            if per_coord
            else [(b, -1) for b in range(len(self.base))]
        )
        pref = {bc: 1 for bc in coords}
        improved = True
        while improved and self.encodes < budget:
            improved = False
            for b, c in coords:
                d = pref[(b, c)]
                tried_other = False
                moved = False
                while self.encodes < budget:
                    cand = logm.copy()
                    if c < 0:
                        cand[b, :] += d * MOVE
                    else:
                        cand[b, c] += d * MOVE
                    key = (b, c, d)
                    # predicted size change of this move at a fixed factor, from its last try
                    x0 = logf - self.shifts.get(key, 0.0) / self.slope
                    kg_c, x_c, off = self.at_rate(cand, x0)
                    self.shifts[key] = float(off - self.slope * (x_c - logf))
                    ok = kg_c < kg * (1.0 - MIN_GAIN)
                    self.trace.append((self.encodes, kg_c, ok, phase))
                    if ok:
                        logm, logf, kg = cand, x_c, kg_c
                        improved = moved = True
                        pref[(b, c)] = d
                        continue  # keep going the same way
                    if moved or tried_other:
                        break
                    d, tried_other = -d, True
        return logm, logf, kg


def kg_factor(prep: _Prepared, base: list[BandPlan], kg_goal: float) -> float:
    """log2 common factor on `base` whose exact KG is `kg_goal` (regula falsi, log KG)."""

    def f(x: float) -> float:
        scaled = [BandPlan(p.representation, p.steps * 2.0**x) for p in base]
        return float(np.log(_plans_error(prep, scaled)) - np.log(kg_goal))

    lo, flo = 0.0, f(0.0)
    step = -0.1 if flo > 0 else 0.1
    hi, fhi = lo + step, f(lo + step)
    while np.sign(fhi) == np.sign(flo) and abs(hi) < 4:
        lo, flo = hi, fhi
        hi, fhi = hi + step, f(hi + step)
    side = 0
    for _ in range(40):
        x = hi - fhi * (hi - lo) / (fhi - flo) if fhi != flo else 0.5 * (lo + hi)
        fx = f(x)
        if abs(fx) < 2e-4:
            return x
        if np.sign(fx) == np.sign(fhi):
            hi, fhi = x, fx
            if side == -1:
                flo *= 0.5
            side = -1
        else:
            lo, flo = x, fx
            if side == 1:
                fhi *= 0.5
            side = 1
    return x


def rep_name(plan: BandPlan) -> str:
    rep = plan.representation
    if rep.mode == BandMode.BASIS:
        return "KLT"
    return f"frames/t{rep.temporal}" if rep.temporal else "frames"


def run_case(spec: str, anim, kg_target: float, budget: int, tol: float, phase2: bool) -> dict:  # type: ignore[no-untyped-def]
    t, v = anim.positions.shape[:2]
    c0 = time.process_time()
    prep = _prepare(anim, "4,2", 4, True)
    p0, model = model_plans(prep, kg_target)
    r0 = len(_assemble(prep, p0, None))
    kg0 = _plans_error(prep, p0)
    cpu_model = time.process_time() - c0

    c1 = time.process_time()
    s = Search(prep, p0, r0, tol)
    s.calibrate()
    logm = np.zeros((len(p0), 3))
    kg, logf, _ = s.at_rate(logm, 0.0)  # P0 itself, refitted like any candidate
    s.trace.append((s.encodes, kg, True, 0))
    logm, logf, kg = s.descend(logm, logf, kg, per_coord=False, budget=budget, phase=1)
    enc1 = s.encodes
    if phase2:
        logm, logf, kg = s.descend(logm, logf, kg, per_coord=True, budget=budget, phase=2)
    kg_est = kg
    cpu_bf = time.process_time() - c1

    # final numbers from local lines ln KG(ln size) of the model and brute-force plans
    zero = np.zeros_like(logm)
    a_m, e_m, lo_m, hi_m = s.local_fit(zero, 0.0)
    a_b, e_b, _, _ = s.local_fit(logm, logf)
    kg_m, kg_bf = float(np.exp(a_m)), float(np.exp(a_b))
    need = (a_b - a_m) / e_m  # ln(size / R0) at which the model's line reaches kg_bf
    if not lo_m <= need <= hi_m:  # outside the sampled span: move the model's plans there
        g = kg_factor(prep, p0, kg_bf)
        a_g, e_g, _, _ = s.local_fit(zero, g)
        need = (a_b - a_g) / e_g
    r_m = r0 * float(np.exp(need))
    scale = 8.0 / (t * v)
    check = rate_check(prep, model, p0)
    steps_bf = s.plans(logm, logf)
    return {
        "sequence": spec,
        "frames": t,
        "vertices": v,
        "target": kg_target,
        "bytes": r0,
        "bpvf": r0 * scale,
        "kg_model_exact": kg0,
        "kg_model": kg_m,
        "kg_bf": kg_bf,
        "kg_bf_search": kg_est,
        "kg_gap_pct": 100.0 * (kg_m / kg_bf - 1.0),
        "rate_gap_pct": 100.0 * (r_m / r0 - 1.0),
        "rate_gap_bpvf": (r_m - r0) * scale,
        "elasticity_model": e_m,
        "elasticity_bf": e_b,
        "encodes": s.encodes,
        "encodes_phase1": enc1,
        "cpu_model_s": cpu_model,
        "cpu_bf_s": cpu_bf,
        "slope": s.slope,
        "elasticity": s.elasticity,
        "bands": [
            {
                "frames": int(b.shape[0]),
                "repr": rep_name(p),
                "model_steps": p.steps.tolist(),
                "ratio": (q.steps / p.steps).tolist(),
                **{k: vals[i] for k, vals in check.items()},
            }
            for i, (b, p, q) in enumerate(zip(prep.bands, p0, steps_bf, strict=True))
        ],
        "trace": s.trace,
    }


def print_table(rows: list[dict]) -> None:
    head = (
        f"{'sequence':<20} {'T x V':>10} {'KG tgt':>6} {'bpvf R0':>7} {'KG0 exact':>9} "
        f"{'KG model':>9} {'KG brute':>9} {'KG gap':>7} {'rate gap':>16} {'enc':>4} "
        f"{'CPU mdl':>7} {'CPU bf':>7}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['sequence']:<20} {str(r['frames']) + 'x' + str(r['vertices']):>10} "
            f"{r['target']:>5.2f}% {r['bpvf']:>7.3f} {r['kg_model_exact']:>8.4f}% "
            f"{r['kg_model']:>8.4f}% {r['kg_bf']:>8.4f}% {r['kg_gap_pct']:>6.2f}% "
            f"{r['rate_gap_pct']:>6.2f}% {r['rate_gap_bpvf']:>+6.3f}bpvf {r['encodes']:>4} "
            f"{r['cpu_model_s']:>6.1f}s {r['cpu_bf_s']:>6.1f}s",
            flush=True,
        )


def print_multipliers(r: dict) -> None:
    print(f"  {r['sequence']} at KG {r['target']} %")
    print(
        f"    {'band':<4} {'n':>3} {'repr':<10} {'model steps (x y z)':<28} "
        f"{'brute / model step':<18}  {'real kB':>7} {'model':>5} {'H0int':>5} {'slope':>5}"
    )
    names = ["LF"] + [f"D{j}" for j in range(1, len(r["bands"]))]
    for name, b in zip(names, r["bands"], strict=True):
        ratio = " ".join(f"{x:5.2f}" for x in b["ratio"])
        model = " ".join(f"{x:.3g}" for x in b["model_steps"])
        bits = b["bits_model"] / max(b["bits_real"], 1.0)
        h0 = b["bits_h0_int"] / max(b["bits_real"], 1.0)
        slope = b["slope_model"] / b["slope_real"] if b["slope_real"] else float("nan")
        print(
            f"    {name:<4} {b['frames']:>3} {b['repr']:<10} {model:<28} {ratio:<18}  "
            f"{b['bits_real'] / 8e3:7.2f} {bits:5.2f} {h0:5.2f} {slope:5.2f}"
        )


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(n, 2)
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(6 * cols, 3.6 * nrows), squeeze=False)
    for ax, r in zip(axes.ravel(), rows, strict=False):
        tr = r["trace"]
        enc = [e for e, _, _, _ in tr]
        kgs = [k for _, k, _, _ in tr]
        best = np.minimum.accumulate(kgs)
        ax.scatter(enc, kgs, s=8, c=["C2" if ok else "0.6" for _, _, ok, _ in tr], zorder=3)
        ax.step(enc, best, where="post", color="C0", label="brute force (best so far)")
        ax.axhline(r["kg_model"], color="C3", ls="--", label="model allocation (line at R0)")
        ax.axhline(r["kg_bf"], color="C0", ls="--", lw=1, label="brute force (line at R0)")
        p2 = [e for e, _, _, ph in tr if ph == 2]
        if p2:
            ax.axvline(p2[0] - 0.5, color="0.4", ls=":", lw=1, label="per-coordinate phase")
        lo = min(kgs + [r["kg_bf"]])
        hi = max(r["kg_model"], float(best[0]), r["kg_bf"])
        ax.set_ylim(lo - 0.1 * (hi - lo + 1e-9), hi + 0.6 * (hi - lo + 1e-9))
        ax.set_title(f"{r['sequence']}, KG {r['target']} % ({r['bpvf']:.2f} bpvf)", fontsize=9)
        ax.set_xlabel("encodes")
        ax.set_ylabel("KG at model size R0 (%)")
        ax.legend(fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


ALL_SEQUENCES = [
    "chicken-crossing",
    "elastic-cow",
    "horse-collapse",
    "horse-gallop",
    "samba",
    "walking-cat",
]


def bpvf_vs_kg_case(spec: str, anim, kg_target: float) -> dict:  # type: ignore[no-untyped-def]
    """The kg mode's stream at `kg_target` and the bpvf mode's at the size it reached."""
    from codec.coder import decode, encode
    from codec.metrics import kg_error

    t, v = anim.positions.shape[:2]
    c0, w0 = time.process_time(), time.perf_counter()
    by_kg = encode(anim, kg=kg_target)
    cpu_kg, wall_kg = time.process_time() - c0, time.perf_counter() - w0
    kg_mode = kg_error(anim.positions, decode(by_kg).positions)
    rate = len(by_kg) * 8.0 / (t * v)
    c0, w0 = time.process_time(), time.perf_counter()
    by_rate = encode(anim, bpvf=rate)
    cpu_bpvf, wall_bpvf = time.process_time() - c0, time.perf_counter() - w0
    bpvf_mode = kg_error(anim.positions, decode(by_rate).positions)
    return {
        "sequence": spec,
        "frames": t,
        "vertices": v,
        "target": kg_target,
        "kg_bytes": len(by_kg),
        "kg_bpvf": rate,
        "kg_mode_kg": kg_mode,
        "kg_cpu_s": cpu_kg,
        "kg_wall_s": wall_kg,
        "bpvf_bytes": len(by_rate),
        "bpvf_mode_kg": bpvf_mode,
        "bpvf_cpu_s": cpu_bpvf,
        "bpvf_wall_s": wall_bpvf,
        "kg_ratio": bpvf_mode / kg_mode,
    }


BPVF_VS_KG_HEAD = (
    "| sequence | KG target | kg mode: bytes, bpvf, KG | bpvf mode at that bpvf: bytes, KG | "
    "KG ratio bpvf / kg | CPU (wall) s, kg / bpvf mode |\n|---|---|---|---|---|---|"
)


def print_bpvf_vs_kg(rows: list[dict]) -> None:
    for r in rows:
        print(
            f"| {r['sequence']} | {r['target']:g} % | {r['kg_bytes']}, {r['kg_bpvf']:.4f}, "
            f"{r['kg_mode_kg']:.4f} % | {r['bpvf_bytes']}, {r['bpvf_mode_kg']:.4f} % | "
            f"{r['kg_ratio']:.4f} | {r['kg_cpu_s']:.1f} ({r['kg_wall_s']:.1f}) / "
            f"{r['bpvf_cpu_s']:.1f} ({r['bpvf_wall_s']:.1f}) |",
            flush=True,
        )


def bpvf_vs_kg(data: Path, seqs: list[str], targets: list[float], out: Path) -> int:
    rows = []
    print(BPVF_VS_KG_HEAD)
    for spec in seqs:
        anim = load(data, spec)
        for kg in targets:
            rows.append(bpvf_vs_kg_case(spec, anim, kg))
            print_bpvf_vs_kg(rows[-1:])
    worst = max(r["kg_ratio"] for r in rows)
    print(f"\nworst KG ratio {worst:.4f} (the bpvf mode must stay within 1.01)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_bpvf_vs_kg.json").write_text(json.dumps(rows, indent=1))
    return 0 if worst <= 1.01 else 1


def main(argv: list[str] | None = None) -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="walking-cat at KG 0.3 %% only, <= 120 encodes"
    )
    ap.add_argument("--sequences", nargs="*", help="name or name:T (first T frames)")
    ap.add_argument("--targets", nargs="*", type=float, help="KG targets in %%")
    ap.add_argument("--budget", type=int, default=150, help="encodes per case (search)")
    ap.add_argument("--tol", type=float, default=0.005, help="relative size match")
    ap.add_argument("--no-phase2", action="store_true", help="per-band multipliers only")
    ap.add_argument(
        "--bpvf-vs-kg", action="store_true", help="the bpvf mode against the kg mode's sizes"
    )
    ap.add_argument("--data", type=Path, default=data_dir())
    ap.add_argument("--out", type=Path, default=here / "out")
    a = ap.parse_args(argv)
    if a.bpvf_vs_kg:
        print(machine() + "\n")
        targets = a.targets or [0.05, 0.1, 0.3]
        return bpvf_vs_kg(a.data, a.sequences or ALL_SEQUENCES, targets, a.out)
    seqs = a.sequences or (["walking-cat"] if a.quick else DEFAULT_SEQUENCES)
    targets = a.targets or ([0.3] if a.quick else DEFAULT_TARGETS)
    budget = min(a.budget, 120) if a.quick else a.budget
    print(machine())
    print(
        f"budget {budget} encodes/case, size match {100 * a.tol:.2f} % "
        f"(KG moved to R0 with the local elasticity), multiplier step 2^{MOVE}\n",
        flush=True,
    )
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in seqs:
        anim = load(a.data, spec)
        for kg in targets:
            rows.append(run_case(spec, anim, kg, budget, a.tol, not a.no_phase2))
            print_table(rows[-1:])
    print()
    print_table(rows)
    print(
        "\nKG0 exact: the kg mode's plans P0 (size R0). KG model / KG brute: at size R0 on a "
        "line ln KG(ln size) through 7 encodes around P0 / the brute-force best (common factor "
        "+-2^0.04). KG gap: model / brute - 1. rate gap: extra size the model's plans need "
        "(common step factor) to reach the brute-force KG. enc: search encodes; CPU bf "
        "excludes the final evaluation.\n"
        "Per band at P0: real kB of its chunk (basis included); model: the model's bits / real "
        "bits; H0int: order-0 entropy of the real integer residuals / real bits; slope: model / "
        "real d bits / d log2(step). A brute / model step far from 1 is a band the model "
        "misjudges.\n"
    )
    for r in rows:
        print_multipliers(r)
    plot(rows, a.out / "bench_allocation.png")
    (a.out / "bench_allocation.json").write_text(json.dumps(rows, indent=1))
    print(f"\nwrote {a.out / 'bench_allocation.png'} and .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
