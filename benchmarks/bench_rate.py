"""Rate benchmark (issue 14): meshwave's default stream against the strong PCA baseline.

For every sequence of the data folder (`benchmarks.data.data_dir()`) and every KG target
(default 0.1, 0.3, 1 %): the strong PCA baseline (`benchmarks.baselines.pca_search`, the full
joint search, every byte counted) and meshwave's default `encode(anim, kg=target)` (if the
decoded KG overshoots, the request is lowered by the overshoot, at most 4 tries, as in
benchmarks/run.py), both in bits per vertex per frame, and their ratio. Then the ablation:
the same encode with each encoder tool of `codec.basis.RATE_TOOLS` switched off alone,
so each column shows what that tool is worth on that sequence (ratio to PCA, and the size
increase over the default in percent).

    python -m benchmarks.bench_rate [--data DIR] [--only NAME ...] [--kg 0.1 0.3 1]
        [--rate-tools] [--no-ablation] [--json out.json] [--pca-cache FILE]

--rate-tools switches the encoder tools of codec.basis.RATE_TOOLS on (off by default) and
adds the ablation columns.

The PCA results are cached in `--pca-cache` (keyed on sequence, T, V and target): the
baseline does not change when the codec does, and its search is the slow part.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import baselines as bl
from benchmarks.data import data_dir
from benchmarks.objload import read_animation
from codec.animation import Animation
from codec.metrics import kg_error

TARGETS = (0.1, 0.3, 1.0)
DEFAULT_CACHE = Path(__file__).resolve().parent / "results" / "pca_rate.json"


def bpvf(n_bytes: int, anim: Animation) -> float:
    """Bits per vertex per frame of an `n_bytes` stream."""
    return 8.0 * n_bytes / (anim.frames * anim.vertices)


def meshwave_point(anim: Animation, target: float) -> dict[str, Any]:
    """The smallest default meshwave stream found with decoded KG <= target (see module doc):
    bytes, KG, bpvf, encode and decode CPU seconds of the kept stream."""
    from codec.coder import decode, encode

    req = target
    best: dict[str, Any] | None = None
    for _ in range(4):
        c0 = time.process_time()
        data = encode(anim, kg=req)
        c1 = time.process_time()
        dec = decode(data)
        c2 = time.process_time()
        kg = kg_error(anim.positions, dec.positions)
        if kg <= target * (1 + 1e-9):
            best = {"bytes": len(data), "kg": kg, "bpvf": bpvf(len(data), anim),
                    "enc_cpu": c1 - c0, "dec_cpu": c2 - c1, "request": req}
            break
        req *= 0.99 * target / kg
    if best is None:
        raise RuntimeError(f"{anim.name}: meshwave did not reach KG {target}")
    return best


def pca_point(anim: Animation, target: float, cache: dict[str, Any],
              models: dict[tuple[str, bool], bl.PCAModel]) -> dict[str, Any]:
    """Strong PCA (full joint search) at `target`, from the cache when it holds it."""
    key = f"{anim.name}|{anim.frames}|{anim.vertices}|{target}"
    if key in cache:
        return dict(cache[key])
    t0 = time.process_time()
    r = bl.pca_search(anim, target, models=models)
    p = r.params
    out = {"bytes": r.n_bytes, "kg": r.kg, "bpvf": bpvf(r.n_bytes, anim),
           "search_cpu": time.process_time() - t0,
           "params": f"{p.layout} center={p.center} K={p.K} qc={p.q_coef:.3g} "
                     f"qb/qc={p.q_basis / p.q_coef:.2g} spatial={p.spatial}"}
    cache[key] = out
    return out


def ablation_tools() -> list[str]:
    """Names of the switchable rate tools (`codec.basis.RATE_TOOLS`), [] if none."""
    try:
        from codec.basis import RATE_TOOLS
    except ImportError:
        return []
    return list(RATE_TOOLS.names())


def without(tool: str | None, anim: Animation, target: float) -> dict[str, Any]:
    """`meshwave_point` with `tool` switched off (None: the default)."""
    if tool is None:
        return meshwave_point(anim, target)
    from codec.basis import RATE_TOOLS

    with RATE_TOOLS.off(tool):
        return meshwave_point(anim, target)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=data_dir())
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--kg", nargs="*", type=float, default=list(TARGETS))
    ap.add_argument("--no-ablation", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--pca-cache", type=Path, default=DEFAULT_CACHE)
    ap.add_argument("--rate-tools", action="store_true",
                    help="every codec.basis.RATE_TOOLS tool on (they are off by default)")
    args = ap.parse_args(argv)
    if args.rate_tools:
        from codec.basis import RATE_TOOLS

        for name in RATE_TOOLS.names():
            setattr(RATE_TOOLS, name, True)
    if not args.data.is_dir():
        print(f"no data folder {args.data} (set MESHWAVE_DATA)")
        return 2
    seqs = sorted(p for p in args.data.iterdir() if p.is_dir())
    if args.only:
        seqs = [p for p in seqs if p.name in args.only]
    cache: dict[str, Any] = {}
    if args.pca_cache.exists():
        cache = json.loads(args.pca_cache.read_text())
    tools = [] if args.no_ablation or not args.rate_tools else ablation_tools()
    load = os.getloadavg()
    print(f"load average at start {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}; tools: {tools}")
    rows: list[dict[str, Any]] = []
    for seq in seqs:
        anim = read_animation(seq)
        anim.name = seq.name
        models: dict[tuple[str, bool], bl.PCAModel] = {}
        for t in args.kg:
            pca = pca_point(anim, t, cache, models)
            args.pca_cache.parent.mkdir(parents=True, exist_ok=True)
            args.pca_cache.write_text(json.dumps(cache, indent=1, sort_keys=True))
            mw = meshwave_point(anim, t)
            row: dict[str, Any] = {"seq": seq.name, "kg": t, "T": anim.frames,
                                   "V": anim.vertices, "pca": pca, "meshwave": mw,
                                   "ratio": mw["bpvf"] / pca["bpvf"], "ablation": {}}
            for tool in tools:
                ab = without(tool, anim, t)
                row["ablation"][tool] = {"bpvf": ab["bpvf"], "ratio": ab["bpvf"] / pca["bpvf"],
                                         "gain_pct": 100.0 * (ab["bytes"] / mw["bytes"] - 1)}
            rows.append(row)
            abl = "  ".join(f"-{k}: {v['ratio']:.3f} ({v['gain_pct']:+.1f} %)"
                            for k, v in row["ablation"].items())
            print(f"{seq.name:<17} KG {t:<4} meshwave {mw['bpvf']:.3f} (KG {mw['kg']:.4f}, "
                  f"enc {mw['enc_cpu']:.1f} s dec {mw['dec_cpu']:.2f} s CPU)  "
                  f"PCA {pca['bpvf']:.3f}  ratio {row['ratio']:.3f}  {abl}", flush=True)
    print()
    print(table(rows, tools))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def table(rows: list[dict[str, Any]], tools: list[str]) -> str:
    """Markdown table: sequence, KG, meshwave / PCA bpvf, ratio, one column per tool
    (the ratio with that tool off, and the size it saves)."""
    head = ["sequence", "KG %", "meshwave", "PCA", "ratio",
            *[f"without {t}" for t in tools]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["seq"], f"{r['kg']:g}", f"{r['meshwave']['bpvf']:.3f}",
                 f"{r['pca']['bpvf']:.3f}", f"{r['ratio']:.3f}"]
        for t in tools:
            a = r["ablation"][t]
            cells.append(f"{a['ratio']:.3f} ({a['gain_pct']:+.1f} %)")
        lines.append("| " + " | ".join(cells) + " |")
    worst = {t: max(r["ratio"] for r in rows if r["kg"] == t) for t in {r["kg"] for r in rows}}
    lines.append("")
    lines.append("worst ratio per KG: " + ", ".join(f"{k:g} %: {v:.3f}"
                                                     for k, v in sorted(worst.items())))
    return "\n".join(lines)


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
