"""The browser pages: the index (`GET /`), the player (`GET /v1/animations/{id}/player`), a
shareable player link with a fresh read token, and the web ES modules under `/web/`.

Everything a page needs is served from the installed package (three.js is vendored under
`web/vendor/three/`): nothing is fetched from another origin at run time. The pages are static
HTML; they read the animation id and the read token from their own URL and call the JSON API.
"""

from __future__ import annotations

import logging
import site
import sys
from pathlib import Path
from urllib.parse import quote

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from service.deps import KeyDep, ReadableDep, ServicesDep
from service.problems import ProblemError

log = logging.getLogger("meshwave.service")

THREE_VERSION = "0.187.0"
"""The vendored three.js (web/vendor/three/README.md)."""
WEB_SUBDIRS = ("src", "vendor", "pages")
"""The parts of `web/` served under `/web/` (not its tests, benchmarks or package files)."""


def find_web_root() -> Path | None:
    """The `web/` folder: next to the `service` package in a checkout (or an editable
    install), else where the wheel put its data files (`<prefix>/share/meshwave/web`)."""
    candidates = [Path(__file__).resolve().parents[2] / "web"]
    prefixes = [sys.prefix, site.USER_BASE or ""]
    candidates += [Path(p) / "share" / "meshwave" / "web" for p in prefixes if p]
    for path in candidates:
        if (path / "pages" / "player.html").is_file():
            return path
    return None


_ROOT = find_web_root()


def web_root() -> Path:
    """The `web/` folder, or a 503 problem when the package was installed without it."""
    if _ROOT is None:
        raise ProblemError(503, "the web pages are not installed (web/ is missing)")
    return _ROOT


router = APIRouter(tags=["pages"], include_in_schema=False)
_HTML_HEADERS = {"Cache-Control": "no-cache"}


@router.get("/")
async def index_page() -> FileResponse:
    """The index: the caller's animations, an upload form and links to each player."""
    return FileResponse(web_root() / "pages" / "index.html", headers=_HTML_HEADERS)


@router.get("/v1/animations/{id}/player")
async def player_page(rec: ReadableDep) -> FileResponse:
    """The player page of a readable animation (`?token=` for a private one)."""
    return FileResponse(web_root() / "pages" / "player.html", headers=_HTML_HEADERS)


@router.get("/v1/animations/{id}/player_link")
async def player_link(rec: ReadableDep, services: ServicesDep, _: KeyDep) -> JSONResponse:
    """A shareable player URL: with a fresh read token for a private animation (key needed)."""
    url = f"/v1/animations/{rec.id}/player"
    body: dict[str, object] = {"url": url, "public": rec.public}
    if not rec.public:
        token, expires = services.tokens.issue(rec.id)
        body.update(url=f"{url}?token={quote(token, safe='')}", token=token, expires=expires)
    return JSONResponse(body, headers={"Cache-Control": "no-store"})


def mount_web(app: FastAPI) -> None:
    """Register the pages and serve `web/{src,vendor,pages}` under `/web/` as static files."""
    app.include_router(router)
    root = _ROOT
    if root is None:
        log.warning("web/ (pages, player modules, three.js) not found: the pages answer 503")
        return
    for sub in WEB_SUBDIRS:
        app.mount(f"/web/{sub}", StaticFiles(directory=root / sub, check_dir=False), f"web-{sub}")
