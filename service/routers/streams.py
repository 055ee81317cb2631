"""The stream of a finished animation: manifest, levels, bitstream (Range) and server decode.

The hot path (manifest and levels of a finished animation, many clients at once) runs on the
event loop without a thread-pool hop: the record and the manifest body come from
`StreamCache`, a level's bytes too after its first read, and each answer is one `Response`.
Storage is read in the thread pool, once per level, or in 1 MiB chunks for large bodies.
"""

from __future__ import annotations

import re
import tempfile
import threading
from collections.abc import AsyncIterator
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response, StreamingResponse

from service import problems
from service.deps import DoneDep, Services, ServicesDep, services_of
from service.problems import ProblemError
from service.schemas import (
    Manifest,
    ManifestHead,
    ManifestLevel,
    ManifestSegment,
    ManifestUnit,
    json_body,
)
from service.storage.keys import decoded_key, stream_key
from service.storage.meta import AnimationRecord

router = APIRouter(prefix="/v1/animations/{id}", tags=["streams"])

MWV_TYPE = "application/vnd.meshwave.mwv"
IMMUTABLE = "max-age=31536000, immutable"
_BINARY: dict[int | str, dict[str, Any]] = {
    200: {"content": {MWV_TYPE: {"schema": {"type": "string", "format": "binary"}}}}
}
_REDIRECT: dict[str, Any] = {
    "description": "Temporary Redirect to a presigned URL of the object store "
    "(MESHWAVE_BLOB_REDIRECT with S3 blobs): GET it, with the same Range if any",
    "headers": {"Location": {"schema": {"type": "string", "format": "uri"}}},
}


CHUNK = 1 << 20
"""Bodies up to this size are read at once and sent as one `Response`; larger ones stream."""
LEVEL_INLINE_MAX = 8 << 20
"""A level up to this size is read (and cached) whole."""


def _cache_control(rec: AnimationRecord) -> str:
    # A private animation must not be kept by shared caches (it would leak to anyone).
    return ("public, " if rec.public else "private, ") + IMMUTABLE


def _etag_matches(if_none_match: str | None, etag: str) -> bool:
    if not if_none_match:
        return False
    if if_none_match.strip() == "*":
        return True
    tags = [t.strip().removeprefix("W/") for t in if_none_match.split(",")]
    return etag in tags


def _levels(rec: AnimationRecord) -> list[dict[str, Any]]:
    assert rec.result is not None
    levels: list[dict[str, Any]] = rec.result["level_info"]
    return levels


def _read_blob(services: Services, rec: AnimationRecord, key: str, start: int, n: int) -> bytes:
    """Bytes `[start, start + n)` of a blob of `rec` (in the thread pool): all of them, or 404
    when the animation was deleted meanwhile."""
    try:
        data = services.blobs.read_bytes(key, start, n)
    except FileNotFoundError:
        raise ProblemError(404, f"no animation {rec.id!r}") from None
    if len(data) != n:
        raise RuntimeError(f"blob {key} is shorter than its record says ({start}+{n})")
    return data


async def _blob_response(
    services: Services,
    rec: AnimationRecord,
    key: str,
    start: int,
    length: int,
    headers: dict[str, str],
    media_type: str,
    status_code: int = 200,
) -> Response:
    """Bytes `[start, start + length)` of `key`: one `Response` when small, else streamed in
    `CHUNK`s read in the thread pool (the first read before answering: a missing blob is a
    404 problem, not a broken body)."""
    headers["Content-Length"] = str(length)
    first = await run_in_threadpool(_read_blob, services, rec, key, start, min(length, CHUNK))
    if len(first) == length:
        return Response(first, status_code=status_code, headers=headers, media_type=media_type)

    async def chunks() -> AsyncIterator[bytes]:
        yield first
        pos, end = start + len(first), start + length
        while pos < end:
            n = min(CHUNK, end - pos)
            yield await run_in_threadpool(_read_blob, services, rec, key, pos, n)
            pos += n

    return StreamingResponse(
        chunks(), status_code=status_code, headers=headers, media_type=media_type
    )


def _layered(unit: dict[str, Any]) -> bool:
    """A unit of a format 1.2 stream (a quality layer: the worker records its kind)."""
    return unit.get("kind") is not None


def _layered_record(rec: AnimationRecord) -> bool:
    """The record's stream is format 1.2 (its units are quality layers)."""
    assert rec.result is not None
    return any(_layered(u) for sg in rec.result.get("segments") or [] for u in sg["units"])


def _segments(rec: AnimationRecord, base: str, query: str) -> list[ManifestSegment] | None:
    """The segments and their units (None for a record encoded before format 1.1)."""
    r = rec.result
    assert r is not None
    if not r.get("segments"):
        return None
    fps, n = float(r["fps"]), int(r["levels"])
    out = []
    for sg in r["segments"]:
        s = int(sg["index"])
        units = [
            ManifestUnit(
                segment=s,
                level=int(u["level"]),
                offset=int(u["offset"]),
                length=int(u["length"]),
                frames=int(u["frames"]),
                # a 1.2 layer prefix decodes every frame (11.6); a 1.1 level, one in 2^(N-k)
                fps=fps if _layered(u) else fps / (1 << (n - int(u["level"]))),
                url=f"{base}/segments/{s}/units/{u['level']}{query}",
                **(
                    {
                        "layer": int(u["level"]),
                        "kind": str(u["kind"]),
                        "kg": u.get("kg"),
                        "bytes": int(u["bytes"]),
                    }
                    if _layered(u)
                    else {}
                ),
            )
            for u in sg["units"]
        ]
        first, frames = int(sg["first"]), int(sg["frames"])
        out.append(
            ManifestSegment(
                index=s,
                first=first,
                frames=frames,
                start_time=first / fps,
                end_time=(first + frames) / fps,
                basis=bool(sg["basis"]),
                overlap=int(sg.get("overlap", 0)),
                units=units,
            )
        )
    return out


def _manifest(rec: AnimationRecord, query: str = "") -> Manifest:
    r = rec.result
    assert r is not None
    base = f"/v1/animations/{rec.id}"
    segments = _segments(rec, base, query)
    head = r.get("head")
    return Manifest(
        segment_frames=r.get("segment_frames"),
        head=None
        if head is None
        else ManifestHead(offset=0, length=int(head["length"]), url=f"{base}/head{query}"),
        segments=segments,
        units=None if segments is None else [u for sg in segments for u in sg.units],
        id=rec.id,
        fps=r["fps"],
        frames=r["frames"],
        vertices=r["vertices"],
        faces=r["faces"],
        scheme=r["scheme"],
        bytes=r["bytes"],
        levels=[
            ManifestLevel(
                index=lv["index"],
                offset=lv["offset"],
                length=lv["length"],
                frames=lv["frames"],
                url=f"{base}/levels/{lv['index']}{query}",
            )
            for lv in _levels(rec)
        ],
        bitstream_url=f"{base}/bitstream{query}",
    )


@router.get("/manifest", response_model=Manifest, responses=problems.responses(401, 403, 404, 409))
async def read_manifest(rec: DoneDep, request: Request) -> Response:
    """Byte ranges of the levels in stream order and the frames each prefix decodes to."""
    token = request.query_params.get("token")
    if token and not rec.public:  # the URLs carry the read token (a browser player has no key)
        body = json_body(_manifest(rec, "?token=" + quote(token, safe="")))
        return Response(body, media_type="application/json")
    # (`services_of(request)` rather than `ServicesDep` on the hot routes: one dependency
    # less for FastAPI to solve per request)
    body = services_of(request).cache.derived(rec, "manifest", lambda: json_body(_manifest(rec)))
    return Response(body, media_type="application/json")


LevelIndex = Annotated[int, PathParam(ge=0, le=64, description="0 = header, connectivity, LF")]
IfNoneMatch = Annotated[str | None, Header(include_in_schema=False)]


@router.get(
    "/levels/{k}",
    response_class=Response,
    responses={
        **_BINARY,
        304: {"description": "Not Modified"},
        **problems.responses(401, 403, 404, 409),
    },
)
async def read_level(
    rec: DoneDep, k: LevelIndex, request: Request, if_none_match: IfNoneMatch = None
) -> Response:
    """The bytes of level k alone; levels 0..k concatenated are a valid `.mwv` prefix."""
    levels = _levels(rec)
    if k >= len(levels):
        raise ProblemError(404, f"animation {rec.id} has levels 0..{len(levels) - 1}, not {k}")
    lv = levels[k]
    return await _part_response(
        request, rec, k, int(lv["offset"]), int(lv["length"]), lv["sha256"], if_none_match
    )


def _unit(rec: AnimationRecord, s: int, k: int) -> dict[str, Any]:
    r = rec.result
    assert r is not None
    segments = r.get("segments")
    if not segments:
        raise ProblemError(
            404, f"animation {rec.id} was encoded before segments: it has levels, not units"
        )
    if s >= len(segments):
        raise ProblemError(404, f"animation {rec.id} has segments 0..{len(segments) - 1}, not {s}")
    units: list[dict[str, Any]] = segments[s]["units"]
    if k >= len(units):
        raise ProblemError(
            404, f"segment {s} of animation {rec.id} has units 0..{len(units) - 1}, not {k}"
        )
    return units[k]


async def _part_response(
    request: Request,
    rec: AnimationRecord,
    name: int | str,
    offset: int,
    length: int,
    sha256: str,
    if_none_match: str | None,
) -> Response:
    """Bytes `[offset, offset + length)` of the stored stream, immutable: strong ETag (its
    sha256), 304 on `If-None-Match`, kept in the stream cache under `name`."""
    services = services_of(request)
    etag = f'"{sha256}"'
    headers = {"ETag": etag, "Cache-Control": _cache_control(rec)}
    if _etag_matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    if length > LEVEL_INLINE_MAX:
        return await _blob_response(
            services, rec, stream_key(rec.id), offset, length, headers, MWV_TYPE
        )
    body = services.cache.level(rec.id, name)
    if body is None:
        epoch = services.cache.epoch()
        body = await run_in_threadpool(
            _read_blob, services, rec, stream_key(rec.id), offset, length
        )
        services.cache.put_level(rec.id, name, body, epoch)
    headers["Content-Length"] = str(length)
    return Response(body, media_type=MWV_TYPE, headers=headers)


SegmentIndex = Annotated[int, PathParam(ge=0, le=1 << 24, description="Segment index.")]
UnitLevel = Annotated[
    int,
    PathParam(
        ge=0,
        le=64,
        description="0 = SEGMENT + LF chunks, k = DETAIL k chunk (format 1.2: SEGMENT + LAYER "
        "0, k = LAYER k)",
    ),
]


@router.get(
    "/segments/{s}/units/{k}",
    response_class=Response,
    responses={
        **_BINARY,
        304: {"description": "Not Modified"},
        **problems.responses(401, 403, 404, 409),
    },
)
async def read_unit(
    rec: DoneDep,
    s: SegmentIndex,
    k: UnitLevel,
    request: Request,
    if_none_match: IfNoneMatch = None,
) -> Response:
    """The bytes of unit (s, k) (docs/format.md 10.7, 11.6): the head and units (s, 0..k)
    decode segment s with k details (format 1.2: with quality layers 0..k, every frame); the
    head and every unit in file order are the bitstream."""
    u = _unit(rec, s, k)
    return await _part_response(
        request, rec, f"u{s}.{k}", int(u["offset"]), int(u["length"]), u["sha256"], if_none_match
    )


@router.get(
    "/head",
    response_class=Response,
    responses={
        **_BINARY,
        304: {"description": "Not Modified"},
        **problems.responses(401, 403, 404, 409),
    },
)
async def read_head(rec: DoneDep, request: Request, if_none_match: IfNoneMatch = None) -> Response:
    """The stream head: file header, HEADER and CONNECTIVITY chunks (what every segment
    needs before its units)."""
    r = rec.result
    assert r is not None
    head = r.get("head")
    if head is None:
        raise ProblemError(
            404, f"animation {rec.id} was encoded before segments: its level 0 holds the head"
        )
    return await _part_response(
        request, rec, "head", 0, int(head["length"]), head["sha256"], if_none_match
    )


_RANGE = re.compile(r"^\s*bytes\s*=\s*(\d*)\s*-\s*(\d*)\s*$")


def _parse_range(value: str, size: int) -> tuple[int, int] | None:
    """(start, end exclusive) of a single `bytes=` range; None to serve the whole body."""
    if "," in value:
        return None  # multiple ranges: allowed to answer with the full representation
    m = _RANGE.match(value)
    if m is None:
        return None
    first, last = m.group(1), m.group(2)
    if first == "" and last == "":
        return None
    if first == "":
        n = int(last)
        if n == 0:
            raise ProblemError(416, "empty suffix range", {"Content-Range": f"bytes */{size}"})
        return max(0, size - n), size
    start = int(first)
    end = min(int(last) + 1, size) if last else size
    if start >= size or (last and int(last) < start):
        raise ProblemError(
            416,
            f"range {value.strip()} is outside the {size}-byte bitstream",
            {"Content-Range": f"bytes */{size}"},
        )
    return start, end


@router.get(
    "/bitstream",
    response_class=Response,
    responses={
        **_BINARY,
        206: {
            "description": "Partial Content",
            "content": {MWV_TYPE: {"schema": {"type": "string", "format": "binary"}}},
        },
        304: {"description": "Not Modified"},
        307: _REDIRECT,
        **problems.responses(401, 403, 404, 409, 416),
    },
)
async def read_bitstream(
    rec: DoneDep,
    services: ServicesDep,
    range_: Annotated[str | None, Header(alias="range", include_in_schema=False)] = None,
    if_range: Annotated[str | None, Header(include_in_schema=False)] = None,
    if_none_match: IfNoneMatch = None,
) -> Response:
    """The whole `.mwv` in level order (decode each level as it arrives); Range gives 206."""
    r = rec.result
    assert r is not None
    size = int(r["bytes"])
    etag = f'"{r["sha256"]}"'
    headers = {"ETag": etag, "Cache-Control": _cache_control(rec), "Accept-Ranges": "bytes"}
    if _etag_matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    key = stream_key(rec.id)
    redirect = _redirect(services, key, headers)
    if redirect is not None:  # the client's Range goes with it to the object store
        return redirect
    span = None
    if range_ is not None and (if_range is None or if_range.strip() == etag):
        span = _parse_range(range_, size)
    if span is None:
        return await _blob_response(services, rec, key, 0, size, headers, MWV_TYPE)
    start, end = span
    headers["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
    return await _blob_response(
        services, rec, key, start, end - start, headers, MWV_TYPE, status_code=206
    )


def _redirect(services: Services, key: str, headers: dict[str, str]) -> Response | None:
    """A 307 to a presigned URL of `key` when `MESHWAVE_BLOB_REDIRECT` is on and the blob
    store has such URLs (object storage), so that the bytes do not pass through the API; the
    redirect itself is not cached past the URL's lifetime."""
    settings = services.settings
    if not settings.blob_redirect:
        return None
    url = services.blobs.presigned_url(key, settings.blob_presign_s)
    if url is None:
        return None
    out = {k: v for k, v in headers.items() if k == "ETag"}
    out["Location"] = url
    out["Cache-Control"] = f"private, max-age={max(settings.blob_presign_s // 2, 1)}"
    return Response(status_code=307, headers=out)


class DecodedFormat(StrEnum):
    glb = "glb"
    obj = "obj"
    pc2 = "pc2"


_FORMATS = {
    DecodedFormat.glb: (".glb", "model/gltf-binary"),
    DecodedFormat.obj: (".zip", "application/zip"),
    DecodedFormat.pc2: (".pc2", "application/octet-stream"),
}
_decode_locks: dict[str, threading.Lock] = {}
_decode_locks_guard = threading.Lock()


def _lock_for(key: str) -> threading.Lock:
    with _decode_locks_guard:
        return _decode_locks.setdefault(key, threading.Lock())


def _decode_to_blob(
    services: Any, rec: AnimationRecord, k: int, full_rate: bool, fmt: DecodedFormat, key: str
) -> None:
    from codec.coder import decode
    from codec.errors import MeshwaveError
    from codec.io import write_animation

    with _lock_for(key):
        if services.blobs.exists(key):
            return
        assert rec.result is not None
        ext = _FORMATS[fmt][0]
        # every segment, not segment 0's levels; a 1.2 stream's levels are layers, decoded
        # from the whole stream at temporal level k (docs/format.md 11.6)
        if len(rec.result.get("segments") or []) > 1 or _layered_record(rec):
            data = b"".join(services.blobs.read(stream_key(rec.id), 0, int(rec.result["bytes"])))
            with tempfile.TemporaryDirectory(dir=services.scratch) as tmp:
                path = Path(tmp) / f"{rec.id}{ext}"
                try:
                    _write_segments(data, k, full_rate, fmt, path)
                except (MeshwaveError, ValueError) as exc:
                    if int(rec.result["faces"]) > 0:
                        raise
                    raise _no_faces(rec, fmt, exc) from None
                services.blobs.put_file(key, path)
            return
        lv = _levels(rec)[k]
        data = b"".join(services.blobs.read(stream_key(rec.id), 0, lv["offset"] + lv["length"]))
        anim = decode(data, levels=k, full_rate=full_rate)
        with tempfile.TemporaryDirectory(dir=services.scratch) as tmp:
            path = Path(tmp) / f"{rec.id}{ext}"
            try:
                write_animation(anim, path)
            except (MeshwaveError, ValueError) as exc:
                if anim.faces.count > 0:
                    raise  # a real bug: a 500, logged
                raise _no_faces(rec, fmt, exc) from None
            services.blobs.put_file(key, path)


def _no_faces(rec: AnimationRecord, fmt: DecodedFormat, exc: Exception) -> ProblemError:
    """The 422 of a writer that cannot take a point cloud."""
    return ProblemError(
        422,
        f"animation {rec.id} has no faces (a point cloud) and cannot be written as "
        f"{fmt.value} ({exc}); use format=pc2 or format=obj",
    )


def _write_segments(data: bytes, k: int, full_rate: bool, fmt: DecodedFormat, path: Path) -> None:
    """A stream of several segments decoded at level k into `path`: segment by segment
    through an incremental writer (obj zip, pc2), all at once for glb."""
    import numpy as np

    from codec.animation import Animation
    from codec.connectivity import decode_connectivity
    from codec.io import open_writer, write_animation
    from codec.segments import iter_decode, plan_decode

    plan = plan_decode(data, levels=k, full_rate=full_rate)
    h = plan.info.header
    faces = decode_connectivity(plan.info.chunks[1].payload, h.vertices, h.faces, h.corners)
    if fmt == DecodedFormat.glb:
        pos = np.concatenate(list(iter_decode(data, levels=k, full_rate=full_rate)))
        write_animation(Animation(pos, faces, fps=plan.fps), path)
        return
    with open_writer(path, faces, h.vertices, plan.fps, total=plan.frames) as w:
        for part in iter_decode(data, levels=k, full_rate=full_rate):
            w.write(part)


@router.get(
    "/decoded",
    response_class=Response,
    responses={
        200: {
            "content": {
                t: {"schema": {"type": "string", "format": "binary"}} for _, t in _FORMATS.values()
            }
        },
        307: _REDIRECT,
        **problems.responses(401, 403, 404, 409, 422),
    },
)
async def read_decoded(
    request: Request,
    rec: DoneDep,
    services: ServicesDep,
    levels: Annotated[
        int | None, Query(ge=0, le=64, description="Detail levels to apply (default: all).")
    ] = None,
    format: Annotated[DecodedFormat, Query(description="glb, obj (a .zip) or pc2")] = (
        DecodedFormat.glb
    ),
    full_rate: Annotated[
        bool, Query(description="Interpolate a partial decode to the full frame rate.")
    ] = False,
) -> Response:
    """Decode on the server (cached) for clients without a decoder."""
    assert rec.result is not None
    # temporal detail levels: a 1.2 stream's are its header's (every layer is applied)
    n = int(rec.result["levels"]) if _layered_record(rec) else len(_levels(rec)) - 1
    k = n if levels is None else levels
    if k > n:
        raise ProblemError(404, f"animation {rec.id} has detail levels 0..{n}, not {k}")
    ext, media = _FORMATS[format]
    key = decoded_key(rec.id, k, full_rate, ext)
    if not services.blobs.exists(key):
        await run_in_threadpool(_decode_to_blob, services, rec, k, full_rate, format, key)
    name = f"{rec.id}-L{k}{ext}"
    try:
        size = services.blobs.size(key)
    except FileNotFoundError:  # deleted meanwhile
        raise ProblemError(404, f"no animation {rec.id!r}") from None
    headers = {
        "Content-Disposition": f'attachment; filename="{name}"',
        "Cache-Control": _cache_control(rec),
        "ETag": f'"{rec.result["sha256"][:40] if rec.result else ""}-{k}-{format.value}'
        f'-{int(full_rate)}"',
    }
    redirect = _redirect(services, key, headers)
    if redirect is not None:
        return redirect
    return await _blob_response(services, rec, key, 0, size, headers, media)
