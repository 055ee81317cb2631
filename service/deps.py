"""Shared state of the app and the `Annotated` dependencies the routers use.

Every dependency is `async def`: FastAPI runs a sync dependency in the thread pool (one hop
per dependency per request), which cost more than everything they do. None of them blocks:
the record of a finished animation comes from `StreamCache`; only a miss (first read, or a
job still running) reads the metadata store, in the thread pool.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import Depends, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import ANONYMOUS, KeyRing, Principal, TokenSigner
from service.cache import MAX_RECORDS, StreamCache
from service.jobs.runner import JobRunner
from service.problems import ProblemError
from service.settings import Settings
from service.storage.blobs import BlobStore
from service.storage.meta import AnimationRecord, MetadataStore
from service.storage.sql import MetadataUnavailable

RECORD_REVALIDATE_S = 5.0
"""How old a cached record may get before it is checked against a shared metadata database
(another API process may have deleted the animation), seconds."""


@dataclass
class Services:
    """Everything a request handler may use; built by the app's lifespan."""

    settings: Settings
    store: MetadataStore
    blobs: BlobStore
    runner: JobRunner
    keys: KeyRing
    tokens: TokenSigner
    cache: StreamCache = field(default_factory=StreamCache)
    scratch: FilePath = field(default_factory=lambda: FilePath(tempfile.gettempdir()))
    """This process's scratch directory (`service.storage.scratch`): local temp files."""
    _checked: dict[str, float] = field(default_factory=dict)

    def checked(self, anim_id: str) -> None:
        """The record of `anim_id` was just read from the metadata store."""
        if self.settings.database_url is not None:
            if len(self._checked) > 4 * MAX_RECORDS:  # forget ids the cache let go
                self._checked.clear()
            self._checked[anim_id] = time.monotonic()

    def due(self, anim_id: str) -> bool:
        """True when the cached record of `anim_id` should be checked against the store."""
        last = self._checked.get(anim_id)
        return last is None or time.monotonic() - last >= RECORD_REVALIDATE_S


def services_of(request: Request) -> Services:
    """The app's `Services` (503 while the app starts or stops)."""
    services: Services | None = getattr(request.app.state, "services", None)
    if services is None:
        raise ProblemError(503, "the service is starting or stopping")
    return services


async def get_services(request: Request) -> Services:
    return services_of(request)


ServicesDep = Annotated[Services, Depends(get_services)]

_bearer = HTTPBearer(
    auto_error=False,
    description="An API key (`MESHWAVE_API_KEYS`) or, for reads, an animation's read token.",
)
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def principal_of(services: Services, cred: HTTPAuthorizationCredentials | None) -> Principal:
    """The caller if it presented a valid API key; anonymous otherwise (or on an open server)."""
    if services.keys.open:
        return Principal(ANONYMOUS, authenticated=True, admin=True)
    owner = services.keys.match(cred.credentials if cred else None)
    if owner is None:
        return Principal(ANONYMOUS, authenticated=False)
    return Principal(owner, authenticated=True, admin=owner in services.keys.admin_ids)


async def get_principal(services: ServicesDep, cred: BearerDep) -> Principal:
    return principal_of(services, cred)


PrincipalDep = Annotated[Principal, Depends(get_principal)]


async def require_key(principal: PrincipalDep, cred: BearerDep) -> Principal:
    """Upload, list and delete need an API key (unless the server runs open)."""
    if not principal.authenticated:
        detail = "invalid API key" if cred else "an API key is required (Authorization: Bearer)"
        raise ProblemError(401, detail, headers={"WWW-Authenticate": "Bearer"})
    return principal


KeyDep = Annotated[Principal, Depends(require_key)]

TokenQuery = Annotated[
    str | None,
    Query(description="Read token of a private animation (returned at upload).", max_length=200),
]


AnimationId = Annotated[
    str, Path(description="The animation's id.", pattern=r"^[A-Za-z0-9_-]{1,64}$")
]


async def lookup_animation(services: Services, anim_id: str) -> AnimationRecord | None:
    """The record of `anim_id`: from the cache when finished, else from the metadata store.

    With a shared metadata database (`DATABASE_URL`), another API process may delete a
    finished animation: a cached record is checked against the store again once it is
    `RECORD_REVALIDATE_S` old (while the database is unreachable, the cached one is served).
    """
    rec = services.cache.record(anim_id)
    if rec is not None:
        if services.settings.database_url is None or not services.due(anim_id):
            return rec
        try:
            fresh = await run_in_threadpool(services.store.get, anim_id)
        except MetadataUnavailable:
            return rec
        if fresh is None:  # deleted through another process
            services.cache.invalidate(anim_id)
            return None
        services.checked(anim_id)
        return rec
    epoch = services.cache.epoch()
    rec = await run_in_threadpool(services.store.get, anim_id)
    if rec is not None:
        services.cache.put_record(rec, epoch)
        services.checked(anim_id)
    return rec


def _not_found(anim_id: str) -> ProblemError:
    return ProblemError(404, f"no animation {anim_id!r}")


async def _readable(
    request: Request, id: str, cred: HTTPAuthorizationCredentials | None, token: str | None
) -> AnimationRecord:
    """The record if the caller may read it. Tenancy: a key reads what it uploaded (an admin
    key everything); a read token its one animation; anyone a public one. No answer tells
    whether an animation the caller may not read exists: with a key, another tenant's and an
    unknown id are both 404; without credentials both 401; with a bad token both 403."""
    services = services_of(request)
    rec = await lookup_animation(services, id)
    if rec is not None and rec.public:
        return rec
    principal = principal_of(services, cred)
    if principal.authenticated:
        if rec is not None and (
            principal.owns(rec.owner) or (token and services.tokens.check(id, token))
        ):
            return rec
        raise _not_found(id)
    presented = token or (cred.credentials if cred else None)
    if presented:
        if not services.tokens.check(id, presented):
            raise ProblemError(403, "the API key or read token is invalid or has expired")
        if rec is None:  # deleted since the token was issued
            raise _not_found(id)
        return rec
    raise ProblemError(
        401,
        f"animation {id!r} is private or does not exist: send an API key or its read token "
        "(?token=)",
        headers={"WWW-Authenticate": "Bearer"},
    )


# The read dependencies below take what they need directly (not via `ServicesDep` and
# `PrincipalDep`): FastAPI's per-request cost grows with every dependency in the tree, and
# these are on every stream request.


async def readable_animation(
    request: Request,
    id: AnimationId,
    cred: BearerDep,
    token: TokenQuery = None,
) -> AnimationRecord:
    """The animation `id` if the caller may read it.

    Readable when public, with the API key that uploaded it (or an admin key), or with a
    valid read token (query `token`, or `Authorization: Bearer <token>` without a key).
    Refusals do not reveal existence: another tenant's key gets 404 like an unknown id, no
    credentials 401, an invalid or expired token 403.
    """
    return await _readable(request, id, cred, token)


ReadableDep = Annotated[AnimationRecord, Depends(readable_animation)]


async def done_animation(
    request: Request,
    id: AnimationId,
    cred: BearerDep,
    token: TokenQuery = None,
) -> AnimationRecord:
    """A readable animation (see `readable_animation`) whose encoding has finished (409
    otherwise)."""
    rec = await _readable(request, id, cred, token)
    if rec.status != "done" or rec.result is None:
        why = f": {rec.error}" if rec.status == "failed" and rec.error else ""
        raise ProblemError(409, f"animation {rec.id} is {rec.status}, not done{why}")
    return rec


DoneDep = Annotated[AnimationRecord, Depends(done_animation)]
