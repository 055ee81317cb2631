"""The `meshwave` console script: the codec commands plus `serve`, `worker`, `upload` and
`fetch`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit, urlunsplit

if TYPE_CHECKING:
    from service.settings import Settings

DEFAULT_SERVER = "http://127.0.0.1:8000"


def _bar(
    desc: str, total: int, unit: str, quiet: bool
) -> tuple[Callable[[int], None], Callable[[], None]]:
    """A tqdm bar on stderr set to absolute positions; returns (set_position, close)."""
    if quiet:
        return (lambda _n: None), (lambda: None)
    from tqdm import tqdm

    scale = unit == "B"
    bar = tqdm(
        total=total,
        desc=desc,
        unit=unit,
        unit_scale=scale,
        unit_divisor=1024 if scale else 1000,
        leave=False,
        file=sys.stderr,
        mininterval=0.1,
    )

    def update(n: int) -> None:
        if n > bar.n:
            bar.update(min(n, total) - bar.n)

    return update, bar.close


def _int_in(low: int, high: int) -> Callable[[str], int]:
    """An argparse type: an integer in [low, high], else a one-line error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, not {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is out of range {low}-{high}")
        return value

    return parse


def _check_listen(host: str, port: int) -> None:
    """Bind (host, port) once and release it, so that a busy port or an unknown host is a
    one-line error before start-up instead of uvicorn's log after it."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ValueError(f"--host {host}: cannot resolve it ({exc.strerror})") from None
    family, _, _, _, addr = infos[0]
    try:
        with socket.socket(family, socket.SOCK_STREAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(addr)
    except OSError as exc:
        raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def _settings(args: argparse.Namespace) -> Settings:
    """The MESHWAVE_* settings with serve's and worker's command-line overrides (--data-dir,
    --workers), validated, and the data directory checked: ValueError naming the problem (the
    argument, or the environment variable it came from)."""
    from pydantic import ValidationError

    from service.settings import Settings, check_data_dir, describe_errors

    overrides: dict[str, Any] = {}
    if args.data_dir:
        overrides["data_dir"] = Path(args.data_dir)
    if args.workers is not None:
        overrides["workers"] = args.workers
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        raise ValueError("invalid settings: " + "; ".join(describe_errors(exc))) from None
    try:
        check_data_dir(settings.data_dir)
    except ValueError as exc:
        where = "--data-dir" if args.data_dir else "MESHWAVE_DATA_DIR"
        raise ValueError(f"{where}: {exc}") from None
    return settings


def _cmd_serve(args: argparse.Namespace) -> int:
    from service.server import run
    from service.settings import is_loopback

    settings = _settings(args)
    if settings.open_mode and not is_loopback(args.host):
        raise ValueError(
            f"refusing to listen on {args.host!r} without API keys; set MESHWAVE_API_KEYS "
            "or bind to 127.0.0.1"
        )
    port = args.port
    if port is None:
        env_port = os.environ.get("MESHWAVE_PORT", "8000")
        try:
            port = _int_in(1, 65535)(env_port)
        except argparse.ArgumentTypeError as exc:
            raise ValueError(f"MESHWAVE_PORT={env_port}: {exc}") from None
    _check_listen(args.host, port)
    run(args.host, port, settings.data_dir, settings.workers)
    return 0


def _cmd_worker(args: argparse.Namespace) -> int:
    """Run encoder workers until SIGTERM/SIGINT: jobs from MESHWAVE_QUEUE_URL's queue (or,
    unset, the data directory's SQLite queue), with the same MESHWAVE_* settings as serve.
    On the signal no new job is taken, running ones get MESHWAVE_SHUTDOWN_GRACE_S to finish,
    then are stopped and given back to the queue."""
    import logging
    import signal
    import threading

    from service.jobs.runner import LocalProcessRunner, build_runner
    from service.storage import open_blob_store
    from service.storage.scratch import close_scratch, open_scratch
    from service.storage.sql import open_metadata_store

    settings = _settings(args)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s"
    )
    log = logging.getLogger("meshwave.worker")
    # the same stores as `meshwave serve` (service.app.build_services), and no HTTP
    scratch = open_scratch(settings.scratch_path)
    blobs = open_blob_store(settings.blob_url, settings.data_dir / "blobs", scratch)
    store = open_metadata_store(settings.database_url, settings.database_path)
    try:
        runner = build_runner(settings, store, blobs, scratch, role="worker")
    except Exception as exc:
        close_scratch(scratch)
        raise ValueError(f"cannot open the job queue: {type(exc).__name__}: {exc}") from None
    assert isinstance(runner, LocalProcessRunner)
    done = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        # graceful: take no new message; running jobs may finish within the grace period,
        # then they are stopped and given back to the queue (another worker takes them at
        # once, not after their lease); a second signal stops them now
        grace = 0.0 if done.is_set() else settings.shutdown_grace_s
        runner.drain(time.monotonic() + grace)
        if not done.is_set():
            log.info("signal %d: stopping; %d running job(s) have %g s to finish "
                     "(MESHWAVE_SHUTDOWN_GRACE_S)", signum, runner.running(), grace)  # fmt: skip
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    queue = urlsplit(settings.queue_url).scheme if settings.queue_url else "sqlite"
    log.info(
        "meshwave worker: %d encoder process(es), %s queue %r, data directory %s",
        settings.workers, queue, settings.queue_name, settings.data_dir.resolve(),
    )  # fmt: skip
    runner.start()
    try:
        while not done.wait(0.5):
            if not runner.alive():
                log.error("the job supervisor stopped; exiting")
                return 1
    finally:
        runner.stop()
        close = getattr(store, "close", None)
        if close is not None:
            close()
        close_scratch(scratch)
    log.info("meshwave worker stopped")
    return 0


def _cmd_upload(args: argparse.Namespace) -> int:
    from service.client import Client, expand_inputs

    paths = expand_inputs(args.files)
    server = args.server.rstrip("/")
    with Client(server, api_key=args.api_key) as client:
        total = sum(p.stat().st_size for p in paths) + (
            Path(args.mesh).stat().st_size if args.mesh else 0
        )
        set_sent, close = _bar(f"upload {len(paths)} file(s)", total, "B", args.quiet)
        try:
            res = client.upload(
                paths,
                bpvf=args.bpvf,
                kg=args.kg,
                scheme=args.scheme,
                levels=args.levels,
                public=args.public,
                mesh=args.mesh,
                segment_frames=args.segment_frames,
                progress=lambda sent, _total: set_sent(sent),
            )
        finally:
            close()
        url = f"{server}/v1/animations/{res.id}"
        out: dict[str, Any] = {"id": res.id, "url": url, "status_url": res.status_url}
        if res.read_token:
            out["read_token"] = res.read_token
        if args.wait:
            set_job, close = _bar("encode", 1000, "‰", args.quiet)
            try:
                st = client.wait(
                    res.id, timeout=args.timeout, progress=lambda f: set_job(int(f * 1000))
                )
            finally:
                close()
            out["status"] = st
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{res.id} {url}")
    if res.read_token:
        print(f"read token: {res.read_token}")
    if args.wait:
        st = out["status"]
        parts = [f"{st.get('frames')} frames x {st.get('vertices')} vertices"]
        if st.get("bytes") is not None:
            parts.append(f"{st['bytes']} bytes")
        if isinstance(st.get("bpvf"), int | float):
            parts.append(f"{st['bpvf']:.3f} bpvf")
        if isinstance(st.get("kg"), int | float):
            parts.append(f"KG {st['kg']:.4f} %")
        if st.get("levels") is not None:
            parts.append(f"{st['levels']} levels")
        print("done: " + ", ".join(parts))
    return 0


def split_animation_url(url: str) -> tuple[str, str, str | None]:
    """`http://h:p/v1/animations/ID[/...][?token=T]` -> (base URL, ID, token or None)."""
    parts = urlsplit(url)
    marker = "/v1/animations/"
    if parts.scheme not in ("http", "https") or marker not in parts.path:
        raise ValueError(f"{url}: expected an animation URL like http://HOST/v1/animations/ID")
    prefix, _, rest = parts.path.partition(marker)
    animation_id = rest.split("/", 1)[0]
    if not animation_id:
        raise ValueError(f"{url}: no animation id after {marker}")
    base = urlunsplit((parts.scheme, parts.netloc, prefix, "", ""))
    token = parse_qs(parts.query).get("token", [None])[0]
    return base, animation_id, token


def _frame_range(text: str) -> tuple[int, int]:
    """An argparse type: `A:B`, original frames A..B-1."""
    a, sep, b = text.partition(":")
    try:
        lo, hi = int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A:B (frame numbers), not {text!r}") from None
    if not sep or not 0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"expected A:B with 0 <= A < B, not {text!r}")
    return lo, hi


def _fetch_segments(client: Any, animation_id: str, token: str | None, args: argparse.Namespace,
                    manifest: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """Fetch segment by segment (only those `--frames` needs), writing each segment's frames
    as it is decoded when the output format allows (else all at the end); progress per
    segment on stderr. A format 1.2 stream with `--progressive`: layer by layer, each layer's
    recorded KG and bytes reported as it lands. Returns the summary (frames, vertices, fps,
    bytes, segments; 1.2 progressive: layers)."""
    import numpy as np

    from codec.animation import Animation
    from codec.io import open_writer, output_format, write_animation
    from service.client import LayerTiming, SegmentTiming

    plan = client.plan_segments(
        animation_id,
        frames=args.frames,
        levels=args.levels,
        token=token,
        manifest=manifest,
        layers=args.layers,
    )
    total = plan.output_frames
    if total == 0:
        raise ValueError(
            f"frames {plan.frames[0]}:{plan.frames[1]} hold no frame at level {plan.level} "
            f"(one frame every {plan.step}); ask for more frames or levels"
        )
    incremental = output_format(args.output) not in ("glb", "gltf")
    writer: Any = None
    held: list[Any] = []
    timings: list[SegmentTiming] = []
    layer_timings: list[LayerTiming] = []
    vertices = 0

    def on_layer(s: int, j: int, anim: Any) -> None:
        t = layer_timings[-1]
        if not args.quiet:
            kg = "?" if t.kg is None else f"{t.kg:.3f} %"
            print(
                f"segment {s} layer {j} ({t.kind}): {t.bytes} bytes ({t.prefix_bytes} with the "
                f"head and layers 0..{j}), KG {kg}, {t.frames} frames decoded, received at "
                f"{t.received_s * 1e3:.1f} ms, decoded at {t.decoded_s * 1e3:.1f} ms",
                file=sys.stderr,
            )

    def on_segment(s: int, anim: Any) -> None:
        nonlocal writer, vertices
        vertices = anim.vertices
        if incremental:
            if writer is None:
                writer = open_writer(args.output, anim.faces, anim.vertices, anim.fps, total=total)
            writer.write(anim.positions)
        else:
            held.append(anim)
        t = timings[-1]
        if not args.quiet:
            print(
                f"segment {s} ({len(timings)}/{len(plan.segments)}): frames {t.first}:"
                f"{t.first + t.frames}, {t.bytes} bytes, {t.kept} frames decoded, received at "
                f"{t.received_s * 1e3:.1f} ms, decoded at {t.decoded_s * 1e3:.1f} ms",
                file=sys.stderr,
            )

    try:
        by_layer = plan.layered and args.progressive
        data = client.fetch_segments(
            animation_id,
            on_segment,
            token=token,
            timings=timings,
            plan=plan,
            on_layer=on_layer if by_layer else None,
            layer_timings=layer_timings if by_layer else None,
        )
    finally:
        if writer is not None:
            writer.close()
    if not incremental:
        pos = np.concatenate([a.positions for a in held])
        write_animation(Animation(pos, held[0].faces, fps=plan.fps), args.output)
    return {
        "frames": total,
        "vertices": vertices,
        "fps": plan.fps,
        "bytes": len(data),
        "frame_range": list(plan.frames),
        "segments": [
            {
                "segment": t.segment,
                "first": t.first,
                "frames": t.frames,
                "kept": t.kept,
                "bytes": t.bytes,
                "received_ms": round(t.received_s * 1e3, 2),
                "decoded_ms": round(t.decoded_s * 1e3, 2),
            }
            for t in timings
        ],
        **(
            {
                "layers": [
                    {
                        "segment": t.segment,
                        "layer": t.layer,
                        "kind": t.kind,
                        "kg": t.kg,
                        "bytes": t.bytes,
                        "prefix_bytes": t.prefix_bytes,
                        "frames": t.frames,
                        "received_ms": round(t.received_s * 1e3, 2),
                        "decoded_ms": round(t.decoded_s * 1e3, 2),
                    }
                    for t in layer_timings
                ]
            }
            if layer_timings
            else {}
        ),
        "time_to_first_frame_ms": round(
            (layer_timings[0] if layer_timings else timings[0]).decoded_s * 1e3, 2
        ),
    }


def _cmd_fetch(args: argparse.Namespace) -> int:
    base, animation_id, url_token = split_animation_url(args.url)

    from codec.coder import decode
    from codec.io import write_animation
    from service.client import Client, LevelTiming

    token = args.token or url_token
    t0 = time.perf_counter()
    with Client(base, api_key=args.api_key) as client:
        manifest = client.manifest(animation_id, token=token) if (
            args.progressive or args.frames or args.layers
        ) else {}  # fmt: skip
        segs = manifest.get("segments") or []
        # several segments, or quality layers (format 1.2): unit by unit
        segmented = len(segs) > 1 or any(u.get("kind") for sg in segs for u in sg["units"])
        if args.frames and not manifest.get("segments"):
            raise ValueError(
                f"{args.url}: --frames needs a stream in segments (format 1.1); this animation "
                "was encoded before them"
            )
        if args.frames or args.layers or (args.progressive and segmented):
            seg = _fetch_segments(client, animation_id, token, args, manifest)
            seconds = time.perf_counter() - t0
            if args.json:
                seg.update({"output": str(args.output), "seconds": round(seconds, 3)})
                print(json.dumps(seg, indent=2))
                return 0
            print(f"time to first decoded frame: {seg['time_to_first_frame_ms']:.1f} ms")
            print(
                f"{args.output}: {seg['frames']} frames at {seg['fps']:g} fps, "
                f"{seg['vertices']} vertices, {len(seg['segments'])} segment(s) "
                f"({seg['bytes']} bytes fetched, {seconds:.2f} s)"
            )
            return 0
        if args.progressive:
            timings: list[LevelTiming] = []

            def report(k: int, anim: Any) -> None:
                t = timings[-1]
                if not args.quiet:
                    print(
                        f"level {k}: {t.bytes} bytes, {anim.frames} frames decoded, "
                        f"received at {t.received_s * 1e3:.1f} ms, decoded at "
                        f"{t.decoded_s * 1e3:.1f} ms",
                        file=sys.stderr,
                    )

            data = client.fetch_progressive(
                animation_id, report, levels=args.levels, token=token, timings=timings
            )
            anim = decode(data)
            first = timings[0].decoded_s if timings else float("nan")
            summary = {
                "levels": [
                    {
                        "level": t.level,
                        "bytes": t.bytes,
                        "frames": t.frames,
                        "received_ms": round(t.received_s * 1e3, 2),
                        "decoded_ms": round(t.decoded_s * 1e3, 2),
                    }
                    for t in timings
                ],
                "time_to_first_frame_ms": round(first * 1e3, 2),
            }
        else:
            total = int(client.status(animation_id, token=token).get("bytes") or 0)
            set_recv, close = _bar("fetch", total, "B", args.quiet or not total)
            buf = bytearray()
            try:
                for chunk in client.iter_bitstream(animation_id, token=token):
                    buf += chunk
                    set_recv(len(buf))
            finally:
                close()
            data = bytes(buf)
            anim = decode(data)
            summary = {}
    write_animation(anim, args.output)
    seconds = time.perf_counter() - t0
    if args.json:
        summary.update(
            {
                "output": str(args.output),
                "bytes": len(data),
                "frames": anim.frames,
                "vertices": anim.vertices,
                "seconds": round(seconds, 3),
            }
        )
        print(json.dumps(summary, indent=2))
        return 0
    if args.progressive:
        print(f"time to first decoded frame: {summary['time_to_first_frame_ms']:.1f} ms")
    print(
        f"{args.output}: {anim.frames} frames at {anim.fps:g} fps, {anim.vertices} vertices "
        f"({len(data)} bytes fetched, {seconds:.2f} s)"
    )
    return 0


def add_service_commands(sub: Any) -> None:
    """Add serve, upload and fetch to the codec CLI's subparsers."""
    p = sub.add_parser("serve", help="run the HTTP service (uvicorn)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (non-loopback needs API keys)")
    p.add_argument(
        "--port", type=_int_in(1, 65535), help="TCP port (default: MESHWAVE_PORT, else 8000)"
    )
    p.add_argument("--data-dir", help="where animations are stored (default: MESHWAVE_DATA_DIR)")
    p.add_argument("--workers", type=_int_in(1, 256), help="encode worker processes (1-256)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser(
        "worker",
        help="run encoder workers for the jobs of MESHWAVE_QUEUE_URL (any machine, same "
        "MESHWAVE_* settings as serve)",
    )
    p.add_argument("--data-dir", help="the service's data directory (default: MESHWAVE_DATA_DIR)")
    p.add_argument("--workers", type=_int_in(1, 256), help="encoder processes (1-256)")
    p.set_defaults(func=_cmd_worker)

    server_default = os.environ.get("MESHWAVE_SERVER", DEFAULT_SERVER)
    key_default = os.environ.get("MESHWAVE_API_KEY")

    p = sub.add_parser("upload", help="upload frames to a server and queue an encode job")
    p.add_argument("files", nargs="+", help="OBJ frames in order (a folder = its *.obj, sorted)")
    p.add_argument(
        "--server", default=server_default, help=f"server URL (default {server_default})"
    )
    rate = p.add_mutually_exclusive_group()
    rate.add_argument("--bpvf", type=float, help="target bits per vertex per frame")
    rate.add_argument("--kg", type=float, help="target KG error in percent")
    p.add_argument("--scheme", help="lifting scheme: 2,0 | 2,2 | 4,2 | 6,2")
    p.add_argument("--levels", type=int, help="temporal decomposition levels")
    p.add_argument("--public", action="store_true", help="readable without a key or token")
    p.add_argument(
        "--segment-frames",
        type=_int_in(1, 1 << 16),
        help="nominal segment length in frames (default 256), a multiple of 2^levels",
    )
    p.add_argument("--mesh", help="connectivity file for .pc2/.mdd input")
    p.add_argument("--api-key", default=key_default, help="API key (default: env MESHWAVE_API_KEY)")
    p.add_argument("--wait", action="store_true", help="wait for the encode job to finish")
    p.add_argument("--timeout", type=float, default=1800.0, help="--wait limit in seconds")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_upload)

    p = sub.add_parser("fetch", help="download an animation from a server and decode it")
    p.add_argument("url", help="the animation's URL, http://HOST/v1/animations/ID")
    p.add_argument("output", help="folder of OBJ frames, .zip, .npz, .glb, .pc2, .mdd")
    p.add_argument(
        "--progressive",
        action="store_true",
        help="fetch level by level (a stream in several segments: segment by segment, "
        "each segment's units; format 1.2: layer by layer, reporting each layer's KG and "
        "bytes), decoding as it arrives; report frames and timings",
    )
    p.add_argument(
        "--levels",
        type=int,
        help="with --progressive or --frames: stop after this level (default: all)",
    )
    p.add_argument(
        "--layers",
        type=_int_in(1, 255),
        help="a format 1.2 stream: at most this many quality layers of every segment "
        "(default: all; every layer prefix decodes every frame)",
    )
    p.add_argument(
        "--frames",
        type=_frame_range,
        help="A:B: only original frames A..B-1, fetching only the segments they need",
    )
    p.add_argument("--token", help="read token of a private animation")
    p.add_argument("--api-key", default=key_default, help="API key (default: env MESHWAVE_API_KEY)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_fetch)


def build_parser() -> argparse.ArgumentParser:
    """The full `meshwave` parser: codec commands plus service commands."""
    from codec.cli import build_parser as codec_parser

    parser, sub = codec_parser()
    add_service_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point."""
    from codec.cli import run

    return run(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
