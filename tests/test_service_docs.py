"""`/docs` works offline: the Swagger UI page references only assets this server serves."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

from tests.service_helpers import running_server


class _Refs(HTMLParser):
    """Every src/href attribute of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.refs += [v for k, v in attrs if k in ("src", "href") and v]


def test_docs_page_uses_only_local_assets(tmp_path: Path) -> None:
    with running_server(tmp_path / "data") as srv, srv.client(None) as client:
        r = client.get("/docs")
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/html")
        page = r.text
        # nothing loaded from another host: no absolute or protocol-relative URL at all
        assert not re.search(r"""(https?:)?//[a-z0-9.-]+\.[a-z]{2,}""", page, re.I), page
        parser = _Refs()
        parser.feed(page)
        assert len(parser.refs) == 3, parser.refs  # the script, the stylesheet, the favicon
        expected = {".js": "javascript", ".css": "text/css", ".png": "image/png"}
        for ref in parser.refs:
            assert ref.startswith("/docs/assets/"), ref
            asset = client.get(ref)
            assert asset.status_code == 200, ref
            assert expected[Path(ref).suffix] in asset.headers["content-type"], ref
        bundle = client.get("/docs/assets/swagger-ui-bundle.js")
        assert len(bundle.content) > 1_000_000 and b"SwaggerUIBundle" in bundle.content
        # the spec the page loads and the OAuth2 redirect page it names
        spec_url = re.search(r"""url:\s*['"]([^'"]+)['"]""", page)
        assert spec_url and spec_url.group(1) == "/openapi.json"
        assert client.get(spec_url.group(1)).json()["info"]["title"] == "meshwave"
        redirect = re.search(
            r"""oauth2RedirectUrl:\s*window\.location\.origin\s*\+\s*['"]([^'"]+)""", page
        )
        assert redirect and client.get(redirect.group(1)).status_code == 200
        assert client.get("/docs/assets/no-such-file.js").status_code == 404
        assert client.get("/redoc").status_code == 404  # ReDoc needs a CDN: not served
