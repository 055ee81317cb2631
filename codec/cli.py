"""The `meshwave` codec commands: encode, decode, info, eval, convert, demo.

`build_parser()` returns the parser and its subparsers so that `service/cli.py` can add the
service commands (serve, upload, fetch) without codec/ importing service/.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from codec.errors import MeshwaveError

ENCODER_EFFORTS = ("fast", "medium", "slow")
"""`codec.coder.EFFORTS`, default first (repeated: the parser must not import the codec)."""

Handler = Callable[[argparse.Namespace], int]


def _progress_bar(desc: str, quiet: bool) -> tuple[Callable[[float], None], Callable[[], None]]:
    """A tqdm bar driven by a 0..1 progress callback; returns (update, close)."""
    if quiet:
        return (lambda _f: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=1000, desc=desc, unit="‰", leave=False, file=sys.stderr, mininterval=0.2)

    def update(fraction: float) -> None:
        target = int(max(0.0, min(1.0, fraction)) * 1000)
        if target > bar.n:
            bar.update(target - bar.n)

    return update, bar.close


def _cmd_encode(args: argparse.Namespace) -> int:
    from codec.coder import decode, encode
    from codec.container import read_stream_info
    from codec.io import read_animation
    from codec.metrics import bpvf, kg_error

    anim = read_animation(args.input, fps=args.fps, mesh=args.mesh)
    update, close = _progress_bar("encode", args.quiet)
    t0 = time.perf_counter()
    try:
        data = encode(
            anim,
            bpvf=args.bpvf,
            kg=args.kg,
            max_error=args.max_error,
            scheme=args.scheme,
            levels=args.levels,
            spatial=not args.iid,
            effort=args.effort,
            progress=update,
        )
    finally:
        close()
    seconds = time.perf_counter() - t0
    Path(args.output).write_bytes(data)
    info = read_stream_info(data)
    decoded = decode(data)
    kg = kg_error(anim.positions, decoded.positions)
    rate = bpvf(len(data), anim.frames, anim.vertices)
    print(
        f"{args.output}: {len(data)} bytes, {rate:.3f} bpvf, KG {kg:.4f} %, "
        f"{anim.frames} frames x {anim.vertices} vertices, scheme [{info.header.scheme}], "
        f"{info.header.levels} levels, {seconds:.2f} s "
        f"({anim.frames * anim.vertices / max(seconds, 1e-9) / 1e6:.2f} M vertex-frames/s)"
    )
    return 0


def _cmd_decode(args: argparse.Namespace) -> int:
    from codec.coder import decode
    from codec.io import write_animation

    data = Path(args.input).read_bytes()
    anim = decode(data, levels=args.levels, full_rate=args.full_rate)
    write_animation(anim, args.output)
    print(f"{args.output}: {anim.frames} frames at {anim.fps:g} fps, {anim.vertices} vertices")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from codec.container import read_stream_info

    data = Path(args.input).read_bytes()
    info = read_stream_info(data)
    doc = info.to_dict()
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    h = doc
    print(
        f"meshwave stream v{h['version']}: {h['frames']} frames, {h['vertices']} vertices, "
        f"{h['faces']} faces, {h['fps']:g} fps, scheme [{h['scheme']}], {h['levels']} levels"
    )
    print(f"{'chunk':<14}{'level':>6}{'offset':>10}{'length':>10}{'frames':>8}")
    for c in h["chunks"]:
        print(f"{c['type']:<14}{c['level']:>6}{c['offset']:>10}{c['length']:>10}{c['frames']:>8}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from codec.io import read_animation
    from codec.metrics import kg_error, max_error, rmse

    a = read_animation(args.original)
    b = read_animation(args.decoded)
    if a.positions.shape != b.positions.shape:
        raise MeshwaveError(
            f"shape mismatch: {args.original} is {a.positions.shape}, "
            f"{args.decoded} is {b.positions.shape}"
        )
    res = {
        "kg": kg_error(a.positions, b.positions),
        "rmse": rmse(a.positions, b.positions),
        "max_error": max_error(a.positions, b.positions),
    }
    if args.json:
        print(json.dumps(res))
    else:
        print(
            f"KG {res['kg']:.4f} %   RMSE {res['rmse']:.3e} (of bbox diagonal)   "
            f"max error {res['max_error']:.3e}"
        )
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from codec.io import convert

    anim = convert(args.input, args.output, fps=args.fps, mesh=args.mesh)
    print(f"{args.output}: {anim.frames} frames, {anim.vertices} vertices")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from codec.demo import run_demo

    return run_demo(quiet=args.quiet)


def build_parser() -> tuple[argparse.ArgumentParser, Any]:
    """The `meshwave` parser and its subparsers action (for adding more commands)."""
    parser = argparse.ArgumentParser(
        prog="meshwave", description="Streaming compression of mesh animations."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("encode", help="compress an animation to .mwv")
    p.add_argument("input", help="folder of OBJ frames, .zip, .npz, .glb/.gltf, .pc2/.mdd")
    p.add_argument("output", help="output .mwv file")
    rate = p.add_mutually_exclusive_group()
    rate.add_argument("--bpvf", type=float, help="target bits per vertex per frame (all counted)")
    rate.add_argument("--kg", type=float, help="target KG error in percent (fewest bits)")
    rate.add_argument("--max-error", type=float, help="bound on the per-coordinate error")
    p.add_argument("--scheme", default="4,2", help="lifting scheme: 2,0 | 2,2 | 4,2 | 6,2")
    p.add_argument("--levels", type=int, default=4, help="temporal decomposition levels")
    p.add_argument("--iid", action="store_true", help="the paper's i.i.d. subband coding")
    p.add_argument(
        "--effort",
        choices=ENCODER_EFFORTS,
        default=ENCODER_EFFORTS[0],
        help="encoder search (with --kg): fast (default) | medium (+ plain wavelet stream, "
        "0-0.6 %% smaller, ~2x slower) | slow",
    )
    p.add_argument("--fps", type=float, help="frame rate (or sampling rate for glTF)")
    p.add_argument("--mesh", help="connectivity file for .pc2/.mdd input")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_encode)

    p = sub.add_parser("decode", help="decode a .mwv (or a prefix of one)")
    p.add_argument("input")
    p.add_argument("output", help="folder of OBJ frames, .zip, .npz, .glb, .pc2, .mdd")
    p.add_argument("--levels", type=int, help="detail levels to apply (0 = LF only)")
    p.add_argument("--full-rate", action="store_true", help="synthesize all frames")
    p.set_defaults(func=_cmd_decode)

    p = sub.add_parser("info", help="show the header and chunk table")
    p.add_argument("input")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("eval", help="compare two animations (KG, RMSE, max error)")
    p.add_argument("original")
    p.add_argument("decoded")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("convert", help="convert between animation formats without coding")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--fps", type=float)
    p.add_argument("--mesh", help="connectivity file for .pc2/.mdd input")
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("demo", help="encode a built-in sample and decode every level")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_demo)
    return parser, sub


def run(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> int:
    """Parse and dispatch; bad input gives a one-line error and exit code 2, never a traceback."""
    args = parser.parse_args(argv)
    handler: Handler = args.func
    try:
        return handler(args)
    except (MeshwaveError, ValueError, OSError) as exc:
        print(f"meshwave {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point for the codec commands alone."""
    parser, _ = build_parser()
    return run(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
