"""A small synchronous HTTP client for the meshwave service (httpx).

    from service.client import Client
    with Client("http://127.0.0.1:8000", api_key="...") as c:
        up = c.upload(sorted(Path("frames").glob("*.obj")), kg=0.5)
        c.wait(up.id, timeout=300)
        data = c.fetch_progressive(up.id, lambda k, anim: print(k, anim.frames))

Every failed request raises `ClientError` carrying the server's problem+json `detail`; transport
failures (refused connection, timeouts) are wrapped in `ClientError` too (status 0).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any
from urllib.parse import quote

import httpx

from codec.errors import MeshwaveError

if TYPE_CHECKING:
    from codec.animation import Animation

#: Called with (bytes sent so far, total bytes) while an upload streams.
UploadProgress = Callable[[int, int], None]
#: Called with the job's progress in 0..1 while waiting.
JobProgress = Callable[[float], None]
#: Called with (level index, animation decoded from levels 0..k) as each level arrives.
LevelCallback = Callable[[int, "Animation"], None]
#: Called with (segment index, its frames in the asked range) as each segment is decoded.
SegmentCallback = Callable[[int, "Animation"], None]
#: Called with (segment index, layer j, its frames in the asked range decoded from layers
#: 0..j) as each quality layer (format 1.2) of a segment lands.
LayerCallback = Callable[[int, int, "Animation"], None]

DEFAULT_TIMEOUT = httpx.Timeout(30.0, connect=5.0)


class ClientError(MeshwaveError):
    """A request to the service failed; `detail` is the problem+json detail (or a summary)."""

    def __init__(
        self, status: int, detail: str, *, title: str | None = None, body: Any = None
    ) -> None:
        self.status = status
        self.detail = detail
        self.title = title
        self.body = body
        prefix = f"HTTP {status}" if status else "connection failed"
        super().__init__(f"{prefix}: {detail}")


@dataclass(frozen=True)
class UploadResult:
    """What `POST /v1/animations` answered (202)."""

    id: str
    status_url: str
    read_token: str | None = None
    raw: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LevelTiming:
    """One level of a progressive fetch: sizes, decoded frames and times since the start;
    for a format 1.2 stream (its levels are segment 0's quality layers) also the KG percent
    the encoder recorded for the prefix 0..level."""

    level: int
    bytes: int
    frames: int
    received_s: float
    decoded_s: float
    kg: float | None = None


@dataclass(frozen=True)
class LayerTiming:
    """One quality layer (format 1.2) of a layer-by-layer fetch: which, its kind, the KG
    percent recorded for the segment's layers 0..layer, its bytes and the cumulative bytes
    (head + the segment's units 0..layer), frames decoded, times since the start (s)."""

    segment: int
    layer: int
    kind: str
    kg: float | None
    bytes: int
    prefix_bytes: int
    frames: int
    received_s: float
    decoded_s: float


@dataclass(frozen=True)
class SegmentTiming:
    """One segment of a segment-by-segment fetch: its index, the original frames it covers,
    the frames kept (in the asked range), bytes fetched and times since the start."""

    segment: int
    first: int
    frames: int
    kept: int
    bytes: int
    received_s: float
    decoded_s: float


@dataclass(frozen=True)
class SegmentPlan:
    """What `fetch_segments` fetches: the manifest, the segments overlapping the frame range
    `frames` (original frames [A, B)), the detail level (units 0..level of every segment)
    and the output frame step. `layered` (format 1.2): the units are quality layers, every
    prefix decodes every frame (step 1); `layers`: at most this many of every segment."""

    manifest: dict[str, Any]
    segments: list[dict[str, Any]]
    level: int
    step: int
    frames: tuple[int, int]
    layered: bool = False
    layers: int | None = None

    def units(self, seg: dict[str, Any]) -> list[dict[str, Any]]:
        """The units of `seg` this plan fetches, in order."""
        units: list[dict[str, Any]] = seg["units"]
        if self.layered:
            return units if self.layers is None else units[: self.layers]
        return units[: self.level + 1]

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"]) / self.step

    @property
    def output_frames(self) -> int:
        """Frames the fetch yields in total."""
        a, b = self.frames
        return sum(len(range(*_keep(sg, a, b, self.step).indices(1 << 62))) for sg in self.segments)


def _keep(seg: dict[str, Any], a: int, b: int, step: int) -> slice:
    """The slice of segment `seg`'s decoded frames (one per `step` original frames) that
    stand at original frames in [a, b)."""
    first = int(seg["first"])
    lo = max(a, first) - first
    hi = min(b, first + int(seg["frames"])) - first
    return slice(-(-lo // step), -(-hi // step))


class _CountingReader:
    """A binary file wrapper that reports how many bytes httpx has read from it so far."""

    def __init__(self, fh: IO[bytes], on_read: Callable[[int], None]) -> None:
        self._fh = fh
        self._on_read = on_read
        self.name = getattr(fh, "name", "upload")

    def read(self, n: int = -1) -> bytes:
        chunk = self._fh.read(n)
        if chunk:
            self._on_read(len(chunk))
        return chunk

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        return self._fh.seek(offset, whence)

    def tell(self) -> int:
        return self._fh.tell()

    def fileno(self) -> int:
        return self._fh.fileno()

    def close(self) -> None:
        self._fh.close()


def _problem(resp: httpx.Response) -> ClientError:
    """A ClientError from an error response (problem+json when the server sent it)."""
    body: Any = None
    detail = resp.reason_phrase or "request failed"
    title = None
    try:
        body = resp.json()
    except ValueError:
        text = resp.text.strip()
        if text:
            detail = text[:500]
    if isinstance(body, dict):
        title = body.get("title")
        raw = body.get("detail", title or detail)
        # FastAPI validation errors put a list in `detail`.
        detail = raw if isinstance(raw, str) else str(raw)
    return ClientError(resp.status_code, detail, title=title, body=body)


class Client:
    """Client of one meshwave server (`base_url` like `http://127.0.0.1:8000`)."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        *,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        headers = {"User-Agent": "meshwave-client/0.1"}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = httpx.Client(  # redirects: presigned object-store URLs (BLOB_REDIRECT);
            # httpx drops the Authorization header when a redirect leaves the server's origin
            base_url=self.base_url,
            headers=headers,
            timeout=timeout,
            transport=transport,
            follow_redirects=True,
        )

    # -- plumbing -------------------------------------------------------------------------

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @staticmethod
    def _path(animation_id: str, *rest: str) -> str:
        return "/".join(["/v1/animations", quote(animation_id, safe=""), *rest])

    @staticmethod
    def _read_params(token: str | None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Query parameters of a read request (the read token travels as `token`)."""
        params = dict(extra or {})
        if token:
            params["token"] = token
        return params

    def _request(self, method: str, url: str, **kw: Any) -> httpx.Response:
        try:
            resp = self._http.request(method, url, **kw)
        except httpx.TransportError as exc:
            raise ClientError(0, f"{method} {self.base_url}{url}: {exc}") from exc
        if resp.status_code >= 400:
            raise _problem(resp)
        return resp

    def _json(self, method: str, url: str, **kw: Any) -> Any:
        resp = self._request(method, url, **kw)
        try:
            return resp.json()
        except ValueError as exc:
            raise ClientError(resp.status_code, f"{url}: the server sent invalid JSON") from exc

    # -- API ------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """`GET /healthz`."""
        out: dict[str, Any] = self._json("GET", "/healthz")
        return out

    def upload(
        self,
        paths: Sequence[str | os.PathLike[str]],
        *,
        bpvf: float | None = None,
        kg: float | None = None,
        scheme: str | None = None,
        levels: int | None = None,
        public: bool = False,
        mesh: str | os.PathLike[str] | None = None,
        progress: UploadProgress | None = None,
        segment_frames: int | None = None,
    ) -> UploadResult:
        """Upload animation frames (one `file` part per path, in order), streamed from disk.

        Returns once the server has queued the encode job (202); see `wait`.
        """
        if not paths:
            raise ValueError("upload: no files given")
        if bpvf is not None and kg is not None:
            raise ValueError("upload: give --bpvf or --kg, not both")
        all_paths = [Path(p) for p in paths] + ([Path(mesh)] if mesh is not None else [])
        total = sum(p.stat().st_size for p in all_paths)  # raises a clean OSError if missing
        sent = 0

        def on_read(n: int) -> None:
            nonlocal sent
            sent = min(total, sent + n)
            if progress is not None:
                progress(sent, total)

        data: dict[str, str] = {}
        if bpvf is not None:
            data["bpvf"] = repr(float(bpvf))
        if kg is not None:
            data["kg"] = repr(float(kg))
        if scheme is not None:
            data["scheme"] = scheme
        if levels is not None:
            data["levels"] = str(int(levels))
        if public:
            data["public"] = "true"
        if segment_frames is not None:
            data["segment_frames"] = str(int(segment_frames))

        handles: list[IO[bytes]] = []
        try:
            files: list[tuple[str, tuple[str, Any, str]]] = []
            for p in paths:
                fh: IO[bytes] = open(p, "rb")  # noqa: SIM115 - closed below
                handles.append(fh)
                files.append(("file", (Path(p).name, _CountingReader(fh, on_read), _ctype(p))))
            if mesh is not None:
                fh = open(mesh, "rb")  # noqa: SIM115
                handles.append(fh)
                files.append(
                    ("mesh", (Path(mesh).name, _CountingReader(fh, on_read), _ctype(mesh)))
                )
            body = self._json("POST", "/v1/animations", data=data, files=files)
        finally:
            for fh in handles:
                fh.close()
        if progress is not None:
            progress(total, total)
        if not isinstance(body, dict) or "id" not in body:
            raise ClientError(202, f"unexpected upload answer: {body!r}", body=body)
        return UploadResult(
            id=str(body["id"]),
            status_url=str(body.get("status_url", self._path(str(body["id"])))),
            read_token=body.get("read_token"),
            raw=body,
        )

    def status(self, animation_id: str, *, token: str | None = None) -> dict[str, Any]:
        """`GET /v1/animations/{id}`: status, progress, error and (when done) the stream facts."""
        out: dict[str, Any] = self._json(
            "GET", self._path(animation_id), params=self._read_params(token)
        )
        return out

    def wait(
        self,
        animation_id: str,
        *,
        timeout: float = 600.0,
        progress: JobProgress | None = None,
        interval: float = 0.1,
        token: str | None = None,
    ) -> dict[str, Any]:
        """Poll the status until the job is done; raise ClientError if it failed or timed out."""
        deadline = time.monotonic() + timeout
        delay = interval
        while True:
            st = self.status(animation_id, token=token)
            state = st.get("status")
            if progress is not None and isinstance(st.get("progress"), int | float):
                progress(float(st["progress"]))
            if state == "done":
                if progress is not None:
                    progress(1.0)
                return st
            if state == "failed":
                raise ClientError(
                    422, f"encode job {animation_id} failed: {st.get('error')}", body=st
                )
            if time.monotonic() + delay > deadline:
                raise ClientError(
                    408, f"encode job {animation_id} still {state} after {timeout:g} s", body=st
                )
            time.sleep(delay)
            delay = min(1.0, delay * 1.5)

    def manifest(self, animation_id: str, *, token: str | None = None) -> dict[str, Any]:
        """`GET /v1/animations/{id}/manifest`: fps, frames and the levels' byte ranges."""
        out: dict[str, Any] = self._json(
            "GET", self._path(animation_id, "manifest"), params=self._read_params(token)
        )
        return out

    def fetch_level(self, animation_id: str, k: int, *, token: str | None = None) -> bytes:
        """The bytes of level `k` (level 0 = header + connectivity + LF frames)."""
        resp = self._request(
            "GET", self._path(animation_id, "levels", str(int(k))), params=self._read_params(token)
        )
        return resp.content

    def fetch_progressive(
        self,
        animation_id: str,
        on_level: LevelCallback | None = None,
        *,
        levels: int | None = None,
        token: str | None = None,
        timings: list[LevelTiming] | None = None,
    ) -> bytes:
        """Fetch level after level, decode each prefix as it completes, call `on_level(k, anim)`.

        Level 0 is requested at once, alongside the manifest (its URL needs no manifest), and
        level k + 1 downloads while level k decodes. `levels` stops after that level (default:
        all). Returns the bytes fetched (a valid stream prefix). If `timings` is a list, one
        LevelTiming per level is appended (times from the first request). A format 1.2
        stream's levels are segment 0's quality layers: each prefix decodes to every frame
        and the timings carry the KG recorded for it (see also `fetch_segments(on_layer=)`).
        """
        from codec.coder import decode

        t0 = time.perf_counter()
        buf = bytearray()
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="meshwave-fetch") as pool:
            man_f = pool.submit(self.manifest, animation_id, token=token)
            next_f = pool.submit(self.fetch_level, animation_id, 0, token=token)
            try:
                man = man_f.result()
                table = _levels(man)
                kgs = _layer_kgs(man)
                last = len(table) - 1 if levels is None else min(int(levels), len(table) - 1)
                for k in range(last + 1):
                    chunk = next_f.result()
                    t_recv = time.perf_counter() - t0
                    lev = table[k]
                    if len(chunk) != lev["length"] or len(buf) != lev["offset"]:
                        raise ClientError(
                            200,
                            f"level {k}: got {len(chunk)} bytes at offset {len(buf)}, manifest "
                            f"says {lev['length']} at {lev['offset']}",
                        )
                    buf += chunk
                    if k < last:  # download the next level while this one decodes
                        next_f = pool.submit(self.fetch_level, animation_id, k + 1, token=token)
                    # 1.2: the levels are layers, every prefix decodes every frame
                    anim = decode(bytes(buf)) if kgs else decode(bytes(buf), levels=k)
                    if timings is not None:
                        timings.append(
                            LevelTiming(
                                k,
                                len(chunk),
                                anim.frames,
                                t_recv,
                                time.perf_counter() - t0,
                                kgs[k] if kgs else None,
                            )
                        )
                    if on_level is not None:
                        on_level(k, anim)
            finally:
                next_f.cancel()
        return bytes(buf)

    def fetch_head(self, animation_id: str, *, token: str | None = None) -> bytes:
        """The stream head (file header, HEADER, CONNECTIVITY) of a segmented stream."""
        return self._request(
            "GET", self._path(animation_id, "head"), params=self._read_params(token)
        ).content

    def fetch_unit(
        self, animation_id: str, segment: int, level: int, *, token: str | None = None
    ) -> bytes:
        """The bytes of unit (segment, level): level 0 = SEGMENT + LF, k = DETAIL k."""
        path = self._path(animation_id, "segments", str(int(segment)), "units", str(int(level)))
        return self._request("GET", path, params=self._read_params(token)).content

    def plan_segments(
        self,
        animation_id: str,
        *,
        frames: tuple[int, int] | None = None,
        levels: int | None = None,
        token: str | None = None,
        manifest: dict[str, Any] | None = None,
        layers: int | None = None,
    ) -> SegmentPlan:
        """Which segments cover original frames `frames = (A, B)` (B exclusive; None: all)
        and at which level (`levels` details, default all). A format 1.2 stream: `layers`
        (at most this many quality layers of every segment, default all; every prefix
        decodes every frame), `levels` is refused. ValueError for a range outside the
        animation or a level it does not have; ClientError when the manifest has no
        segments (an animation encoded before format 1.1)."""
        man = self.manifest(animation_id, token=token) if manifest is None else manifest
        segs = man.get("segments")
        if not isinstance(segs, list) or not segs:
            raise ClientError(
                200, f"animation {animation_id} has no segment table (encoded before format 1.1)"
            )
        total = int(man["frames"])
        a, b = (0, total) if frames is None else (int(frames[0]), int(frames[1]))
        if not 0 <= a < b <= total:
            raise ValueError(
                f"frames {a}:{b} lie outside the animation's frames 0:{total} "
                "(A:B with 0 <= A < B <= frames)"
            )
        needed = [
            sg for sg in segs if int(sg["first"]) < b and int(sg["first"]) + int(sg["frames"]) > a
        ]
        i = segs.index(needed[0])
        if i > 0 and a < int(needed[0]["first"]) + int(segs[i - 1].get("overlap") or 0):
            needed.insert(0, segs[i - 1])  # frame a is cross-faded with the previous segment
        if _layer_kgs(man):
            if levels is not None:
                raise ValueError(
                    "this animation is format 1.2 (quality layers): every layer prefix decodes "
                    "every frame; choose layers, not levels"
                )
            if layers is not None and layers < 1:
                raise ValueError(f"layers must be >= 1, got {layers}")
            most = max(len(sg["units"]) for sg in needed)
            last = most if layers is None else min(int(layers), most)
            return SegmentPlan(man, needed, last - 1, 1, (a, b), True, layers)
        if layers is not None:
            raise ValueError(
                f"animation {animation_id} has no quality layers (encoded before format 1.2): "
                "choose levels"
            )
        n = min(len(sg["units"]) for sg in segs) - 1
        k = n if levels is None else int(levels)
        if not 0 <= k <= n:
            raise ValueError(f"levels must lie in [0, {n}], got {k}")
        step = 1 << (len(segs[0]["units"]) - 1 - k)
        return SegmentPlan(man, needed, k, step, (a, b))

    def fetch_segments(
        self,
        animation_id: str,
        on_segment: SegmentCallback | None = None,
        *,
        frames: tuple[int, int] | None = None,
        levels: int | None = None,
        token: str | None = None,
        timings: list[SegmentTiming] | None = None,
        plan: SegmentPlan | None = None,
        layers: int | None = None,
        on_layer: LayerCallback | None = None,
        layer_timings: list[LayerTiming] | None = None,
    ) -> bytes:
        """Fetch a segmented stream segment by segment: the head, then each needed segment's
        units (0..levels), decoding every segment as soon as its units are in
        (`codec.segments.decode_units`) and calling `on_segment(s, anim)` with its frames in
        the range `frames = (A, B)` of original frames (see `plan_segments`). The next
        segment downloads while one decodes; memory holds about two segments. Returns the
        bytes fetched, head first: the whole bitstream when every segment and level was
        fetched (with a frame range that starts past segment 0 they are not one stream).

        Format 1.2 (quality layers; `layers`: at most this many per segment): the units are
        fetched layer by layer, the next one downloading while one decodes; with `on_layer`
        or `layer_timings`, the segment's prefix is decoded as each layer lands
        (`decode_units` over units 0..j) and `on_layer(s, j, anim)` called, `layer_timings`
        getting its recorded KG and bytes. `on_segment` gets each segment's last decode."""
        t0 = time.perf_counter()
        if plan is None:
            plan = self.plan_segments(
                animation_id, frames=frames, levels=levels, token=token, layers=layers
            )
        buf = bytearray()
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="meshwave-fetch") as pool:
            head_f = pool.submit(self.fetch_head, animation_id, token=token)
            if plan.layered:
                self._fetch_layers(
                    animation_id, plan, pool, head_f, buf, t0, token,
                    on_segment, timings, on_layer, layer_timings,
                )  # fmt: skip
            else:
                self._fetch_levels(animation_id, plan, pool, head_f, buf, t0, token,
                                   on_segment, timings)  # fmt: skip
        return bytes(buf)

    def _fetch_unit_checked(
        self, animation_id: str, sg: dict[str, Any], u: dict[str, Any], token: str | None
    ) -> bytes:
        data = self.fetch_unit(animation_id, int(sg["index"]), int(u["level"]), token=token)
        if len(data) != int(u["length"]):
            raise ClientError(
                200,
                f"unit ({sg['index']}, {u['level']}): got {len(data)} bytes, the manifest "
                f"says {u['length']}",
            )
        return data

    @staticmethod
    def _head_checked(plan: SegmentPlan, head: bytes) -> bytes:
        head_info = plan.manifest.get("head") or {}
        if len(head) != int(head_info.get("length", len(head))):
            raise ClientError(
                200, f"head: got {len(head)} bytes, the manifest says {head_info['length']}"
            )
        return head

    def _fetch_levels(
        self,
        animation_id: str,
        plan: SegmentPlan,
        pool: ThreadPoolExecutor,
        head_f: Future[bytes],
        buf: bytearray,
        t0: float,
        token: str | None,
        on_segment: SegmentCallback | None,
        timings: list[SegmentTiming] | None,
    ) -> None:
        """fetch_segments of a 1.1 stream: a segment's units 0..level at a time."""
        from codec.segments import decode_units

        a, b = plan.frames

        def units_of(sg: dict[str, Any]) -> list[bytes]:
            return [self._fetch_unit_checked(animation_id, sg, u, token) for u in plan.units(sg)]

        pending = pool.submit(units_of, plan.segments[0]) if plan.segments else None
        head = self._head_checked(plan, head_f.result())
        buf += head
        try:
            for i, sg in enumerate(plan.segments):
                assert pending is not None
                units = pending.result()
                t_recv = time.perf_counter() - t0
                nxt = i + 1
                pending = (
                    pool.submit(units_of, plan.segments[nxt]) if nxt < len(plan.segments) else None
                )
                for u in units:
                    buf += u
                anim = decode_units(head, units, levels=plan.level)
                part = anim.positions[_keep(sg, a, b, plan.step)]
                if timings is not None:
                    timings.append(
                        SegmentTiming(
                            int(sg["index"]),
                            int(sg["first"]),
                            int(sg["frames"]),
                            len(part),
                            sum(len(u) for u in units),
                            t_recv,
                            time.perf_counter() - t0,
                        )
                    )
                if on_segment is not None:
                    from codec.animation import Animation

                    on_segment(int(sg["index"]), Animation(part, anim.faces, fps=plan.fps))
        finally:
            if pending is not None:
                pending.cancel()

    def _fetch_layers(
        self,
        animation_id: str,
        plan: SegmentPlan,
        pool: ThreadPoolExecutor,
        head_f: Future[bytes],
        buf: bytearray,
        t0: float,
        token: str | None,
        on_segment: SegmentCallback | None,
        timings: list[SegmentTiming] | None,
        on_layer: LayerCallback | None,
        layer_timings: list[LayerTiming] | None,
    ) -> None:
        """fetch_segments of a 1.2 stream: unit by unit (layer by layer), one ahead; each
        segment's first frames cross-faded with the previous segment's decode of them
        (docs/format.md 10.9)."""
        from codec.animation import Animation
        from codec.container import CHUNK_HEADER, SEGMENT_PAYLOAD
        from codec.segments import Joiner, decode_units

        joiner = Joiner(1)

        a, b = plan.frames
        every = on_layer is not None or layer_timings is not None
        todo = [(sg, u) for sg in plan.segments for u in plan.units(sg)]
        pending = (
            pool.submit(self._fetch_unit_checked, animation_id, *todo[0], token) if todo else None
        )
        head = self._head_checked(plan, head_f.result())
        buf += head
        units: list[bytes] = []
        try:
            for i, (sg, u) in enumerate(todo):
                assert pending is not None
                data = pending.result()
                t_recv = time.perf_counter() - t0
                if not units:
                    t_first = t_recv
                pending = (
                    pool.submit(self._fetch_unit_checked, animation_id, *todo[i + 1], token)
                    if i + 1 < len(todo)
                    else None
                )
                buf += data
                units.append(data)
                last = i + 1 == len(todo) or todo[i + 1][0] is not sg
                if not (every or last):
                    continue
                anim = decode_units(head, units, overlap=True)
                overlap = SEGMENT_PAYLOAD.unpack_from(units[0], CHUNK_HEADER.size)[5]
                own = joiner.join(int(sg["index"]), anim.positions, int(sg["frames"]), overlap,
                                  hold=last)
                part = Animation(own[_keep(sg, a, b, 1)], anim.faces, fps=plan.fps)
                s, j = int(sg["index"]), int(u["level"])
                if layer_timings is not None:
                    kg = u.get("kg")
                    layer_timings.append(
                        LayerTiming(
                            s,
                            j,
                            str(u.get("kind")),
                            None if kg is None else float(kg),
                            len(data),
                            int(u.get("bytes") or len(head) + sum(len(x) for x in units)),
                            part.frames,
                            t_recv,
                            time.perf_counter() - t0,
                        )
                    )
                if on_layer is not None:
                    on_layer(s, j, part)
                if last:
                    if timings is not None:
                        timings.append(
                            SegmentTiming(
                                s,
                                int(sg["first"]),
                                int(sg["frames"]),
                                part.frames,
                                sum(len(x) for x in units),
                                t_first,
                                time.perf_counter() - t0,
                            )
                        )
                    if on_segment is not None:
                        on_segment(s, part)
                    units = []
        finally:
            if pending is not None:
                pending.cancel()

    def iter_bitstream(
        self,
        animation_id: str,
        *,
        token: str | None = None,
        start: int = 0,
        end: int | None = None,
        chunk_size: int = 64 * 1024,
    ) -> Iterator[bytes]:
        """Stream `GET /bitstream` (optionally the byte range start..end-1) chunk by chunk."""
        headers = {}
        if start or end is not None:
            headers["Range"] = f"bytes={start}-" + ("" if end is None else str(end - 1))
        url = self._path(animation_id, "bitstream")
        try:
            with self._http.stream(
                "GET", url, params=self._read_params(token), headers=headers
            ) as resp:
                if resp.status_code >= 400:
                    resp.read()
                    raise _problem(resp)
                if headers and resp.status_code != 206:
                    raise ClientError(resp.status_code, "the server ignored the Range header")
                yield from resp.iter_bytes(chunk_size)
        except httpx.TransportError as exc:
            raise ClientError(0, f"GET {self.base_url}{url}: {exc}") from exc

    def bitstream(
        self,
        animation_id: str,
        on_level: LevelCallback | None = None,
        *,
        token: str | None = None,
        timings: list[LevelTiming] | None = None,
    ) -> bytes:
        """Download the whole stream in one request, reading the body incrementally.

        With `on_level`, each level is decoded (prefix 0..k) as soon as its last byte has
        arrived, while the rest is still downloading; `timings` collects LevelTiming rows
        (for a stream of several segments the levels are segment 0's: see fetch_segments).
        """
        ends: list[int] = []
        kgs: list[float | None] = []
        size = None
        if on_level is not None or timings is not None:
            man = self.manifest(animation_id, token=token)
            ends = [lev["offset"] + lev["length"] for lev in _levels(man)]
            kgs = _layer_kgs(man)
            size = int(man.get("bytes", ends[-1]))
        t0 = time.perf_counter()
        buf = bytearray()
        k = 0
        for chunk in self.iter_bitstream(animation_id, token=token):
            buf += chunk
            while k < len(ends) and len(buf) >= ends[k]:
                self._decoded_level(buf, ends, k, t0, on_level, timings, kgs)
                k += 1
        if size is not None and len(buf) != size:
            raise ClientError(200, f"bitstream is {len(buf)} bytes, manifest says {size}")
        return bytes(buf)

    @staticmethod
    def _decoded_level(
        buf: bytearray,
        ends: list[int],
        k: int,
        t0: float,
        on_level: LevelCallback | None,
        timings: list[LevelTiming] | None,
        kgs: list[float | None],
    ) -> None:
        """Decode levels 0..k (`kgs`: 1.2 layers' recorded KG: every frame; [] before)."""
        from codec.coder import decode

        t_recv = time.perf_counter() - t0
        prefix = bytes(buf[: ends[k]])
        anim = decode(prefix) if kgs else decode(prefix, levels=k)
        if timings is not None:
            size = ends[k] - (ends[k - 1] if k else 0)
            kg = kgs[k] if kgs else None
            timings.append(LevelTiming(k, size, anim.frames, t_recv, time.perf_counter() - t0, kg))
        if on_level is not None:
            on_level(k, anim)

    def decoded(
        self,
        animation_id: str,
        *,
        levels: int | None = None,
        format: str = "glb",
        full_rate: bool = False,
        token: str | None = None,
    ) -> bytes:
        """`GET /v1/animations/{id}/decoded?levels=k&format=glb|obj|pc2` (obj comes as a zip)."""
        extra: dict[str, Any] = {"format": format}
        if levels is not None:
            extra["levels"] = int(levels)
        if full_rate:
            extra["full_rate"] = "true"
        resp = self._request(
            "GET", self._path(animation_id, "decoded"), params=self._read_params(token, extra)
        )
        return resp.content

    def delete(self, animation_id: str) -> None:
        """`DELETE /v1/animations/{id}`."""
        self._request("DELETE", self._path(animation_id))

    def list(self) -> list[dict[str, Any]]:
        """`GET /v1/animations`: the animations visible to this API key."""
        body = self._json("GET", "/v1/animations")
        if isinstance(body, dict):
            for key in ("items", "animations", "data"):
                if isinstance(body.get(key), list):
                    return list(body[key])
        if isinstance(body, list):
            return body
        raise ClientError(200, f"unexpected list answer: {body!r}", body=body)


def _layer_kgs(manifest: dict[str, Any]) -> list[float | None]:
    """Format 1.2: the recorded KG of segment 0's layers (= the manifest's levels), percent;
    [] for a stream without quality layers."""
    segs = manifest.get("segments") or []
    units = segs[0].get("units") or [] if segs else []
    if not units or units[0].get("kind") is None:
        return []
    return [None if u.get("kg") is None else float(u["kg"]) for u in units]


def _levels(manifest: dict[str, Any]) -> list[dict[str, int]]:
    """The manifest's levels, checked to tile the stream contiguously from byte 0."""
    levels = manifest.get("levels")
    if not isinstance(levels, list) or not levels:
        raise ClientError(200, f"manifest without levels: {manifest!r}", body=manifest)
    out: list[dict[str, int]] = []
    pos = 0
    for k, lev in enumerate(levels):
        try:
            off, length = int(lev["offset"]), int(lev["length"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ClientError(200, f"manifest level {k} malformed: {lev!r}") from exc
        if off != pos or length <= 0:
            raise ClientError(200, f"manifest level {k} does not start at byte {pos}: {lev!r}")
        out.append({"offset": off, "length": length, "frames": int(lev.get("frames", 0))})
        pos += length
    return out


def _ctype(path: str | os.PathLike[str]) -> str:
    ext = Path(path).suffix.lower()
    return {
        ".obj": "model/obj",
        ".glb": "model/gltf-binary",
        ".gltf": "model/gltf+json",
        ".zip": "application/zip",
    }.get(ext, "application/octet-stream")


def expand_inputs(items: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Paths to upload: files as given; a folder becomes its OBJ frames in natural order."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            frames = sorted((f for f in p.iterdir() if f.suffix.lower() == ".obj"), key=natural_key)
            if not frames:
                raise ValueError(f"{p}: folder holds no .obj files")
            out.extend(frames)
        else:
            out.append(p)
    return out


def natural_key(path: Path) -> list[Any]:
    """Sort key ordering `2.obj` before `10.obj` (like `sort -V`)."""
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]
