"""Shared state of the app and the `Annotated` dependencies the routers use."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Path, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.auth import ANONYMOUS, KeyRing, Principal, TokenSigner
from service.jobs.runner import JobRunner
from service.problems import ProblemError
from service.settings import Settings
from service.storage.blobs import BlobStore
from service.storage.meta import AnimationRecord, MetadataStore


@dataclass
class Services:
    """Everything a request handler may use; built by the app's lifespan."""

    settings: Settings
    store: MetadataStore
    blobs: BlobStore
    runner: JobRunner
    keys: KeyRing
    tokens: TokenSigner


def get_services(request: Request) -> Services:
    services: Services | None = getattr(request.app.state, "services", None)
    if services is None:
        raise ProblemError(503, "the service is starting or stopping")
    return services


ServicesDep = Annotated[Services, Depends(get_services)]

_bearer = HTTPBearer(
    auto_error=False,
    description="An API key (`MESHWAVE_API_KEYS`) or, for reads, an animation's read token.",
)
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def get_principal(services: ServicesDep, cred: BearerDep) -> Principal:
    """The caller if it presented a valid API key; anonymous otherwise (or on an open server)."""
    if services.keys.open:
        return Principal(ANONYMOUS, authenticated=True)
    owner = services.keys.match(cred.credentials if cred else None)
    if owner is None:
        return Principal(ANONYMOUS, authenticated=False)
    return Principal(owner, authenticated=True)


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def require_key(principal: PrincipalDep, cred: BearerDep) -> Principal:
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


def readable_animation(
    id: AnimationId,
    services: ServicesDep,
    principal: PrincipalDep,
    cred: BearerDep,
    token: TokenQuery = None,
) -> AnimationRecord:
    """The animation `id` if the caller may read it (404 if unknown, 401/403 if private).

    Readable when public, with an API key, or with a valid read token (query `token` or
    `Authorization: Bearer <token>`).
    """
    rec = services.store.get(id)
    if rec is None:
        raise ProblemError(404, f"no animation {id!r}")
    if rec.public or principal.authenticated:
        return rec
    presented = token or (cred.credentials if cred else None)
    if presented and services.tokens.check(id, presented):
        return rec
    if presented:
        raise ProblemError(403, "the API key or read token is invalid or has expired")
    raise ProblemError(
        401,
        f"animation {id} is private: send an API key or its read token (?token=)",
        headers={"WWW-Authenticate": "Bearer"},
    )


ReadableDep = Annotated[AnimationRecord, Depends(readable_animation)]


def done_animation(rec: ReadableDep) -> AnimationRecord:
    """A readable animation whose encoding has finished (409 otherwise)."""
    if rec.status != "done" or rec.result is None:
        why = f": {rec.error}" if rec.status == "failed" and rec.error else ""
        raise ProblemError(409, f"animation {rec.id} is {rec.status}, not done{why}")
    return rec


DoneDep = Annotated[AnimationRecord, Depends(done_animation)]
