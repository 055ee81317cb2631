"""Format 1.2 quality layers (issue 10, docs/format.md 11): how close each layer prefix is to
a separate encoding of that size, and what a viewer waits for.

    python -m benchmarks.bench_layers [--sequences chicken-crossing samba ...] [--kg 0.1]
                                      [--plot out.png]

Per real sequence (../shared/data, benchmarks/data.py), at the default settings (KG 0.1 %):

* the layered (v1.2) stream's prefixes: bytes (head and every unit up to the layer: what a
  client fetches) and the KG the stream records for them (checked against a decode);
* separate v1.1 encodings (`layers=False`) at KG targets from 0.1 % to 40 %: bytes and KG
  measured by decoding (the curve an embedded stream is judged against);
* the embedding goal: at prefixes of P = 10, 25 and 50 % of the stream, the KG of the last
  layer boundary within P bytes is what a separate encoding reaches with P / r bytes (log-log
  interpolation of the curve), r = `P / bytes_sep(KG_prefix)`; met when r <= 1.25 (the prefix
  as good as a separate encoding of 1/1.25 its budget), shown beside the KG of that encoding;
* the first displayable prefix (head + layer 0) as a share of the stream, the whole layered
  stream against the v1.1 stream at the same KG (the same final indices: the last layer
  decodes bit for bit as v1.1), and the time to the first frame and to full quality at 2 and
  20 Mbit/s computed from the sizes (v1.1's first frame: head + LF unit).

Writes benchmarks/out/layers.json and prints a Markdown table (docs/format.md 11.8); with
--plot and matplotlib installed, KG against bytes per sequence.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from benchmarks.data import data_dir  # noqa: E402
from benchmarks.objload import load_sequence  # noqa: E402
from codec import segments  # noqa: E402
from codec.container import read_stream_info  # noqa: E402
from codec.metrics import kg_error  # noqa: E402

SEQUENCES = (
    "chicken-crossing",
    "horse-gallop",
    "samba",
    "elastic-cow",
    "horse-collapse",
    "walking-cat",
)
SEPARATE_KG = (
    0.1, 0.14, 0.2, 0.28, 0.4, 0.56, 0.8, 1.1, 1.6, 2.2, 3.2, 4.5, 6.4, 9, 13, 18, 27, 40
)
"""KG targets (percent) of the separate encodings."""

PREFIXES = (0.10, 0.25, 0.50)
EMBED_RATIO = 1.25
RATES_MBIT = (2.0, 20.0)
OUT = Path(__file__).resolve().parent / "out"


def _interp_loglog(x: float, xs: np.ndarray, ys: np.ndarray) -> float:
    """y at x on the piecewise log-log line through (xs, ys) (xs increasing; clamped)."""
    return float(np.exp(np.interp(np.log(x), np.log(xs), np.log(ys))))


def measure(name: str, kg: float) -> dict[str, Any]:
    anim = load_sequence(data_dir() / name)
    t0 = time.process_time()
    layered = segments.encode(anim, kg=kg)
    cpu_layered = time.process_time() - t0
    t0 = time.process_time()
    plain = segments.encode(anim, kg=kg, layers=False)
    cpu_plain = time.process_time() - t0
    info = read_stream_info(layered)
    seg = info.segments[0]
    prefixes: list[dict[str, Any]] = []
    for j, u in enumerate(seg.units):
        out = segments.decode(layered, layers=j + 1).positions
        measured = kg_error(anim.positions, out)
        assert u.kg is not None and abs(measured - u.kg) <= 1e-6 * max(u.kg, 1e-9), (j, u.kg)
        prefixes.append({"layer": j, "kind": u.kind, "bytes": u.bytes, "kg": u.kg})
    separate: list[dict[str, Any]] = []
    for target in SEPARATE_KG:
        data = segments.encode(anim, kg=target, layers=False)
        got = kg_error(anim.positions, segments.decode(data, full_rate=True).positions)
        separate.append({"kg_target": target, "bytes": len(data), "kg": got})
    total = len(layered)
    sep_b = np.array([s["bytes"] for s in separate], dtype=np.float64)
    sep_k = np.array([s["kg"] for s in separate], dtype=np.float64)
    by_bytes = np.argsort(sep_b)
    by_kg = np.argsort(sep_k)
    embedding = []
    for share in PREFIXES:
        budget = share * total
        within = [p for p in prefixes if p["bytes"] <= budget]
        entry: dict[str, Any] = {"share": share, "budget": budget}
        if within:
            p = within[-1]
            # a separate encoding of budget / 1.25 bytes: the prefix must be as good
            kg_sep = _interp_loglog(budget / EMBED_RATIO, sep_b[by_bytes], sep_k[by_bytes])
            need = _interp_loglog(p["kg"], sep_k[by_kg], sep_b[by_kg])
            entry.update(
                layer=p["layer"],
                prefix_bytes=p["bytes"],
                kg=p["kg"],
                kg_separate_at_budget_over_1_25=kg_sep,
                ratio=budget / need,
                met=budget / need <= EMBED_RATIO,
            )
        else:
            entry.update(layer=None, met=False, reason="no layer boundary within the budget")
        embedding.append(entry)
    plain_info = read_stream_info(plain)
    lf_end = plain_info.segments[0].units[0]
    first_plain = lf_end.offset + lf_end.length
    first = prefixes[0]["bytes"]
    times = {
        f"{r:g}": {
            "first_frame_s": first * 8 / (r * 1e6),
            "full_quality_s": total * 8 / (r * 1e6),
            "v11_first_frame_s": first_plain * 8 / (r * 1e6),
            "v11_full_quality_s": len(plain) * 8 / (r * 1e6),
        }
        for r in RATES_MBIT
    }
    return {
        "sequence": name,
        "frames": anim.frames,
        "vertices": anim.vertices,
        "kg": kg,
        "basis": seg.basis,
        "layers": len(seg.units),
        "head": info.head,
        "bytes": total,
        "v11_bytes": len(plain),
        "overhead": total / len(plain) - 1.0,
        "first_prefix": first,
        "first_share": first / total,
        "first_kg": prefixes[0]["kg"],
        "prefixes": prefixes,
        "separate": separate,
        "embedding": embedding,
        "times": times,
        "encode_cpu_s": {"layered": cpu_layered, "v11": cpu_plain},
    }


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| sequence | v1.1 | v1.2 | +% | layers | first prefix (KG %) | 10 % / 25 % / 50 %: "
        "KG prefix vs separate of 1/1.25 the bytes (ratio) | first frame / full at 2 Mbit/s "
        "(v1.1) | "
        "at 20 Mbit/s (v1.1) |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        emb = []
        for e in r["embedding"]:
            if e["layer"] is None:
                emb.append("-")
            else:
                ok = "ok" if e["met"] else "NO"
                sep = e["kg_separate_at_budget_over_1_25"]
                emb.append(f"{e['kg']:.3g} vs {sep:.3g} ({e['ratio']:.2f}) {ok}")
        t2, t20 = r["times"]["2"], r["times"]["20"]
        lines.append(
            f"| {r['sequence']} | {r['v11_bytes'] / 1000:.1f} KB | {r['bytes'] / 1000:.1f} KB "
            f"| {100 * r['overhead']:+.1f} | {r['layers']} | {100 * r['first_share']:.0f} % "
            f"({r['first_kg']:.3g}) | {' / '.join(emb)} | {t2['first_frame_s']:.2f} / "
            f"{t2['full_quality_s']:.2f} s ({t2['v11_first_frame_s']:.2f} / "
            f"{t2['v11_full_quality_s']:.2f}) | {t20['first_frame_s']:.3f} / "
            f"{t20['full_quality_s']:.3f} s ({t20['v11_first_frame_s']:.3f} / "
            f"{t20['v11_full_quality_s']:.3f}) |"
        )
    return "\n".join(lines)


def curves(rows: list[dict[str, Any]]) -> str:
    """KG against bytes, as text: the layered prefixes and the separate encodings."""
    out = []
    for r in rows:
        lay = ", ".join(f"{p['bytes'] / 1000:.1f}:{p['kg']:.3g}" for p in r["prefixes"])
        sep = ", ".join(f"{s['bytes'] / 1000:.1f}:{s['kg']:.3g}" for s in r["separate"])
        out.append(f"{r['sequence']} layered KB:KG% {lay}\n{r['sequence']} separate KB:KG% {sep}")
    return "\n".join(out)


def plot(rows: list[dict[str, Any]], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3.5), squeeze=False)
    for ax, r in zip(axes[0], rows, strict=True):
        ax.loglog(
            [s["bytes"] for s in r["separate"]], [s["kg"] for s in r["separate"]], "o-",
            label="separate v1.1",
        )
        ax.loglog(
            [p["bytes"] for p in r["prefixes"]], [p["kg"] for p in r["prefixes"]], "s-",
            label="v1.2 prefixes",
        )
        ax.set_title(r["sequence"])
        ax.set_xlabel("bytes")
        ax.set_ylabel("KG %")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sequences", nargs="+", default=list(SEQUENCES))
    ap.add_argument("--kg", type=float, default=0.1)
    ap.add_argument("--plot", type=Path)
    ap.add_argument(
        "--mid-fraction",
        type=float,
        help="the middle pass's shift as a fraction of the first "
        "(codec.layers_encoder.MID_FRACTION; default the encoder's)",
    )
    args = ap.parse_args(argv)
    if args.mid_fraction is not None:
        import codec.layers_encoder

        codec.layers_encoder.MID_FRACTION = args.mid_fraction
    rows = []
    for name in args.sequences:
        if not (data_dir() / name).is_dir():
            print(f"{name}: not in {data_dir()}, skipped")
            continue
        rows.append(measure(name, args.kg))
        print(f"{name}: done", flush=True)
    OUT.mkdir(exist_ok=True)
    suffix = "" if args.mid_fraction is None else f"_mid{args.mid_fraction:g}"
    (OUT / f"layers{suffix}.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows))
    print(curves(rows))
    if args.plot is not None:
        print(f"plot: {args.plot}" if plot(rows, args.plot) else "plot: matplotlib not installed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
