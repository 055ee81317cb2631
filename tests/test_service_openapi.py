"""The committed OpenAPI document: up to date with the app, and honoured by the live server
(schemathesis, a bounded number of generated requests per operation)."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.service_helpers import (
    KEY,
    REPO,
    Server,
    grid_animation,
    needs_codec,
    obj_frames,
    running_server,
    upload,
    wait_job,
)

SPEC = REPO / "openapi" / "openapi.json"

CONTRACT = {
    ("post", "/v1/animations"): "animations-create_animation",
    ("get", "/v1/animations"): "animations-list_animations",
    ("get", "/v1/animations/{id}"): "animations-read_animation",
    ("delete", "/v1/animations/{id}"): "animations-delete_animation",
    ("get", "/v1/animations/{id}/manifest"): "streams-read_manifest",
    ("get", "/v1/animations/{id}/levels/{k}"): "streams-read_level",
    ("get", "/v1/animations/{id}/bitstream"): "streams-read_bitstream",
    ("get", "/v1/animations/{id}/head"): "streams-read_head",
    ("get", "/v1/animations/{id}/segments/{s}/units/{k}"): "streams-read_unit",
    ("get", "/v1/animations/{id}/decoded"): "streams-read_decoded",
    ("get", "/healthz"): "health-healthz",
    ("get", "/readyz"): "health-readyz",
}


def _export_module() -> Any:
    spec = importlib.util.spec_from_file_location("openapi_export", REPO / "openapi" / "export.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_committed_spec_matches_the_app() -> None:
    mod = _export_module()
    assert SPEC.read_text() == mod.render(), (
        "openapi/openapi.json drifted from the app: run `python openapi/export.py`"
    )


def test_paths_and_operation_ids_are_the_contract() -> None:
    doc = json.loads(SPEC.read_text())
    ops = {(m, p): o["operationId"] for p, item in doc["paths"].items() for m, o in item.items()}
    assert ops == CONTRACT
    # every error a route documents is problem+json
    for item in doc["paths"].values():
        for op in item.values():
            for code, resp in op["responses"].items():
                if code.startswith(("4", "5")) and code != "503":
                    assert list(resp["content"]) == ["application/problem+json"], (op, code)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(
        tmp_path_factory.mktemp("schema") / "data",
        api_keys=KEY,
        max_upload_bytes=str(1 << 20),
        key_max_concurrent_jobs="1000",
    ) as s:
        yield s


@pytest.fixture(scope="module")
def known_id(live: Server) -> str:
    """A finished animation, so generated requests also reach the 200 paths."""
    with live.client() as c:
        r = upload(c, obj_frames(grid_animation(nx=5, ny=5, frames=6)), levels=2, public=True)
        assert wait_job(c, r.json()["id"])["status"] == "done"
        return str(r.json()["id"])


@pytest.fixture(scope="module")
def api_schema(live: Server) -> Any:
    return schemathesis.openapi.from_path(SPEC)


schema = schemathesis.pytest.from_fixture("api_schema")
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


@needs_codec
@schema.parametrize()
@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
def test_live_server_honours_the_spec(case: Any, live: Server, known_id: str) -> None:
    params = case.path_parameters or {}
    if "id" in params and case.method != "DELETE":
        # half of the generated ids are replaced by a real one (chosen from the generated data)
        if int(hashlib.sha256(str(params["id"]).encode()).hexdigest(), 16) % 2 == 0:
            params["id"] = known_id
    case.call_and_validate(
        base_url=live.url, headers={"Authorization": f"Bearer {KEY}"}, checks=CHECKS
    )


@needs_codec
def test_server_still_healthy_after_fuzzing(live: Server, known_id: str) -> None:
    r = httpx.get(live.url + "/readyz", timeout=10)
    assert r.status_code == 200
    with live.client() as c:
        assert c.get(f"/v1/animations/{known_id}").json()["status"] == "done"
    assert "Traceback" not in live.log()
