"""`meshwave demo`: encode the built-in sample, decode every streaming level, print the table."""

from __future__ import annotations

import time

from codec.coder import decode, encode
from codec.container import read_stream_info
from codec.metrics import bpvf, kg_error, max_error
from codec.sample import sample_animation


def run_demo(quiet: bool = False) -> int:
    """Print sizes, bpvf and errors of the sample at a few rates; returns the exit code."""
    anim = sample_animation()
    print(
        f"sample: {anim.frames} frames x {anim.vertices} vertices, {anim.faces.count} faces, "
        f"{anim.fps:g} fps"
    )
    for kg in (1.0, 0.3, 0.1):
        t0 = time.perf_counter()
        data = encode(anim, kg=kg)
        enc_s = time.perf_counter() - t0
        info = read_stream_info(data)
        t0 = time.perf_counter()
        full = decode(data)
        dec_s = time.perf_counter() - t0
        print(
            f"\ntarget KG {kg:g} %: {len(data)} bytes, "
            f"{bpvf(len(data), anim.frames, anim.vertices):.3f} bpvf, "
            f"KG {kg_error(anim.positions, full.positions):.4f} %, "
            f"max error {max_error(anim.positions, full.positions):.2e}, "
            f"encode {enc_s * 1000:.0f} ms, decode {dec_s * 1000:.0f} ms"
        )
        print(f"  {'level':>5} {'bytes':>8} {'prefix':>8} {'frames':>6} {'fps':>6} {'KG %':>8}")
        for lv in info.levels:
            prefix = data[: lv.offset + lv.length]
            part = decode(prefix)
            ref = anim.positions[:: 1 << (info.header.levels - lv.index)]
            err = kg_error(ref, part.positions)
            print(
                f"  {lv.index:>5} {lv.length:>8} {len(prefix):>8} {part.frames:>6} "
                f"{part.fps:>6.2f} {err:>8.3f}"
            )
    if not quiet:
        print("\n(KG of a prefix is measured against the original frames it stands for.)")
    return 0
