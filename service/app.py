"""The FastAPI application factory (importing this module has no side effects)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute

from service import problems
from service.auth import KeyRing, TokenSigner, load_secret
from service.cache import StreamCache
from service.deps import Services
from service.docs import mount_docs
from service.jobs.runner import build_runner
from service.ratelimit import RateLimit
from service.refusals import DrainRefusedBodies
from service.routers import animations, health, pages, streams
from service.settings import Settings
from service.storage import keys, open_blob_store
from service.storage.blobs import LocalBlobStore
from service.storage.scratch import close_scratch, open_scratch
from service.storage.sql import MetadataUnavailable, open_metadata_store

log = logging.getLogger("meshwave.service")

API_VERSION = "1.0.0"


def operation_id(route: APIRoute) -> str:
    """Stable operation ids: `<tag>-<function name>`."""
    return f"{route.tags[0]}-{route.name}" if route.tags else route.name


def build_services(settings: Settings) -> Services:
    """The services `settings` name, opened but not started: the metadata store, the blob
    store (local files, or S3 for `MESHWAVE_BLOB_URL=s3://...`), this process's scratch
    directory and the job runner."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    scratch = open_scratch(settings.scratch_path)
    try:
        blobs = open_blob_store(settings.blob_url, settings.data_dir / "blobs", scratch)
        store = open_metadata_store(settings.database_url, settings.database_path)
        runner = build_runner(settings, store, blobs, scratch)
    except BaseException:
        close_scratch(scratch)
        raise
    return Services(
        settings=settings,
        store=store,
        blobs=blobs,
        runner=runner,
        keys=KeyRing(settings),
        tokens=TokenSigner(load_secret(settings), settings.token_ttl_s),
        cache=StreamCache(settings.stream_cache_bytes),
        scratch=scratch,
    )


def _recover(services: Services) -> None:
    """After a restart of the embedded server: remove the blobs of uploads whose record was
    never written (a crash between the two). Jobs interrupted by a crash are not recovered
    here: their queue leases lapse and the queue delivers them again (service/jobs/queue.py;
    a job started `MAX_ATTEMPTS` times is then failed with the reason)."""
    store, blobs = services.store, services.blobs
    embedded = services.settings.database_url is None and isinstance(blobs, LocalBlobStore)
    if embedded:  # one API process owns the directory: no upload of another API process
        # can be in flight between its blobs and its record
        for anim_id in blobs.children(keys.ROOT):
            if store.get(anim_id) is None:
                log.warning("removing blobs of unknown animation %s", anim_id)
                blobs.delete_prefix(keys.animation_prefix(anim_id))


def start_services(settings: Settings) -> Services:
    """Build the services, remove orphaned uploads and start the job runner."""
    services = build_services(settings)
    try:
        _recover(services)
        services.runner.start()
    except BaseException:
        stop_services(services)
        raise
    return services


def stop_services(services: Services) -> None:
    services.runner.stop()
    for part in (services.store, services.blobs):
        close = getattr(part, "close", None)
        if close is not None:
            close()
    close_scratch(services.scratch)


def _problem_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    """Document validation errors as problem+json like every other error."""
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    comps["Problem"] = problems.Problem.model_json_schema(
        ref_template="#/components/schemas/{model}"
    )
    comps.pop("HTTPValidationError", None)
    comps.pop("ValidationError", None)
    for path in schema.get("paths", {}).values():
        for op in path.values():
            resp = op.get("responses", {})
            if "422" in resp:
                resp["422"] = {
                    "description": "Unprocessable Content",
                    "content": {
                        problems.PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}
                    },
                }
    return schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; storage and workers start in its lifespan, not here."""
    settings = settings if settings is not None else Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        services = start_services(settings)
        app.state.services = services
        try:
            yield
        finally:
            app.state.services = None
            stop_services(services)

    app = FastAPI(
        title="meshwave",
        version=API_VERSION,
        description="Upload mesh animations, encode them in worker processes and stream them "
        "progressively: the coarse low-frame-rate level first, then each detail level.",
        generate_unique_id_function=operation_id,
        lifespan=lifespan,
        docs_url=None,  # mount_docs: Swagger UI from the package's files, not a CDN
        redoc_url=None,  # ReDoc only loads from a CDN: not offered
    )
    app.state.services = None
    problems.install(app)

    @app.exception_handler(MetadataUnavailable)
    async def _metadata_down(request: Request, exc: MetadataUnavailable) -> JSONResponse:
        log.warning("metadata database unavailable: %s", exc)
        return problems.problem_response(
            request,
            503,
            "the metadata database is unavailable right now; retry shortly",
            headers={"Retry-After": "2"},
        )

    app.add_middleware(RateLimit, settings=settings)  # 429 + Retry-After per key (inside drain)
    app.add_middleware(DrainRefusedBodies)  # refusals readable before the body is read
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Range", "If-None-Match", "If-Range", "Content-Type"],
            expose_headers=["ETag", "Content-Range", "Content-Length", "Accept-Ranges"],
        )
    app.include_router(health.router)
    app.include_router(animations.router)
    app.include_router(streams.router)
    mount_docs(app)
    pages.mount_web(app)  # index, player, /web/ assets (not in the OpenAPI document)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _problem_openapi(
                get_openapi(
                    title=app.title,
                    version=app.version,
                    description=app.description,
                    routes=app.routes,
                )
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
