"""What runs inside an encoder worker process: read the upload, encode, verify, report.

The worker only sees local paths (its inputs fetched into scratch space by its supervisor,
`service.jobs.spec.WorkerSpec`) and talks to its parent over a pipe; it never touches the
metadata store or the blob store, so a killed worker cannot leave them half-written.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from codec.errors import MeshwaveError
from service.jobs.spec import JobResult, WorkerSpec


def _watch_parent(initial_ppid: int) -> None:
    """Exit when the parent goes away (an orphaned encode would only waste CPU); the portable
    fallback of `die_with_parent` (needs the GIL, which a long C call may hold)."""
    while True:
        time.sleep(1.0)
        if os.getppid() != initial_ppid:
            os._exit(3)


PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Have the kernel SIGKILL this process the moment its parent dies (Linux prctl
    PR_SET_PDEATHSIG; elsewhere nothing). Used by the forkserver (parent: the server) and by
    every worker (parent: the forkserver), so killing the server -9 stops an encode at once."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the prctl took effect
        os._exit(3)


def _release_forkserver() -> None:
    """Close this worker's copy of the forkserver's liveness pipe. multiprocessing hands it to
    every forkserver child, and the forkserver only exits once *every* copy is closed: without
    this, a worker kept its forkserver (and so itself) alive after the server was killed."""
    try:
        from multiprocessing import forkserver

        fs: Any = forkserver._forkserver  # type: ignore[attr-defined]
        fd = fs._forkserver_alive_fd
        if fd is not None and fs._forkserver_pid is None:  # in a child, not the server
            os.close(fd)
            fs._forkserver_alive_fd = None
    except (ImportError, AttributeError, OSError):
        pass


AS_MARGIN = 512 << 20
"""Address space granted above the resident limit: numba/LLVM and malloc reserve more address
space than they touch (measured: a worker's virtual size stays ~280 MiB above its resident
size, at start and at peak)."""


def _limit_address_space(limit: int) -> None:
    """Hard cap: the worker's address space may grow by no more than `limit` bytes minus what
    is resident now (+ `AS_MARGIN`), so that an allocation beyond it fails in this process
    (MemoryError) instead of taking the host's memory. The supervisor's watchdog kills the
    worker when its resident set passes `limit` (growth the address space does not show)."""
    import resource

    from service.jobs.budget import resident_bytes

    with open("/proc/self/statm") as fh:
        size = int(fh.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    cap = size + max(limit - resident_bytes(), 0) + AS_MARGIN
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


def _check_budget(spec: WorkerSpec, budget: int) -> Any:
    """Count the input for real and refuse what the worker's budget cannot encode."""
    from service.jobs.budget import probe, resident_bytes

    return probe(
        list(spec.frames),
        spec.mesh,
        budget=budget,
        base=resident_bytes(),
        max_unpacked=spec.max_unpacked,
        fps=spec.params.fps,
        segment_frames=spec.params.segment_frames,
        levels=spec.params.levels,
    )


def _open_source(spec: WorkerSpec) -> Any:
    """The upload as a `codec.io.frames.FrameSource` (frames read a range at a time), its
    connectivity checked on its first frame."""
    from codec.animation import Animation
    from codec.io import Limits, open_frames
    from codec.io.frames import FrameSource, open_obj_files

    frames = list(spec.frames)
    fps = spec.params.fps
    limits = Limits(max_uncompressed_bytes=spec.max_unpacked)
    src: FrameSource
    if len(frames) > 1 or frames[0].suffix.lower() == ".obj":
        src = open_obj_files(frames, fps=fps, limits=limits)
    else:
        src = open_frames(frames[0], fps=fps, mesh=spec.mesh, limits=limits)
    try:
        name = frames[0].name if len(frames) == 1 else f"{len(frames)} OBJ frames"
        Animation(src.read(0, 1), src.faces, src.fps).validate(name)
    except BaseException:
        src.close()
        raise
    return src


SECONDS_PER_VF = 1.5e-6
"""Expected encode time per vertex-frame with a kg target (measured 0.9 us on this 2-core
machine, unloaded), for the progress between the codec's stage reports."""
SECONDS_PER_VF_BPVF = 5e-6
"""The same with a bpvf target (its size search: measured 4.4 us)."""


def stream_facts(data: bytes) -> dict[str, Any]:
    """What the manifest needs from a stream: its v1.0 levels (segment 0's for a v1.1 or v1.2
    stream, docs/format.md 10.7, 11.6), the head's length, and per segment its frame range,
    basis flag and units (offset, length, frames, sha256; v1.2 layers also their kind, the
    KG percent the encoder recorded for the prefix ending with them and `bytes`, the
    cumulative head + units 0..j), in file order."""
    from codec.container import read_stream_info

    info = read_stream_info(data)

    def sha(offset: int, length: int) -> str:
        return hashlib.sha256(data[offset : offset + length]).hexdigest()

    levels = [
        {
            "index": int(lev.index),
            "offset": int(lev.offset),
            "length": int(lev.length),
            "frames": int(lev.frames),
            "sha256": sha(lev.offset, lev.length),
        }
        for lev in info.levels
    ]
    segments = [
        {
            "index": int(seg.index),
            "first": int(seg.first),
            "frames": int(seg.frames),
            "basis": bool(seg.basis),
            "overlap": int(seg.overlap),
            "units": [
                {
                    "level": int(u.level),
                    "offset": int(u.offset),
                    "length": int(u.length),
                    "frames": int(u.frames),
                    "sha256": sha(u.offset, u.length),
                    **(
                        {
                            "kind": str(u.kind),
                            "kg": None if u.kg is None else float(u.kg),
                            "bytes": int(u.bytes),
                        }
                        if seg.layered
                        else {}
                    ),
                }
                for u in seg.units
            ],
        }
        for seg in info.segments
    ]
    return {
        "scheme": str(info.header.scheme),
        "levels": int(info.header.levels),
        "level_info": levels,
        "head": {"offset": 0, "length": int(info.head), "sha256": sha(0, info.head)},
        "segments": segments,
        "segment_frames": info.header.segment_frames,
    }


def encode_job(spec: WorkerSpec, send: Any, *, layers: bool = True) -> JobResult:
    """Encode `spec` (frames, mesh, params, out) segment by segment and return the facts of
    the stream (`send`: the pipe's send, for progress messages; `layers`: format 1.2 quality
    layers, False: format 1.1 temporal levels). Memory is bounded by one
    segment (codec.segments.encode_to reads the upload through a FrameSource a segment at a
    time); the verifying decode runs segment by segment too, against the input re-read the
    same way."""
    from codec.container import segment_count
    from codec.segments import encode_to, segment_length

    if spec.memory_budget:
        _check_budget(spec, spec.memory_budget)
    send(("progress", 0.02))
    params = spec.params
    out = spec.out
    with _open_source(spec) as src:
        frames, vertices = int(src.frames), int(src.vertices)
        send(("progress", 0.05))
        per_vf = SECONDS_PER_VF_BPVF if params.bpvf else SECONDS_PER_VF
        seconds = frames * vertices * per_vf
        # The codec reports a few stages only; the supervisor moves the job's progress on in
        # time in between (in its own process: this one's GIL may be held by a long C call).
        send(("eta", 0.05, 0.8, max(seconds, 0.5)))
        last = [0.0]
        levels = params.levels
        total = segment_count(frames, segment_length(frames, levels, params.segment_frames))
        done = [0]
        # segments 1.. encode in `jobs` forked processes (codec.segments, segment 0 here
        # first); the slots this job cannot use go back to the supervisor at once
        jobs = max(1, min(spec.jobs, total - 1))
        send(("slots", jobs))
        if jobs > 1:
            # multiprocessing refuses children to a daemonic process (the supervisor starts
            # workers as daemons so that they never outlive it); these children die with
            # this worker (register_at_fork in job_main), so the refusal does not apply
            import multiprocessing as mp

            mp.current_process()._config["daemon"] = False  # type: ignore[attr-defined]
        send(("segments", 0, total))

        def progress(p: float) -> None:
            f = min(max(float(p), 0.0), 1.0)
            q = 0.05 + 0.8 * f
            if q - last[0] >= 0.01:
                last[0] = q
                send(("progress", q))
            n = min(int(f * total + 1e-9), total)  # encode_to reports (s + within) / total
            if n > done[0]:
                done[0] = n
                send(("segments", n, total))

        with open(out, "wb") as fh:
            size = encode_to(
                src,
                fh,
                bpvf=params.bpvf,
                kg=params.kg,
                scheme=params.scheme,
                levels=levels,
                segment_frames=params.segment_frames,
                jobs=jobs,
                progress=progress,
                layers=layers,  # format 1.2 (quality layers) unless asked for 1.1
            )
            fh.flush()
            os.fsync(fh.fileno())
    send(("eta", None))
    send(("progress", 0.85))
    data = out.read_bytes()
    if len(data) != size:
        raise RuntimeError(f"the stream file holds {len(data)} bytes, the encoder wrote {size}")
    return verify_stream(spec, data, send)


def verify_stream(spec: WorkerSpec, data: bytes, send: Any) -> JobResult:
    """Decode the stream `data` segment by segment against the input `spec` names (re-read
    the same way) and return its facts, the KG error summed over segments (its numerator and
    its per-frame-centred denominator are both sums over frames); progress 0.85 -> 0.95."""
    from codec.metrics import bpvf
    from codec.segments import iter_decode

    facts = stream_facts(data)
    err2 = ext2 = 0.0
    pos = 0
    with _open_source(spec) as src:
        frames, vertices, faces, fps = int(src.frames), int(src.vertices), src.faces, src.fps
        for part in iter_decode(data):
            n = len(part)
            orig = src.read(pos, pos + n).astype(np.float64)
            d = (orig - part).ravel()
            c = (orig - orig.mean(axis=1, keepdims=True)).ravel()
            err2 += float(d @ d)
            ext2 += float(c @ c)
            pos += n
            send(("progress", 0.85 + 0.1 * pos / frames))
    if pos != frames:
        raise RuntimeError(f"decoder returned {pos} frames, expected {frames}")
    if err2 == 0.0:
        kg = 0.0
    elif ext2 == 0.0:
        kg = float("inf")
    else:
        kg = 100.0 * float(np.sqrt(err2 / ext2))
    return JobResult.from_dict(
        {
            "vertices": vertices,
            "faces": int(faces.count),
            "frames": frames,
            "fps": float(fps),
            "bytes": len(data),
            "bpvf": float(bpvf(len(data), frames, vertices)),
            "kg": float(kg) if np.isfinite(kg) else None,
            "sha256": hashlib.sha256(data).hexdigest(),
            **facts,
        }
    )


def _clean_message(exc: BaseException, upload_dir: str) -> str:
    msg = str(exc) or type(exc).__name__
    for prefix in (upload_dir + os.sep, upload_dir):
        msg = msg.replace(prefix, "")
    return msg


def job_main(conn: Connection, spec: WorkerSpec, run: Callable[..., Any] = encode_job) -> None:
    """Process entry point: run one job and send ("done", JobResult) or ("failed", reason).
    `run(spec, send)`: what the process does (default `encode_job`; a split job's tasks,
    service/jobs/segtasks.py), its return value sent as the "done" message."""
    _release_forkserver()
    die_with_parent()
    # the processes this worker forks to encode segments die with it too (PR_SET_PDEATHSIG
    # is not inherited across fork): a killed job leaves nothing running
    os.register_at_fork(after_in_child=die_with_parent)
    threading.Thread(target=_watch_parent, args=(os.getppid(),), daemon=True).start()
    upload_dir = str(spec.input_dir)
    limit = spec.memory_limit
    try:
        if limit:
            _limit_address_space(int(limit))
        result = run(spec, conn.send)
    except MeshwaveError as exc:
        conn.send(("failed", _clean_message(exc, upload_dir)))
    except ValueError as exc:
        conn.send(("failed", f"invalid input or parameters: {_clean_message(exc, upload_dir)}"))
    except MemoryError:
        why = (
            f": it needed more than this server's limit of {int(limit) >> 20} MiB per job "
            "(MESHWAVE_WORKER_MEMORY_LIMIT_BYTES)"
            if limit
            else ""
        )
        conn.send(("failed", f"out of memory while encoding{why}"))
    except OSError as exc:  # the scratch disk full or read-only: say so, without its path
        from service.storage.blobs import storage_failure

        found = storage_failure(exc)
        conn.send(("failed", f"{found[1]}: the encoder could not write the stream; upload again "
                   "later" if found else f"internal error: {type(exc).__name__}: "
                   f"{_clean_message(exc, upload_dir)}"))  # fmt: skip
    except Exception as exc:  # report, do not crash: the reason goes to the job record
        conn.send(
            ("failed", f"internal error: {type(exc).__name__}: {_clean_message(exc, upload_dir)}")
        )
    else:
        conn.send(("done", result))
    finally:
        conn.close()
