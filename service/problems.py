"""Errors as RFC 9457 problem details (`application/problem+json`)."""

from __future__ import annotations

import logging
import sqlite3
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("meshwave.service")


class Problem(BaseModel):
    """A problem details object."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, Any]] | None = None
    """Per-field problems of a request that failed validation."""


class ProblemError(Exception):
    """Raise to answer with a problem details response."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = headers


STORAGE_RETRY_S = 30
"""Retry-After of a storage refusal, seconds."""


def storage_problem(exc: BaseException) -> ProblemError | None:
    """The answer for a storage failure `exc` (None when it is not one; see
    `service.storage.blobs.storage_failure`): the server's disk full -> 507 Insufficient
    Storage; its data directory read-only or failing, or the object store unreachable or
    refusing -> 503; both with Retry-After."""
    from service.storage.blobs import storage_failure

    found = storage_failure(exc)
    if found is None:
        return None
    status, reason = found
    return ProblemError(
        status, f"{reason} right now; nothing was stored, retry later",
        {"Retry-After": str(STORAGE_RETRY_S)},
    )  # fmt: skip


def problem_response(
    request: Request,
    status: int,
    detail: str,
    headers: dict[str, str] | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> JSONResponse:
    body = Problem(
        title=HTTPStatus(status).phrase,
        status=status,
        detail=detail,
        instance=request.url.path,
        errors=errors,
    )
    return JSONResponse(
        body.model_dump(exclude_none=True),
        status_code=status,
        media_type=PROBLEM_JSON,
        headers=headers,
    )


def _jsonable_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for err in exc.errors():
        out.append({"loc": [str(x) for x in err.get("loc", ())], "msg": str(err.get("msg", ""))})
    return out


def install(app: FastAPI) -> None:
    """Register the problem-details exception handlers on `app`."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.detail, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return problem_response(request, exc.status_code, detail, dict(exc.headers or {}))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _jsonable_errors(exc)
        detail = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
        return problem_response(request, 422, detail, errors=errors)

    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        found = storage_problem(exc)
        if found is None:
            log.exception("unhandled error on %s %s", request.method, request.url.path,
                          exc_info=exc)  # fmt: skip
            return problem_response(request, 500, "internal server error")
        log.warning("storage failure on %s %s: %s: %s", request.method, request.url.path,
                    type(exc).__name__, exc)  # fmt: skip
        return problem_response(request, found.status, found.detail, found.headers)

    # storage failures (the disk, the SQLite file, S3) answered inside the middleware stack,
    # so that a refused upload's body is drained first (service/refusals.py)
    app.add_exception_handler(OSError, _storage)
    app.add_exception_handler(sqlite3.Error, _storage)
    try:
        from boto3.exceptions import Boto3Error
        from botocore.exceptions import BotoCoreError, ClientError
    except ImportError:  # no S3 support installed
        pass
    else:
        for cls in (BotoCoreError, ClientError, Boto3Error):
            app.add_exception_handler(cls, _storage)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        found = storage_problem(exc)
        if found is not None:
            return await _storage(request, exc)
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(request, 500, "internal server error")


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries for the given error codes, as problem+json."""
    return {
        code: {
            "description": HTTPStatus(code).phrase,
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for code in codes
    }
