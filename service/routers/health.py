"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.deps import Services
from service.schemas import Health, Ready

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """Liveness: the process answers."""
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Ready,
    responses={503: {"model": Ready, "description": "Storage or workers unusable"}},
)
def readyz(request: Request) -> JSONResponse:
    """Readiness: metadata store and blob store writable, job supervisor alive."""
    services: Services | None = getattr(request.app.state, "services", None)
    if services is None:
        ready = Ready(
            status="unavailable", storage=False, metadata=False, workers=False, open_mode=True
        )
        return JSONResponse(ready.model_dump(), status_code=503)
    storage = services.blobs.usable()
    metadata = services.store.usable()
    workers = services.runner.usable()
    ok = storage and metadata and workers
    ready = Ready(
        status="ready" if ok else "unavailable",
        storage=storage,
        metadata=metadata,
        workers=workers,
        open_mode=services.keys.open,
    )
    return JSONResponse(ready.model_dump(), status_code=200 if ok else 503)
