"""Formats 1.1 / 1.2: an animation as a series of independently decodable segments.

A stream is one head (file header, 32-byte HEADER, CONNECTIVITY) and, per segment s (frames
`[s*S, s*S + T_s)`, the last one taking the remainder, docs/format.md 10.3), a SEGMENT chunk and
the segment's own LF and DETAIL 1..N chunks, exactly the v1.0 band payloads of the segment's
coded frames: its own T_s and (format 1.2, docs/format.md 10.9) the next segment's first O_s,
which the decoder cross-fades with the next segment's decode of them (no seam at the boundary;
`crossfade`). Built on codec.coder: each segment is encoded by `codec.coder.encode` as a v1.0 stream
whose LF/DETAIL chunks are copied verbatim (same framing, same CRC); a segment decodes through
`codec.coder.decode` of the v1.0 stream head + its chunks. Encoding and decoding run segment by
segment (memory bounded by one segment; `jobs` > 1 encodes segments in worker processes).

Rate targets per segment: `kg` is applied to every segment with the segment's own KG
normalization; since `||A - E(A)||^2` (per-frame centring) is a sum over frames, segments
that each meet KG <= kg make the whole stream meet it too. `max_error` is per coordinate and
holds segment by segment. `bpvf`: every segment gets the same bpvf (its share of the head
counted), so the whole stream lands near the target, but bits are not moved between segments.

API: `encode` / `encode_to` (to a file, segment by segment), `decode` (optionally a frame range,
decoding only the segments it needs), `iter_decode` (segment by segment), `decode_units` (one
segment from the stream head and its units, docs/format.md 10.7), `crossfade` (joining two
segments' decodes), `plan_decode`, `iter_plan`, `segment_length`, `overlap_length`;
`codec.container.read_stream_info(data).segments` lists segments and units.
"""

from __future__ import annotations

import io
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, BinaryIO, Protocol
from zlib import crc32 as zlib_crc

import numpy as np

from codec.animation import Animation, Faces
from codec.container import (
    CHUNK_HEADER,
    CRC,
    FILE_HEADER,
    SEGMENT_OVERLAP_AT,
    STREAM_HEADER,
    SegmentInfo,
    StreamHeader,
    StreamInfo,
    check_overlap,
    plan_segments,
    read_chunks,
    read_stream_info,
    segment_count,
    segment_range,
    usable_prefix,
    write_chunk,
    write_file_header,
    write_header,
    write_segment,
)
from codec.errors import FormatError
from codec.format import VERSION_MINOR, ChunkType, ConnectivityMethod, SpatialMode
from codec.lifting import effective_levels, parse_scheme

if TYPE_CHECKING:
    from codec.coder import SearchHint

DEFAULT_SEGMENT_FRAMES = 256
"""Nominal segment length (frames) when none is asked for; a multiple of 2^N for N <= 8
(rounded up to a multiple of 2^N otherwise). Measured by benchmarks/bench_segments.py: see
docs/format.md 10.8."""

DEFAULT_OVERLAP_FRAMES = 4
"""Overlap O (frames each segment but the last also codes of the next one, cross-faded by the
decoder, docs/format.md 10.9) when none is asked for, at most S // 16 (0 below S = 16), so that
it costs at most 1/16 of the rate. Measured by benchmarks/bench_segments.py seams: see
docs/format.md 10.8."""

SEGMENT_CHUNK_BYTES = CHUNK_HEADER.size + 16 + CRC.size
"""Framed size of a SEGMENT chunk."""

Progress = Callable[[float], None]


class FrameSource(Protocol):
    """Frames read on demand: `read(start, stop)` gives float32 `(stop - start, V, 3)`."""

    @property
    def frames(self) -> int: ...

    @property
    def vertices(self) -> int: ...

    @property
    def faces(self) -> Faces: ...

    @property
    def fps(self) -> float: ...

    def read(self, start: int, stop: int) -> np.ndarray: ...


@dataclass(frozen=True)
class AnimationSource:
    """A FrameSource over an in-memory Animation."""

    anim: Animation

    @property
    def frames(self) -> int:
        return self.anim.frames

    @property
    def vertices(self) -> int:
        return self.anim.vertices

    @property
    def faces(self) -> Faces:
        return self.anim.faces

    @property
    def fps(self) -> float:
        return float(self.anim.fps)

    def read(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self.anim.positions[start:stop])


def segment_length(frames: int, levels: int, requested: int | None = None) -> int:
    """The nominal segment length S for `frames` frames and `levels` temporal levels.

    requested=None: DEFAULT_SEGMENT_FRAMES rounded up to a multiple of 2^N (N the effective
    levels). A requested S must be >= 1 and, when it splits the animation (S < frames), a
    multiple of 2^N (ValueError otherwise)."""
    n = effective_levels(frames, levels)
    unit = 1 << n
    if requested is None:
        return -(-DEFAULT_SEGMENT_FRAMES // unit) * unit
    if requested < 1:
        raise ValueError(f"segment length must be >= 1 frame, got {requested}")
    if requested < frames and requested % unit:
        raise ValueError(
            f"segment length {requested} must be a multiple of 2^{n} = {unit} frames "
            f"({n} temporal levels), e.g. {-(-requested // unit) * unit}"
        )
    return requested


def overlap_length(frames: int, segment_frames: int, requested: int | None = None) -> int:
    """The overlap O for `frames` frames in segments of `segment_frames` (S): 0 for one
    segment; requested=None: min(DEFAULT_OVERLAP_FRAMES, S // 16). A requested O must lie in
    [0, S) for several segments (ValueError otherwise; any O >= 0 gives 0 for one segment).
    O needs no multiple of 2^N: every segment starts on one, which keeps every level's frames
    on one grid."""
    if requested is not None and requested < 0:
        raise ValueError(f"overlap must be >= 0 frames, got {requested}")
    if frames <= segment_frames:
        return 0
    if requested is None:
        return min(DEFAULT_OVERLAP_FRAMES, segment_frames // 16)
    if requested >= segment_frames or requested > 0xFFFF:
        raise ValueError(
            f"overlap {requested} must be below the segment length {segment_frames} "
            "(and at most 65535)"
        )
    return requested


@dataclass(frozen=True)
class _Job:
    """What a worker needs to encode one segment (picklable)."""

    index: int
    first: int
    positions: np.ndarray  # (T_s + O_s, V, 3): own frames, then the next segment's first O_s
    faces: Faces
    fps: float
    options: dict[str, Any]
    target: str = ""  # the stream's rate target, for error messages
    layered: bool = True  # v1.2: the segment as quality layers (codec/layers.py)
    overlap: int = 0  # O_s


def _scaled_progress(progress: Progress, index: int, count: int) -> Progress:
    """Segment `index` of `count`'s own 0..1 progress as the stream's."""

    def within(f: float) -> None:
        progress((index + min(max(f, 0.0), 1.0)) / count)

    return within


class _SegmentUnreachable(ValueError):
    """Segment `index`'s bpvf share is below its smallest v1.0 stream (`smallest_bytes`)."""

    def __init__(self, index: int, smallest_bytes: int):
        self.index = index
        self.smallest_bytes = smallest_bytes
        super().__init__(f"segment {index}: smallest stream {smallest_bytes} bytes")

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.index, self.smallest_bytes))


Encoded = tuple[int, bool, bytes, "SearchHint | None"]
"""A segment's index, basis flag, SEGMENT + LF + DETAIL chunks and where its bpvf search
ended (None for the other rate targets)."""


def _encode_segment(job: _Job, progress: Progress | None = None) -> Encoded:
    """One segment encoded (see Encoded); `progress`: the coder's 0..1 progress within it.
    The layering and the layered bpvf rounds run with one BLAS thread, as the coder does
    (codec/blas.py): their float results (prefix KGs, error per byte) pick bytes too."""
    from codec.blas import single_threaded_blas

    with single_threaded_blas():
        return _encode_segment_unlimited(job, progress)


def _encode_segment_unlimited(job: _Job, progress: Progress | None) -> Encoded:
    from codec.coder import RateUnreachable, encode_searched

    anim = Animation(positions=job.positions, faces=job.faces, fps=job.fps)
    own = job.positions.shape[0] - job.overlap
    stop = job.first + own
    try:
        data, ended = encode_searched(anim, **job.options, progress=progress)
    except RateUnreachable as exc:  # restated for the whole stream by encode_to
        raise _SegmentUnreachable(job.index, exc.smallest_bytes) from None
    except ValueError as exc:  # e.g. an unreachable rate: say which segment
        raise ValueError(
            f"segment {job.index} (frames {job.first}:{stop}){job.target}: {exc}"
        ) from None
    info = read_stream_info(data)
    h = info.header
    if h.levels != job.options["levels"]:
        raise AssertionError(f"segment {job.index}: coded {h.levels} levels")
    seg = write_chunk(
        ChunkType.SEGMENT, 0, write_segment(job.index, job.first, own, h.basis, job.overlap)
    )
    if job.layered:
        body = _layered_body(data, info, job)
        bpvf = job.options.get("bpvf")
        if bpvf is not None:
            data, info, body, ended = _layered_bpvf(anim, job, bpvf, data, info, body, ended)
            seg = write_chunk(
                ChunkType.SEGMENT,
                0,
                write_segment(job.index, job.first, own, info.header.basis, job.overlap),
            )
            h = info.header
    else:
        body = data[info.chunks[2].offset :]
    return job.index, h.basis, seg + body, ended


LAYERED_BPVF_ROUNDS = 3
"""A layered segment's bpvf search is redone at most this many times, the layers' extra bytes
taken off the v1.0 stream's share each time."""


def _layered_bpvf(
    anim: Animation,
    job: _Job,
    bpvf: float,
    data: bytes,
    info: StreamInfo,
    body: bytes,
    ended: SearchHint | None,
) -> tuple[bytes, StreamInfo, bytes, SearchHint | None]:
    """The layered segment within its bpvf share: the bpvf search is for the v1.0 stream,
    so the layers' extra bytes (docs/format.md 11.8) come off the share and the search runs
    again from where it ended (usually one encode), until the layered size fits."""
    from codec.coder import BPVF_TOLERANCE, encode_searched

    vf = job.positions.shape[0] * job.positions.shape[1]
    limit = bpvf * vf / 8.0 * (1.0 + BPVF_TOLERANCE)

    def layered_size(d: bytes, i: StreamInfo, b: bytes) -> int:
        return len(d) - (len(d) - i.chunks[2].offset) + len(b)  # own head + layers

    tried = [(data, info, body, ended)]
    share = bpvf
    target = bpvf * vf / 8.0
    for _ in range(LAYERED_BPVF_ROUNDS):
        size = layered_size(data, info, body)
        if target * (1.0 - 0.01) <= size <= limit:
            break
        share += 8.0 * (target - size) / vf  # aim at the share itself
        if share <= 0:
            break
        try:
            again, ended = encode_searched(
                anim, **{**job.options, "bpvf": share, "search_hint": ended}
            )
        except ValueError:  # below the smallest stream: keep what fits best
            break
        if again == data:
            # the same stream at another share (e.g. short of it on the finest basis stream,
            # the plain ones far bigger): the next share, moved as much again, finds it too
            break
        data = again
        info = read_stream_info(data)
        body = _layered_body(data, info, job)
        tried.append((data, info, body, ended))
    fits = [t for t in tried if layered_size(*t[:3]) <= limit]
    if fits:
        best = max(fits, key=lambda t: layered_size(*t[:3]))
    else:
        best = min(tried, key=lambda t: layered_size(*t[:3]))
    hint = best[3]
    if hint is not None:  # short: against the share asked, not the reduced one searched
        from codec.coder import BPVF_SHORT

        short = layered_size(*best[:3]) < bpvf * vf / 8.0 * (1.0 - BPVF_SHORT)
        hint = replace(hint, short=short and (hint.short or share == bpvf))
    return best[0], best[1], best[2], hint


def _layered_body(data: bytes, info: StreamInfo, job: _Job) -> bytes:
    """The LAYER chunks of a segment's v1.0 stream `data` (codec/layers.py)."""
    from codec.layers_encoder import layer_segment

    layered = layer_segment(data, job.positions)
    return b"".join(write_chunk(ChunkType.LAYER, j, p) for j, p in enumerate(layered.payloads))


def encode_to(
    source: FrameSource | Animation,
    out: BinaryIO,
    *,
    bpvf: float | None = None,
    kg: float | None = None,
    max_error: float | None = None,
    scheme: str = "4,2",
    levels: int = 4,
    spatial: bool = True,
    effort: str | None = None,
    segment_frames: int | None = None,
    overlap: int | None = None,
    jobs: int = 1,
    progress: Progress | None = None,
    searched: list[SearchHint | None] | None = None,
    reorder: bool = False,
    layers: bool = True,
    keep_face_order: bool = False,
) -> int:
    """Encode `source` as a v1.2 stream (quality layers, docs/format.md 11, and overlapping
    segments, 10.9; layers=False: v1.1, LF and DETAIL chunks, no overlap) written to `out`
    segment by segment; returns its size.

    Rate options as codec.coder.encode (at most one of bpvf, kg, max_error; see the module
    docstring for how they apply per segment). segment_frames: nominal segment length S (None:
    DEFAULT_SEGMENT_FRAMES; one segment when the animation is not longer). overlap: frames O
    of the next segment each segment but the last also codes (None: overlap_length's default;
    0: none, the segments meet edge to edge). jobs: worker
    processes (1: in this process); at most jobs + 1 segments are in flight, so memory stays
    bounded by a few segments whatever the length. bpvf: segment 0 is searched first and
    the others start from where its search ended (codec.coder.SearchHint; the same whatever
    `jobs`). searched: if given, receives per segment, in order, where its bpvf search ended
    (`.short`: the segment's stream is smaller than asked: none up to that size has a
    smaller error). reorder: renumber vertices and faces first (codec/reorder.py; the stream
    keeps the new order, not the input's). keep_face_order: keep the input's face list order
    (ADJACENCY); by default (format 1.3) the vertex order is kept but the faces may decode in
    another order (LABELLED, docs/format.md 7.7, 2-4x smaller connectivity).
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    plan = SegmentPlan(
        source,
        bpvf=bpvf,
        kg=kg,
        max_error=max_error,
        scheme=scheme,
        levels=levels,
        spatial=spatial,
        effort=effort,
        segment_frames=segment_frames,
        overlap=overlap,
        reorder=reorder,
        layers=layers,
        keep_face_order=keep_face_order,
    )
    out.write(plan.head)
    written = len(plan.head)
    done = 0

    def finish(result: Encoded) -> None:
        nonlocal written, done
        out.write(result[2])
        written += len(result[2])
        done += 1
        if result[0] == 0:
            plan.hint = result[3]
        if searched is not None:
            searched.append(result[3])
        if progress is not None:
            progress(done / plan.count)

    with plan.unreachable_restated():
        _run_jobs(plan.segments, plan.job, finish, jobs, progress, first_alone=bpvf is not None)
    return written


class SegmentPlan:
    """The plan of one segmented encode (what `encode_to` does, taken apart so that segments
    can be encoded by separate processes or machines and assembled later, byte for byte the
    same stream): `head` (file header, HEADER, CONNECTIVITY), `count` segments, and
    `encode(index, hint)` giving segment `index`'s SEGMENT + LF/DETAIL or LAYER chunks.

    Options as `encode_to`. With `bpvf`, segments 1.. start their search from where segment
    0's ended (`hint`, set by `encode(0)` or given to `encode(i, hint)`): encode segment 0
    first and pass its hint on (`hint_to_dict` / `hint_from_dict` carry it between
    processes). The stream is `assemble(head, [body 0, body 1, ...])` in segment order.
    """

    def __init__(
        self,
        source: FrameSource | Animation,
        *,
        bpvf: float | None = None,
        kg: float | None = None,
        max_error: float | None = None,
        scheme: str = "4,2",
        levels: int = 4,
        spatial: bool = True,
        effort: str | None = None,
        segment_frames: int | None = None,
        overlap: int | None = None,
        reorder: bool = False,
        layers: bool = True,
        keep_face_order: bool = False,
    ) -> None:
        from codec.assembly import check_levels  # lazily: decoding needs none of the encoder
        from codec.connectivity import encode_connectivity
        from codec.reorder import coded_faces

        if reorder:
            from codec.reorder import reordered

            source = reordered(source)
        src: FrameSource = AnimationSource(source) if isinstance(source, Animation) else source
        t, v = int(src.frames), int(src.vertices)
        if t < 1 or v < 1:
            raise ValueError(f"nothing to encode: {t} frames x {v} vertices")
        check_levels(levels)
        minor = VERSION_MINOR if layers else 1
        n_levels = effective_levels(t, levels)
        s_len = segment_length(t, levels, segment_frames)
        o_len = overlap_length(t, s_len, overlap)
        if o_len and not layers:
            if overlap:
                raise ValueError(f"overlap {overlap} needs format 1.2 (layers=True): 1.1 has none")
            o_len = 0
        faces = src.faces
        header = StreamHeader(
            frames=t,
            vertices=v,
            faces=faces.count,
            corners=int(len(faces.indices)),
            fps=float(src.fps),
            scheme_id=parse_scheme(scheme),
            levels=n_levels,
            spatial=SpatialMode.PARALLELOGRAM if spatial else SpatialMode.NONE,
            version=f"1.{minor}",
            segment_frames=s_len,
        )
        keep = keep_face_order or minor < 3  # LABELLED is format 1.3's
        self.connectivity = encode_connectivity(faces, v, keep_face_order=keep)
        # LABELLED decodes the faces in another order: code the geometry against that order
        faces, src = coded_faces(self.connectivity, faces, src)
        self.head = _head_bytes(header, self.connectivity, minor)
        """File header, HEADER and CONNECTIVITY chunks: the stream's first bytes."""
        self.segments = plan_segments(t, s_len)
        """(first frame, own frame count) per segment."""
        self.count = len(self.segments)
        self.overlap = o_len
        self.bpvf = bpvf
        self.hint: SearchHint | None = None
        """Where segment 0's bpvf search ended (None: not known yet, or not bpvf)."""
        self._src, self._t, self._v, self._faces, self._layers = src, t, v, faces, layers
        options: dict[str, Any] = {
            "kg": kg,
            "max_error": max_error,
            "scheme": scheme,
            "levels": n_levels,
            "spatial": spatial,
        }
        if effort is not None:
            options["effort"] = effort
        self._options = options
        # bpvf: each segment's v1.0 stream counts its own file header, HEADER and
        # CONNECTIVITY; here the segment pays a SEGMENT chunk and its share (by frames) of
        # the one head.
        own_fixed = FILE_HEADER.size + 2 * (CHUNK_HEADER.size + CRC.size)
        # (the v1.0 stream keeps its faces' order: not LABELLED, whose faces it has)
        own_conn = self.connectivity
        if own_conn[0] == ConnectivityMethod.LABELLED:
            own_conn = encode_connectivity(faces, v)
        self._own_fixed = own_fixed + STREAM_HEADER.size + len(own_conn)

    def _seg_options(self, count: int, coded: int, hint: SearchHint | None) -> dict[str, Any]:
        if self.bpvf is None:
            return self._options
        # the segment's share is by its own frames; its v1.0 stream codes `coded` frames
        target = self.bpvf * count * self._v / 8.0 - len(self.head) * count / self._t
        target += self._own_fixed - SEGMENT_CHUNK_BYTES
        floor = self._own_fixed + 64.0
        share = max(target, floor) * 8.0 / (coded * self._v)
        return {**self._options, "bpvf": share, "search_hint": hint}

    def frames(self, index: int) -> tuple[int, int]:
        """The frames segment `index` reads from the source: [first, stop) (its own and the
        overlap)."""
        first, count = self.segments[index]
        return first, first + count + (self.overlap if index < self.count - 1 else 0)

    def job(self, index: int, hint: SearchHint | None = None) -> _Job:
        """What encodes segment `index` (its frames read from the source now)."""
        first, count = self.segments[index]
        stop = self.frames(index)[1]
        coded = stop - first
        v = self._v
        pos = np.asarray(self._src.read(first, stop))
        if pos.shape != (coded, v, 3):
            raise ValueError(
                f"frame source gave {pos.shape} for frames [{first}, {stop}), "
                f"expected {(coded, v, 3)}"
            )
        opts = self._seg_options(count, coded, hint if hint is not None else self.hint)
        bpvf = self.bpvf
        target = "" if bpvf is None else (
            f" of the --bpvf {bpvf:g} stream (its share, head counted, is "
            f"{opts['bpvf']:.4g} bpvf of the segment's own v1.0 stream)"
        )
        return _Job(
            index, first, pos, self._faces, float(self._src.fps), opts, target, self._layers,
            coded - count,
        )  # fmt: skip

    def encode(
        self, index: int, hint: SearchHint | None = None, progress: Progress | None = None
    ) -> tuple[bytes, SearchHint | None]:
        """Segment `index` encoded here: its chunks (SEGMENT first) and where its bpvf search
        ended (None for the other targets). `hint`: segment 0's (default: `self.hint`, which
        `encode(0)` sets). bpvf: raises codec.coder.RateUnreachable for the whole stream
        when the segment's share is below its smallest stream."""
        if not 0 <= index < self.count:
            raise ValueError(f"segment {index} out of range: the stream has {self.count}")
        with self.unreachable_restated():
            _, _, body, ended = _encode_segment(self.job(index, hint), progress)
        if index == 0:
            self.hint = ended
        return body, ended

    @contextmanager
    def unreachable_restated(self) -> Iterator[None]:
        """A segment's unreachable bpvf share restated for the whole stream (what the user
        asked for: each segment's smallest body, SEGMENT chunk + coarsest LF/DETAILs, mostly
        the mean shape, taken as this one's)."""
        from codec.coder import RateUnreachable

        try:
            yield
        except _SegmentUnreachable as exc:
            body = exc.smallest_bytes - self._own_fixed + SEGMENT_CHUNK_BYTES
            smallest = len(self.head) + body * self.count
            assert self.bpvf is not None
            raise RateUnreachable(
                self.bpvf, smallest, self._t * self._v, len(self.connectivity),
                estimated=self.count > 1,
            ) from None  # fmt: skip


def assemble(head: bytes, bodies: Iterable[bytes], out: BinaryIO) -> int:
    """Write the stream of a `SegmentPlan`: `head`, then each segment's chunks in segment
    order (`bodies`: `SegmentPlan.encode(i)[0]` for i = 0, 1, ...); returns its size in
    bytes. Each body's SEGMENT chunk must name the next index (ValueError otherwise)."""
    from codec.container import SEGMENT_PAYLOAD

    out.write(head)
    written = len(head)
    for s, body in enumerate(bodies):
        at = CHUNK_HEADER.size
        kind = CHUNK_HEADER.unpack_from(body)[0] if len(body) >= at else None
        if kind != ChunkType.SEGMENT or len(body) < at + SEGMENT_PAYLOAD.size:
            raise ValueError(f"segment {s}: its chunks do not start with a SEGMENT chunk")
        index = SEGMENT_PAYLOAD.unpack_from(body, at)[0]
        if index != s:
            raise ValueError(f"segment {s}: its SEGMENT chunk names segment {index}")
        out.write(body)
        written += len(body)
    return written


def hint_to_dict(hint: SearchHint | None) -> dict[str, Any] | None:
    """A `SearchHint` as JSON-able values (None stays None)."""
    if hint is None:
        return None
    return {"kg_targets": [float(k) for k in hint.kg_targets], "short": bool(hint.short),
            "basis": bool(hint.basis)}  # fmt: skip


def hint_from_dict(data: dict[str, Any] | None) -> SearchHint | None:
    """The `SearchHint` of `hint_to_dict` (floats round-trip exactly through JSON)."""
    if data is None:
        return None
    from codec.coder import SearchHint

    return SearchHint(tuple(float(k) for k in data["kg_targets"]), bool(data["short"]),
                      bool(data["basis"]))  # fmt: skip


def _run_jobs(
    plan: list[tuple[int, int]],
    job: Callable[[int], _Job],
    finish: Callable[[Encoded], None],
    jobs: int,
    progress: Progress | None,
    first_alone: bool = False,
) -> None:
    """Encode the segments of `plan` in order, here (jobs == 1) or in `jobs` processes;
    first_alone: segment 0 before the others (their jobs depend on its result).

    With processes, this one only reads frames and writes results: every segment (also the
    first) is encoded by a worker, so this process's memory stays that of one job's frames.
    Forked workers inherit the compiled kernels, loaded here once
    (`codec.jit.warm_encoder`) before the first fork instead of once in every worker."""
    if jobs == 1 or len(plan) == 1:
        for s in range(len(plan)):
            within = None if progress is None else _scaled_progress(progress, s, len(plan))
            finish(_encode_segment(job(s), within))
        return
    import multiprocessing as mp

    method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
    if method == "fork":
        from codec.jit import warm_encoder

        warm_encoder()
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context(method)) as pool:
        pending: deque[Future[Encoded]] = deque()
        nxt = 0
        if first_alone:
            finish(pool.submit(_encode_segment, job(0)).result())
            nxt = 1
        while nxt < len(plan) or pending:
            while nxt < len(plan) and len(pending) < jobs + 1:
                pending.append(pool.submit(_encode_segment, job(nxt)))
                nxt += 1
            finish(pending.popleft().result())


def encode(
    anim: Animation | FrameSource,
    *,
    bpvf: float | None = None,
    kg: float | None = None,
    max_error: float | None = None,
    scheme: str = "4,2",
    levels: int = 4,
    spatial: bool = True,
    effort: str | None = None,
    segment_frames: int | None = None,
    overlap: int | None = None,
    jobs: int = 1,
    progress: Progress | None = None,
    searched: list[SearchHint | None] | None = None,
    reorder: bool = False,
    layers: bool = True,
    keep_face_order: bool = False,
) -> bytes:
    """`encode_to` into memory: the v1.2 `.mwv` stream of `anim` (positions `(T, V, 3)`;
    layers=False: v1.1)."""
    buf = io.BytesIO()
    encode_to(
        anim,
        buf,
        bpvf=bpvf,
        kg=kg,
        max_error=max_error,
        scheme=scheme,
        levels=levels,
        spatial=spatial,
        effort=effort,
        segment_frames=segment_frames,
        overlap=overlap,
        jobs=jobs,
        progress=progress,
        searched=searched,
        reorder=reorder,
        layers=layers,
        keep_face_order=keep_face_order,
    )
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# decoding


def is_segmented(data: bytes) -> bool:
    """True when `data` starts with a segmented (v1.1 or later) file header."""
    return len(data) >= FILE_HEADER.size and data[5] >= 1 and data[:4] == b"MWV1"


def _substream(data: bytes, info: StreamInfo, seg: SegmentInfo, k: int) -> tuple[bytes, int]:
    """The v1.0 stream holding segment `seg` (its coded frames, own and overlap) with `k`
    detail levels, and where its first band chunk (the LF) sits in it."""
    h = info.header
    sub = replace(h, frames=seg.coded, basis=seg.basis, segment_frames=None, version="1.0")
    conn = info.chunks[1]
    parts = [
        write_file_header(0),
        write_chunk(ChunkType.HEADER, 0, write_header(sub)),
        data[conn.offset : conn.offset + conn.length],
    ]
    lf_at = sum(len(p) for p in parts)
    for c in seg.chunks[1 : 2 + k]:
        parts.append(data[c.offset : c.offset + c.length])
    return b"".join(parts), lf_at


def _relocated(exc: FormatError, info: StreamInfo, seg: SegmentInfo, lf_at: int) -> FormatError:
    """`exc` raised on a segment's v1.0 sub-stream, with chunk and offset of the real stream."""
    msg = str(exc)
    where = []
    if exc.chunk is not None:
        where.append(f"chunk {exc.chunk}")
    if exc.offset is not None:
        where.append(f"byte offset {exc.offset}")
    suffix = f" ({', '.join(where)})"
    if where and msg.endswith(suffix):
        msg = msg[: -len(suffix)]
    offset = exc.offset
    if offset is not None:
        conn = info.chunks[1]
        conn_at = FILE_HEADER.size + CHUNK_HEADER.size + STREAM_HEADER.size + CRC.size
        if offset >= lf_at:
            offset = offset - lf_at + seg.chunks[1].offset
        elif offset >= conn_at:
            offset = offset - conn_at + conn.offset
        else:
            offset = seg.chunks[0].offset
    chunk = f"{exc.chunk or 'band'} of segment {seg.index}"
    return FormatError(msg, chunk=chunk, offset=offset)


def own_frames(seg: SegmentInfo, step: int) -> int:
    """Output frames of segment `seg`'s own frames at `step` original frames per output frame
    (1: full rate): ceil(T_s / step); its overlap adds ceil(O_s / step) more decoded frames
    (T_s is a multiple of step for every segment but the last, which has no overlap)."""
    return -(-seg.frames // step)


def decode_segment(
    data: bytes,
    info: StreamInfo,
    seg: SegmentInfo,
    *,
    levels: int,
    full_rate: bool,
    layers: int | None = None,
    overlap: bool = False,
) -> Animation:
    """Segment `seg` of the stream `data` (read by read_stream_info into `info`) with
    `levels` detail levels, as the segment alone decodes it (not cross-faded with the previous
    segment): its own frames, `(T_s, V, 3)` with full_rate, else ceil(T_s / 2^(N - levels))
    frames at fps / 2^(N - levels); overlap=True: followed by its decode of the next segment's
    first O_s frames (ceil(O_s / 2^(N - levels)) without full_rate; docs/format.md 10.9).
    v1.2: from its first `layers` layers (None: all present, docs/format.md 11.6)."""
    if seg.layered:
        anim = _decode_layered(info, seg, levels=levels, full_rate=full_rate, layers=layers)
    else:
        anim = _decode_bands(data, info, seg, levels=levels, full_rate=full_rate)
    if overlap or not seg.overlap:
        return anim
    step = 1 if full_rate else 1 << (info.header.levels - levels)
    return replace(anim, positions=anim.positions[: own_frames(seg, step)])


def _decode_bands(
    data: bytes, info: StreamInfo, seg: SegmentInfo, *, levels: int, full_rate: bool
) -> Animation:
    """A v1.0 / v1.1 segment (LF and DETAIL chunks) with `levels` details: all its coded
    frames."""
    from codec.coder import decode

    if seg.details < levels:
        raise FormatError(
            f"segment {seg.index} holds {max(seg.details, 0)} detail levels, {levels} asked for",
            chunk=f"DETAIL {seg.details + 1} of segment {seg.index}",
            offset=seg.chunks[-1].offset + seg.chunks[-1].length,
        )
    if not info.header.segmented:  # v1.0: the stream itself, cut after `levels` details
        end = seg.chunks[levels]
        return decode(data[: end.offset + end.length], levels=levels, full_rate=full_rate)
    sub, lf_at = _substream(data, info, seg, levels)
    try:
        return decode(sub, levels=levels, full_rate=full_rate)
    except FormatError as exc:
        raise _relocated(exc, info, seg, lf_at) from None


def crossfade(tail: np.ndarray, head: np.ndarray, overlap: int, step: int) -> np.ndarray:
    """The cross-faded frames of a boundary (docs/format.md 10.9): `tail` is segment s's decode
    of the next segment's first `overlap` (O_s) frames, `head` segment s+1's decode of the same
    frames (float32 `(n, V, 3)`, n = ceil(O_s / step), frame j standing at original frame
    first_{s+1} + j * step). Frame j is `(1 - w) * tail + w * head` with
    `w = (j * step + 1) / (O_s + 1)`, in float64, rounded to float32."""
    n = len(tail)
    if head.shape != tail.shape or n != -(-overlap // step):
        raise ValueError(
            f"crossfade of {tail.shape} and {head.shape} frames, overlap {overlap} at step {step}"
        )
    w = ((np.arange(n) * step + 1) / (overlap + 1))[:, None, None]
    out = (1.0 - w) * tail.astype(np.float64) + w * head.astype(np.float64)
    return out.astype(np.float32)


def _decode_layered(
    info: StreamInfo, seg: SegmentInfo, *, levels: int, full_rate: bool, layers: int | None
) -> Animation:
    """A v1.2 segment from its layers (codec/layers.py): all its coded frames (own and
    overlap, docs/format.md 10.9)."""
    from codec.decoder import mesh_of
    from codec.layers_decoder import SegmentDecoder

    h = info.header
    conn = info.chunks[1]
    faces, st = mesh_of(
        conn.payload, h.vertices, h.faces, h.corners, h.spatial == SpatialMode.PARALLELOGRAM
    )
    sub = replace(h, frames=seg.coded, basis=seg.basis, segment_frames=None, version="1.0")
    dec = SegmentDecoder(st, sub, f"segment {seg.index}")
    use = len(seg.units) if layers is None else min(layers, len(seg.units))
    for j, c in enumerate(seg.chunks[1 : 1 + use]):
        dec.add(c.payload, c.offset + CHUNK_HEADER.size, j)
    positions = dec.positions(levels, full_rate)
    fps = h.fps if full_rate else h.fps / (1 << (h.levels - levels))
    return Animation(positions=positions, faces=faces, fps=fps)


def decode_units(
    head: bytes,
    units: list[bytes],
    *,
    levels: int | None = None,
    full_rate: bool = False,
    overlap: bool = False,
) -> Animation:
    """Decode one segment from the stream head (bytes [0, end of CONNECTIVITY)) and its units
    `(s, 0), (s, 1), ...` (docs/format.md 10.7), e.g. as fetched one by one by a client.
    The SEGMENT chunk is checked against the segmentation for its own index. The result is
    the segment alone (its own frames, the first O_{s-1} not cross-faded with the previous
    segment); overlap=True: followed by its decode of the next segment's first O_s frames,
    for `crossfade` with the next segment (docs/format.md 10.9)."""
    info = read_stream_info(head)
    if len(info.chunks) != 2 or not info.header.segmented:
        raise FormatError(
            "the head must be a segmented file header, HEADER and CONNECTIVITY chunk and "
            "nothing else",
            chunk="head",
            offset=len(head),
        )
    if not units:
        raise FormatError("no units given: unit (s, 0) is needed", chunk="SEGMENT", offset=0)
    body = b"".join(units)
    minor = head[5]
    first = read_chunks(write_file_header(minor) + body[:SEGMENT_CHUNK_BYTES])[0]
    if first.type != ChunkType.SEGMENT or len(first.payload) != 16:
        raise FormatError(
            "unit (s, 0) must start with a SEGMENT chunk", chunk="SEGMENT", offset=len(head)
        )
    index = int.from_bytes(first.payload[:4], "little")
    # checked as the only segment of a stream of its coded frames (index and first frame 0,
    # overlap 0, CRC redone after the CRC of the real chunk was checked above); its real index,
    # first frame, count and overlap are checked against the header's segmentation below
    h = info.header
    assert h.segment_frames is not None
    rng = segment_range(h.frames, h.segment_frames, index)
    if rng is None:
        n = segment_count(h.frames, h.segment_frames)
        raise FormatError(
            f"segment {index} beyond the {n} segments", chunk="SEGMENT", offset=len(head)
        )
    want_first, want_count = rng
    at = 8 + SEGMENT_OVERLAP_AT  # the overlap field in `body`
    extra = int.from_bytes(body[at : at + 2], "little")
    try:
        check_overlap(
            extra, index, segment_count(h.frames, h.segment_frames), h, minor, len(head) + at
        )
    except FormatError as exc:
        msg = str(exc).rsplit(" (chunk", 1)[0]
        raise FormatError(msg, chunk=exc.chunk, offset=exc.offset) from None
    coded = want_count + extra
    solo = replace(h, frames=coded, segment_frames=coded)
    fake_head = _head_bytes(solo, info.chunks[1].payload, minor)
    rebased = bytearray(body)
    got_count = int.from_bytes(body[16:20], "little")
    rebased[8:20] = b"".join(x.to_bytes(4, "little") for x in (0, 0, got_count + extra))
    rebased[at : at + 2] = bytes(2)
    rebased[24:28] = zlib_crc(bytes(rebased[:24])).to_bytes(4, "little")
    sub = fake_head + bytes(rebased)
    shift = len(head) - len(fake_head)
    try:
        sub_info = read_stream_info(sub)
        seg0 = sub_info.segments[0]
        got = (int.from_bytes(body[12:16], "little"), got_count)
        if got != rng:
            raise FormatError(
                f"segment {index} covers frames [{got[0]}, {got[0] + got[1]}), the header's "
                f"segmentation gives [{want_first}, {want_first + want_count})",
                chunk=f"SEGMENT {index}",
                offset=len(fake_head) + 12,
            )
        if seg0.layered and levels is None:  # v1.2: every frame (docs/format.md 11.6)
            k, full_rate = h.levels, True
        else:
            k = seg0.details if levels is None else levels
        anim = decode_segment(sub, sub_info, seg0, levels=k, full_rate=full_rate)
    except FormatError as exc:
        off = None if exc.offset is None else exc.offset + shift
        msg = str(exc).rsplit(" (chunk", 1)[0]
        raise FormatError(f"{msg} (in segment {index})", chunk=exc.chunk, offset=off) from None
    if overlap or not extra:
        return anim
    step = 1 if full_rate else 1 << (h.levels - k)
    return replace(anim, positions=anim.positions[: -(-want_count // step)])


def _head_bytes(header: StreamHeader, connectivity: bytes, minor: int = VERSION_MINOR) -> bytes:
    return b"".join(
        [
            write_file_header(minor),
            write_chunk(ChunkType.HEADER, 0, write_header(header)),
            write_chunk(ChunkType.CONNECTIVITY, 0, connectivity),
        ]
    )


@dataclass(frozen=True)
class DecodePlan:
    """Which segments a decode needs and what it yields.

    level: detail levels applied (the common level, also at full rate; `seg_levels` per
    segment, today all equal to it); step: original frames per output frame (1 at full rate);
    segments: the segments to decode, in order (with overlap, docs/format.md 10.9, the one
    before the first asked-for frame's segment too when that frame is cross-faded: its keep
    slice is empty); keep: per segment, the slice of its own output frames that falls in the
    asked frame range."""

    info: StreamInfo
    level: int
    step: int
    full_rate: bool
    segments: list[SegmentInfo]
    keep: list[slice]
    seg_levels: list[int]
    layers: int | None = None  # v1.2: at most this many layers of every segment

    @property
    def frames(self) -> int:
        return sum(len(range(*k.indices(1 << 62))) for k in self.keep)

    @property
    def fps(self) -> float:
        return self.info.header.fps / self.step


def plan_decode(
    data: bytes,
    *,
    levels: int | None = None,
    full_rate: bool = False,
    frames: tuple[int, int] | None = None,
    info: StreamInfo | None = None,
    layers: int | None = None,
) -> DecodePlan:
    """Choose the segments and level for decoding original frames `frames = (A, B)` (B
    exclusive; None: every frame the stream holds). Without full_rate the output holds the
    level's frames standing at original frames in [A, B). Raises ValueError for a range
    outside the animation and FormatError when the stream (a prefix) lacks a needed chunk."""
    info = read_stream_info(data) if info is None else info
    h = info.header
    present = [s for s in info.segments if s.details >= 0]
    if not info.segments or info.segments[-1].details < 0:
        last = max(len(info.segments) - 1, 0)
        raise FormatError(
            f"stream prefix ends before segment {last}'s "
            + ("LF chunk" if h.version in ("1.0", "1.1") else "LAYER 0")
            + " (a prefix must end on a unit boundary)",
            chunk=f"LF of segment {last}",
            offset=len(data),
        )
    if frames is None:
        lo, hi = 0, present[-1].stop
    else:
        lo, hi = frames
        if not 0 <= lo < hi <= h.frames:
            raise ValueError(
                f"frames {lo}:{hi} lie outside the animation's frames 0:{h.frames} "
                "(A:B with 0 <= A < B <= frames)"
            )
    needed = [s for s in info.segments if s.first < hi and s.stop > lo]
    if not needed or needed[-1].stop < hi or needed[-1].details < 0:
        have = present[-1].stop
        raise FormatError(
            f"frames {lo}:{hi} asked for, this stream (prefix) holds frames 0:{have}",
            chunk=f"SEGMENT {len(present)}",
            offset=len(data),
        )
    if layers is not None and layers < 1:
        raise ValueError(f"layers must be >= 1, got {layers}")
    # a first frame among the cross-faded ones needs the previous segment's decode of them
    before = info.segments[needed[0].index - 1] if needed[0].index > 0 else None
    if before is not None and lo < needed[0].first + before.overlap:
        needed.insert(0, before)
    else:
        before = None
    layered = any(s.layered for s in needed)
    available = min(available_levels(s, layers, h.levels) for s in needed)
    k = available if levels is None else levels
    if layered and levels is None:  # v1.2: every prefix decodes to every frame (11.6)
        full_rate, k = True, h.levels
    if not 0 <= k <= h.levels:
        raise ValueError(f"levels must lie in [0, {h.levels}], got {k}")
    if k > available and not (layered and levels is None):
        worst = min(needed, key=lambda s: available_levels(s, layers, h.levels))
        raise FormatError(
            f"{k} detail levels asked for, segment {worst.index} holds {available}",
            chunk=f"DETAIL {available + 1} of segment {worst.index}",
            offset=worst.chunks[-1].offset + worst.chunks[-1].length,
        )
    step = 1 if full_rate else 1 << (h.levels - k)
    keep = []
    for s in needed:
        if s is before:
            keep.append(slice(0, 0))
            continue
        a = max(lo, s.first) - s.first
        b = min(hi, s.stop) - s.first
        keep.append(slice(-(-a // step), -(-b // step)))
    seg_levels = [k] * len(needed)  # docs/format.md 10.6: the common level, also at full rate
    return DecodePlan(info, k, step, full_rate, needed, keep, seg_levels, layers)


def available_levels(seg: SegmentInfo, layers: int | None, levels: int) -> int:
    """Detail levels segment `seg` can be decoded at: v1.0/v1.1 its details present; v1.2
    all of them for a basis segment (every layer carries every subband), else its BAND layers
    used (at most `layers`) minus the LF's."""
    if not seg.layered:
        return seg.details
    if seg.basis:
        return levels if seg.units else -1
    return (len(seg.units) if layers is None else min(layers, len(seg.units))) - 1


class Joiner:
    """Joins segments decoded one at a time, in order, each followed by its decode of the next
    segment's first O_s frames (`decode_segment` / `decode_units` with overlap=True), into the
    stream's frames (docs/format.md 10.9): a segment's first frames are cross-faded with the
    previous segment's decode of them when that segment was joined just before; between calls
    it holds that segment's overlap frames. `step`: original frames per decoded frame (1 at
    full rate, 2^(N - k) at k details)."""

    def __init__(self, step: int) -> None:
        self.step = step
        self._tail: np.ndarray | None = None
        self._tail_of = -1
        self._overlap = 0

    def join(
        self, index: int, coded: np.ndarray, frames: int, overlap: int, hold: bool = True
    ) -> np.ndarray:
        """Segment `index`'s own output frames, float32 `(ceil(frames / step), V, 3)`, from its
        decode `coded` (own frames, then ceil(overlap / step) more; its first frames are
        cross-faded in place when it is writable); frames: T_s; overlap: O_s (its SEGMENT
        chunk's field). hold=False: a preview (e.g. a segment's first layers): the overlap
        frames held stay the previous segment's."""
        own = -(-frames // self.step)
        if len(coded) != own + -(-overlap // self.step):
            raise ValueError(
                f"segment {index}: {len(coded)} decoded frames, expected {own} own and "
                f"{overlap} overlap frames at step {self.step}"
            )
        out = coded[:own]
        if self._tail is not None and self._tail_of == index - 1:
            n = len(self._tail)
            if not out.flags.writeable:  # a decode's own array is written in place
                out = np.array(out, copy=True)
            out[:n] = crossfade(self._tail, out[:n], self._overlap, self.step)
        if hold:
            self._tail = np.array(coded[own:], copy=True) if overlap else None
            self._tail_of, self._overlap = index, overlap
        return out


def iter_plan(data: bytes, plan: DecodePlan) -> Iterator[Animation]:
    """Decode `plan`'s segments in order, each as it yields to the output: its kept own frames
    (plan.keep), those after a boundary cross-faded with the previous segment's decode of them
    (Joiner; memory holds one segment and the previous one's overlap frames)."""
    joiner = Joiner(plan.step)
    for seg, keep, k in zip(plan.segments, plan.keep, plan.seg_levels, strict=True):
        anim = decode_segment(
            data, plan.info, seg, levels=k, full_rate=plan.full_rate, layers=plan.layers,
            overlap=True,
        )
        own = joiner.join(seg.index, anim.positions, seg.frames, seg.overlap)
        yield replace(anim, positions=own[keep], fps=plan.fps)


def iter_decode(
    data: bytes,
    *,
    levels: int | None = None,
    full_rate: bool = False,
    frames: tuple[int, int] | None = None,
    layers: int | None = None,
    partial: bool = False,
) -> Iterator[np.ndarray]:
    """Decode segment by segment (see plan_decode, iter_plan): yields float32 `(n_s, V, 3)`
    positions, in order (none for a segment decoded only for its overlap); memory holds one
    segment at a time."""
    if partial:
        data = data[: usable_prefix(data)]
    plan = plan_decode(data, levels=levels, full_rate=full_rate, frames=frames, layers=layers)
    for anim in iter_plan(data, plan):
        if len(anim.positions):
            yield anim.positions


def decode(
    data: bytes,
    *,
    levels: int | None = None,
    full_rate: bool = False,
    frames: tuple[int, int] | None = None,
    layers: int | None = None,
    partial: bool = False,
) -> Animation:
    """Decode a v1.0, v1.1 or v1.2 stream or a chunk-aligned prefix of one
    (codec.coder.decode's contract), optionally only original frames `frames = (A, B)` (only
    the segments they need are decoded; cross-faded at the boundaries, docs/format.md 10.9).
    v1.2 (docs/format.md 11.6): every frame at full rate unless `levels` asks for a lower rate;
    `layers`: at most this many layers of every segment. partial=True: `data` may end
    anywhere (a download in progress): it is decoded up to its last complete layer (or chunk,
    before v1.2)."""
    if partial:
        data = data[: usable_prefix(data)]
    plan = plan_decode(data, levels=levels, full_rate=full_rate, frames=frames, layers=layers)
    h = plan.info.header
    out = np.empty((plan.frames, h.vertices, 3), dtype=np.float32)
    pos = 0
    faces = None
    for anim in iter_plan(data, plan):
        part = anim.positions
        out[pos : pos + len(part)] = part
        pos += len(part)
        faces = anim.faces
    assert faces is not None and pos == len(out)
    return Animation(positions=out, faces=faces, fps=plan.fps)


def default_jobs() -> int:
    """Worker processes for `--jobs` by default: the usable cores."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


__all__ = [
    "DEFAULT_SEGMENT_FRAMES",
    "AnimationSource",
    "DecodePlan",
    "FrameSource",
    "Joiner",
    "DEFAULT_OVERLAP_FRAMES",
    "SegmentPlan",
    "assemble",
    "crossfade",
    "decode",
    "decode_segment",
    "decode_units",
    "default_jobs",
    "encode",
    "encode_to",
    "hint_from_dict",
    "hint_to_dict",
    "is_segmented",
    "iter_decode",
    "iter_plan",
    "overlap_length",
    "own_frames",
    "plan_decode",
    "segment_length",
    "usable_prefix",
]
