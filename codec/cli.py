"""The `meshwave` codec commands: encode, decode, info, eval, convert, demo.

`build_parser()` returns the parser and its subparsers so that `service/cli.py` can add the
service commands (serve, upload, fetch) without codec/ importing service/.
"""

from __future__ import annotations

import argparse
import itertools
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


def _open_source(args: argparse.Namespace) -> Any:
    """The input as a frame source: codec.io's incremental reader when it has one, else the
    whole animation read into memory."""
    try:
        from codec.io.registry import open_frames
    except ImportError:  # an older codec.io: read the whole animation
        from codec.io import read_animation
        from codec.segments import AnimationSource

        return AnimationSource(read_animation(args.input, fps=args.fps, mesh=args.mesh))
    return open_frames(args.input, fps=args.fps, mesh=args.mesh)


def _parse_frames(text: str | None) -> tuple[int, int] | None:
    """`A:B` (B exclusive; either side may be omitted) -> (A, B) with B = -1 for the end."""
    if text is None:
        return None
    lo, sep, hi = text.partition(":")
    try:
        a = int(lo) if lo.strip() else 0
        b = int(hi) if hi.strip() else -1
    except ValueError:
        raise ValueError(f"--frames {text!r}: expected A:B with integer frame numbers") from None
    if not sep:
        raise ValueError(f"--frames {text!r}: expected A:B (B exclusive), e.g. 0:100")
    return a, b


def _cmd_encode(args: argparse.Namespace) -> int:
    src = _open_source(args)
    try:
        return _encode_source(args, src)
    finally:
        close_src = getattr(src, "close", None)
        if close_src is not None:
            close_src()


def _encode_source(args: argparse.Namespace, src: Any) -> int:
    import numpy as np

    from codec.segments import default_jobs, encode_to, iter_decode

    jobs = default_jobs() if args.jobs is None else args.jobs
    if args.reorder:  # the source seen in the new order, so the KG below compares alike
        from codec.reorder import reordered

        same, src = src, reordered(src)
        if src is same:
            why = "no faces, a face repeating a vertex, or a directed edge in two faces"
            print(f"--reorder does not apply ({why}): input order kept", file=sys.stderr)
    searched: list[Any] = []
    update, close = _progress_bar("encode", args.quiet)
    t0 = time.perf_counter()
    out = Path(args.output)
    tmp = out.with_name(out.name + ".part")
    try:
        with open(tmp, "wb") as f:
            size = encode_to(
                src,
                f,
                bpvf=args.bpvf,
                kg=args.kg,
                max_error=args.max_error,
                scheme=args.scheme,
                levels=args.levels,
                spatial=not args.iid,
                effort=args.effort,
                segment_frames=args.segment_frames,
                overlap=args.overlap,
                jobs=jobs,
                progress=update,
                searched=searched,
                layers=not getattr(args, "no_layers", False),
                keep_face_order=getattr(args, "keep_face_order", False),
            )
        tmp.replace(out)
    finally:
        close()
        tmp.unlink(missing_ok=True)
    seconds = time.perf_counter() - t0
    from codec.container import read_stream_info

    data = out.read_bytes()
    info = read_stream_info(data)
    # KG over the whole animation, segment by segment: sum of squared errors over the sum of
    # per-frame-centred energies (the KG normalization is a sum over frames)
    sse = energy = 0.0
    for seg, dec in zip(info.segments, iter_decode(data, full_rate=True), strict=True):
        ref = np.asarray(src.read(seg.first, seg.stop), dtype=np.float64)
        d = ref - dec
        sse += float(np.einsum("ijk,ijk->", d, d))
        c = ref - ref.mean(axis=1, keepdims=True)
        energy += float(np.einsum("ijk,ijk->", c, c))
    kg = 100.0 * np.sqrt(sse / energy) if energy > 0 else float("inf")
    t, v = info.header.frames, info.header.vertices
    print(
        f"{args.output}: {size} bytes, {8.0 * size / (t * v):.3f} bpvf, KG {kg:.4f} %, "
        f"{t} frames x {v} vertices, {len(info.segments)} segment(s) of "
        f"{info.header.segment_frames}, scheme [{info.header.scheme}], "
        f"{info.header.levels} levels, {seconds:.2f} s "
        f"({t * v / max(seconds, 1e-9) / 1e6:.2f} M vertex-frames/s, {jobs} job(s))"
    )
    short = [i for i, h in enumerate(searched) if h is not None and h.short]
    if short:
        which = "the stream" if len(searched) == 1 else f"{len(short)} of {len(searched)} segments"
        print(
            f"note: smaller than the --bpvf {args.bpvf:g} asked ({which}): no stream of this "
            "encoder up to that size has a smaller error (the next finer ones are far bigger, "
            "e.g. past the finest trajectory-basis stream, or float32 precision is reached)"
        )
    return 0


def _write_streamed(
    data: bytes,
    output: str,
    levels: int | None,
    full_rate: bool,
    frames: tuple[int, int] | None,
    layers: int | None = None,
) -> tuple[int, float, int] | None:
    """Decode segment by segment straight into an OBJ folder, .zip or .pc2 file (memory
    bounded by one segment); None for the other formats (they are written whole)."""
    from codec.io.frames import open_writer
    from codec.io.registry import output_format
    from codec.segments import iter_plan, plan_decode

    if output_format(output) not in ("obj-folder", "obj-zip", "pc2"):
        return None
    plan = plan_decode(data, levels=levels, full_rate=full_rate, frames=frames, layers=layers)
    parts = iter_plan(data, plan)  # segment by segment, cross-faded at the boundaries
    seg0 = next(parts)
    v = plan.info.header.vertices
    with open_writer(output, seg0.faces, v, plan.fps, total=plan.frames) as out:
        for anim in itertools.chain([seg0], parts):
            if len(anim.positions):  # none from a segment decoded for its overlap alone
                out.write(anim.positions)
    return plan.frames, plan.fps, v


def _cmd_decode(args: argparse.Namespace) -> int:
    from codec.container import read_stream_info
    from codec.io import write_animation
    from codec.segments import decode, usable_prefix

    data = Path(args.input).read_bytes()
    if args.bytes is not None:  # the first N bytes, decoded up to the last complete layer
        data = data[: usable_prefix(data[: max(args.bytes, 0)])]
    frames = _parse_frames(args.frames)
    if frames is not None and frames[1] < 0:
        frames = (frames[0], read_stream_info(data).header.frames)
    done = _write_streamed(data, args.output, args.levels, args.full_rate, frames, args.layers)
    if done is None:
        anim = decode(
            data, levels=args.levels, full_rate=args.full_rate, frames=frames, layers=args.layers
        )
        write_animation(anim, args.output)
        done = (anim.frames, anim.fps, anim.vertices)
    n, fps, v = done
    where = "" if frames is None else f" (original frames {frames[0]}:{frames[1]})"
    print(f"{args.output}: {n} frames at {fps:g} fps, {v} vertices{where}")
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
    segs = h["segments"]
    if h["version"] != "1.0":
        print(f"{len(segs)} segment(s) of nominal length {h['segment_frames']} frames")
        for sg in segs:
            print(
                f"  segment {sg['index']}: frames {sg['first_frame']}:"
                f"{sg['first_frame'] + sg['frames']} ({sg['start_time']:.3f}-"
                f"{sg['end_time']:.3f} s), {sg['details']} details"
                + (", trajectory basis" if sg["basis"] else "")
            )
            if "layers" in sg:  # v1.2: quality layers (docs/format.md 11)
                print(f"    {sg['layers']} layers: " + ", ".join(
                    f"{u['level']} {u['kind']} {u['length']} B -> {u['bytes']} B KG "
                    f"{u['kg']:.3g} %" for u in sg["units"]
                ))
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
    p.add_argument(
        "--segment-frames",
        type=int,
        metavar="S",
        help="frames per segment (a multiple of 2^levels; default 256: one segment up to 256 "
        "frames)",
    )
    p.add_argument(
        "--overlap",
        type=int,
        metavar="O",
        help="frames of the next segment each segment also codes, cross-faded when decoded "
        "(no seam; below S; default 4, at most S/16; 0: none)",
    )
    p.add_argument(
        "--jobs", type=int, metavar="N", help="encode segments in N processes (default: cores)"
    )
    p.add_argument("--fps", type=float, help="frame rate (or sampling rate for glTF)")
    p.add_argument("--mesh", help="connectivity file for .pc2/.mdd input")
    p.add_argument(
        "--reorder",
        action="store_true",
        help="renumber vertices and faces for the cheapest connectivity (the decoded mesh "
        "keeps the new order, not the input's)",
    )
    p.add_argument(
        "--keep-face-order",
        action="store_true",
        help="keep the input's face list order too (by default only the vertex order is kept "
        "and the faces, each with its winding, may decode in another order: format 1.3 "
        "LABELLED connectivity, docs/format.md 7.7, 2-4x smaller)",
    )
    p.add_argument(
        "--no-layers",
        action="store_true",
        help="write format 1.1 (LF and DETAIL chunks) instead of 1.2's quality layers",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_encode)

    p = sub.add_parser("decode", help="decode a .mwv (or a prefix of one)")
    p.add_argument("input")
    p.add_argument("output", help="folder of OBJ frames, .zip, .npz, .glb, .pc2, .mdd")
    p.add_argument("--levels", type=int, help="detail levels to apply (0 = LF only)")
    p.add_argument("--full-rate", action="store_true", help="synthesize all frames")
    p.add_argument(
        "--frames",
        metavar="A:B",
        help="only original frames A..B-1 (decodes only the segments they need)",
    )
    p.add_argument(
        "--layers",
        type=int,
        metavar="K",
        help="format 1.2: decode every segment from at most its first K quality layers",
    )
    p.add_argument(
        "--bytes",
        type=int,
        metavar="N",
        help="decode only the first N bytes of the stream, up to their last complete layer "
        "(as a viewer that has received N bytes)",
    )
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
