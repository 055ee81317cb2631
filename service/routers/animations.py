"""The animations resource: upload (creates an encoding job), status, list, delete."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.requests import ClientDisconnect

from service import problems
from service.cache import TERMINAL
from service.deps import AnimationId, KeyDep, ReadableDep, Services, ServicesDep, services_of
from service.problems import ProblemError
from service.schemas import AnimationList, AnimationStatus, Created, LevelSummary, json_body
from service.storage import keys
from service.storage.meta import AnimationRecord
from service.uploads import receive_multipart, upload_openapi

router = APIRouter(prefix="/v1/animations", tags=["animations"])


def status_url(anim_id: str) -> str:
    return f"/v1/animations/{anim_id}"


def to_status(rec: AnimationRecord) -> AnimationStatus:
    """The public view of a record."""
    out = AnimationStatus(
        id=rec.id,
        status=rec.status,  # type: ignore[arg-type]
        progress=min(max(rec.progress, 0.0), 1.0),
        error=rec.error,
        public=rec.public,
        created_at=rec.created_at,
        finished_at=rec.finished_at,
        segments_done=rec.segments_done,
        segments_total=rec.segments_total,
    )
    r = rec.result
    if rec.status == "done" and r is not None:
        out.vertices, out.faces, out.frames = r["vertices"], r["faces"], r["frames"]
        out.fps, out.scheme, out.levels = r["fps"], r["scheme"], r["levels"]
        out.bytes, out.bpvf, out.kg = r["bytes"], r["bpvf"], r["kg"]
        if r.get("segments"):
            out.segments_done = out.segments_total = len(r["segments"])
        out.level_info = [
            LevelSummary(index=lv["index"], frames=lv["frames"], bytes=lv["length"])
            for lv in r["level_info"]
        ]
    return out


def _check_capacity(services: Services, owner: str) -> None:
    max_jobs, _ = services.settings.limits_for(owner)
    active = services.store.count_active(owner)
    if active >= max_jobs:
        raise ProblemError(
            429,
            f"this key already has {active} queued or running jobs (limit {max_jobs}); "
            "retry when one has finished",
            headers={"Retry-After": "5"},
        )


@router.post(
    "",
    status_code=202,
    response_model=Created,
    openapi_extra=upload_openapi(),
    responses=problems.responses(400, 401, 413, 415, 422, 429, 503, 507),
)
async def create_animation(
    request: Request, response: Response, services: ServicesDep, principal: KeyDep
) -> Created:
    """Upload an animation and queue its encoding (multipart, streamed to disk).

    Checks that need no parsing (types, sizes, archive entry paths, GLB length) answer 4xx
    here; problems found while reading the animation make the job `failed` with the reason.
    """
    settings = services.settings
    # The job limit (429) is checked once the upload is known to be valid: a malformed one
    # gets its 4xx whatever the caller's queue holds.
    _, cap = settings.limits_for(principal.owner)
    try:
        up = await receive_multipart(
            request,
            services.scratch,
            cap,
            settings.max_upload_files,
            settings.max_unpacked_bytes,
            settings.min_free_bytes,
        )
    except ClientDisconnect:
        raise ProblemError(400, "the client disconnected during the upload") from None
    anim_id = secrets.token_urlsafe(12)
    try:
        _check_capacity(services, principal.owner)
        inputs: list[dict[str, str]] = []
        for f in up.files:
            role = "frame" if f.field == "file" else "mesh"
            key = keys.input_key(anim_id, role, f.filename)
            services.blobs.put_file(key, f.path)
            inputs.append({"role": role, "key": key, "filename": f.filename})
        params = up.params.model_dump(exclude={"public"}, exclude_none=True)
        rec = AnimationRecord(
            id=anim_id,
            owner=principal.owner,
            public=up.params.public,
            params=params,
            inputs=inputs,
        )
        services.store.create(rec)
    except BaseException:
        services.blobs.delete_prefix(keys.animation_prefix(anim_id))
        raise
    finally:
        up.cleanup()
    try:
        services.runner.submit(anim_id)
    except Exception as exc:  # the queue is unreachable: nothing is kept
        services.store.delete(anim_id)
        services.blobs.delete_prefix(f"animations/{anim_id}")
        raise ProblemError(503, f"the job queue is unavailable: {type(exc).__name__}") from None
    url = status_url(anim_id)
    response.headers["Location"] = url
    out = Created(id=anim_id, status_url=url, public=rec.public)
    if not rec.public:
        out.read_token, out.read_token_expires = services.tokens.issue(anim_id)
    return out


@router.get("", response_model=AnimationList, responses=problems.responses(401))
def list_animations(
    services: ServicesDep,
    principal: KeyDep,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> AnimationList:
    """The caller's animations (an admin key's: everyone's), newest first, a page at a time."""
    owner = None if principal.admin else principal.owner
    recs, total = services.store.page(offset, limit, owner)
    return AnimationList(data=[to_status(r) for r in recs], count=total, offset=offset, limit=limit)


@router.get("/{id}", response_model=AnimationStatus, responses=problems.responses(401, 403, 404))
async def read_animation(rec: ReadableDep, request: Request) -> Response:
    """Job status and progress; when done, the stream's facts and per-level sizes."""
    if rec.status in TERMINAL:  # final: rendered once
        body = services_of(request).cache.derived(rec, "status", lambda: json_body(to_status(rec)))
    else:
        body = json_body(to_status(rec))
    return Response(body, media_type="application/json")


@router.delete(
    "/{id}",
    status_code=204,
    response_class=Response,
    responses=problems.responses(401, 404),
)
def delete_animation(id: AnimationId, services: ServicesDep, principal: KeyDep) -> Response:
    """Delete one of the caller's animations (stopping its job if running) and all its blobs.

    Another tenant's animation answers 404, like an unknown id (an admin key may delete any).
    """
    rec = services.store.get(id)
    if rec is None or not principal.owns(rec.owner):
        raise ProblemError(404, f"no animation {id!r}")
    services.runner.cancel(id)
    services.store.delete(id)
    services.cache.invalidate(id)  # no request finds the record any more ...
    services.blobs.delete_prefix(keys.animation_prefix(id))
    services.cache.invalidate(id)  # ... nor level bytes read while the blobs were going
    return Response(status_code=204)
