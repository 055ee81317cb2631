"""Tenancy: each animation belongs to the key that uploaded it. Another tenant's key finds
nothing (404, as for an unknown id) on every route; admin keys see everything; read tokens
grant one animation and nothing else. A real server process and the real codec."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from service.auth import TokenSigner
from service.settings import key_id
from tests.service_helpers import (
    KEY,
    OTHER_KEY,
    Server,
    grid_animation,
    needs_codec,
    obj_frames,
    running_server,
    upload,
    wait_job,
)

pytestmark = needs_codec
ADMIN_KEY = "service-test-admin-0003"
SECRET = "tenancy-test-token-secret"
TTL_S = 3600
READ_ROUTES = ("", "/manifest", "/levels/0", "/bitstream", "/decoded?format=pc2")


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(
        tmp_path_factory.mktemp("tenancy") / "data",
        workers=1,
        api_keys=f"{KEY},{OTHER_KEY},{ADMIN_KEY}",
        admin_key_ids=key_id(ADMIN_KEY),
        token_secret=SECRET,
        token_ttl_s=str(TTL_S),
    ) as s:
        yield s


@pytest.fixture(scope="module")
def clients(srv: Server) -> Iterator[dict[str, httpx.Client]]:
    with (
        srv.client(KEY) as a,
        srv.client(OTHER_KEY) as b,
        srv.client(ADMIN_KEY) as admin,
        srv.client(None) as anon,
    ):
        yield {"a": a, "b": b, "admin": admin, "anon": anon}


def _encoded(client: httpx.Client, seed: int, **fields: Any) -> dict[str, Any]:
    r = upload(client, obj_frames(grid_animation(nx=4, ny=5, frames=6, seed=seed)),
               levels=1, kg=2.0, **fields)  # fmt: skip
    assert r.status_code == 202, r.text
    created: dict[str, Any] = r.json()
    assert wait_job(client, created["id"])["status"] == "done"
    return created


@pytest.fixture(scope="module")
def anims(clients: dict[str, httpx.Client]) -> dict[str, dict[str, Any]]:
    """Tenant A: two private animations and a public one; tenant B: one private."""
    a, b = clients["a"], clients["b"]
    return {
        "p1": _encoded(a, 1),
        "p2": _encoded(a, 2),
        "pub": _encoded(a, 3, public=True),
        "b1": _encoded(b, 4),
    }


def _problem(r: httpx.Response, status: int, needle: str = "") -> None:
    assert r.status_code == status, (r.request.url, r.status_code, r.text)
    assert r.headers["content-type"].startswith("application/problem+json")
    assert needle in r.json()["detail"], r.json()


def _ids(client: httpx.Client) -> tuple[set[str], int]:
    body = client.get("/v1/animations", params={"limit": 200}).json()
    return {x["id"] for x in body["data"]}, int(body["count"])


def test_another_tenant_finds_nothing(
    clients: dict[str, httpx.Client], anims: dict[str, dict[str, Any]]
) -> None:
    a, b = clients["a"], clients["b"]
    p1 = anims["p1"]["id"]
    unknown = "x" * len(p1)
    for path in READ_ROUTES:
        _problem(b.get(f"/v1/animations/{p1}{path}"), 404, "no animation")
        # the same answer as an id that does not exist: nothing tells the two apart
        theirs = b.get(f"/v1/animations/{p1}{path}").json()
        none = b.get(f"/v1/animations/{unknown}{path}").json()
        assert theirs["detail"].replace(p1, "ID") == none["detail"].replace(unknown, "ID")
        assert a.get(f"/v1/animations/{p1}{path}").status_code == 200, path
    _problem(b.delete(f"/v1/animations/{p1}"), 404, "no animation")
    _problem(b.delete(f"/v1/animations/{anims['pub']['id']}"), 404)  # public: read, not delete
    assert a.get(f"/v1/animations/{p1}").json()["status"] == "done"  # still there
    ids_b, count_b = _ids(b)
    assert ids_b == {anims["b1"]["id"]} and count_b == 1
    ids_a, count_a = _ids(a)
    assert ids_a == {anims[k]["id"] for k in ("p1", "p2", "pub")} and count_a == 3
    page = b.get("/v1/animations", params={"limit": 1, "offset": 1}).json()
    assert page["data"] == [] and page["count"] == 1
    # the other way round as well
    _problem(a.get(f"/v1/animations/{anims['b1']['id']}/manifest"), 404)


def test_public_animation_readable_by_every_tenant(
    clients: dict[str, httpx.Client], anims: dict[str, dict[str, Any]]
) -> None:
    pub = anims["pub"]["id"]
    for who in ("b", "anon"):
        for path in READ_ROUTES:
            assert clients[who].get(f"/v1/animations/{pub}{path}").status_code == 200, (who, path)
    assert pub not in _ids(clients["b"])[0]  # readable, but not B's: not in B's list


def test_admin_key_sees_and_deletes_everything(
    srv: Server, clients: dict[str, httpx.Client], anims: dict[str, dict[str, Any]]
) -> None:
    admin = clients["admin"]
    ids, count = _ids(admin)
    assert {x["id"] for x in anims.values()} <= ids and count >= 4
    for path in READ_ROUTES:
        assert admin.get(f"/v1/animations/{anims['b1']['id']}{path}").status_code == 200
    extra = _encoded(clients["b"], 5)
    assert admin.delete(f"/v1/animations/{extra['id']}").status_code == 204
    _problem(clients["b"].get(f"/v1/animations/{extra['id']}"), 404)
    assert not (srv.data_dir / "blobs/animations" / extra["id"]).exists()


def test_read_tokens_grant_one_animation(
    clients: dict[str, httpx.Client], anims: dict[str, dict[str, Any]]
) -> None:
    anon, b = clients["anon"], clients["b"]
    p1, p2 = anims["p1"], anims["p2"]
    token = p1["read_token"]
    signer = TokenSigner(SECRET.encode(), TTL_S)
    expired, _ = signer.issue(p1["id"], now=time.time() - TTL_S - 60)
    exp_text, _, sig = token.partition(".")
    altered_sig = f"{exp_text}.{sig[:-3]}{'AAA' if not sig.endswith('AAA') else 'BBB'}"
    later = f"{int(exp_text) + 100}.{sig}"  # a later expiry under the old signature
    for path in READ_ROUTES:
        url = f"/v1/animations/{p1['id']}{path}"
        assert anon.get(url, params={"token": token}).status_code == 200, path
        assert anon.get(url, headers={"Authorization": f"Bearer {token}"}).status_code == 200
        # another tenant's key together with the owner's token: the token grants the read
        assert b.get(url, params={"token": token}).status_code == 200, path
        for bad in (p2["read_token"], expired, altered_sig, later, "123.abc", "garbage"):
            _problem(anon.get(url, params={"token": bad}), 403, "invalid or has expired")
        _problem(b.get(url, params={"token": p2["read_token"]}), 404)  # key: no leak, 404
        _problem(anon.get(url), 401, "send an API key or its read token")
    # without a valid token, an unknown id looks exactly like a private one
    unknown = "y" * len(p1["id"])
    _problem(anon.get(f"/v1/animations/{unknown}"), 401, "private or does not exist")
    _problem(anon.get(f"/v1/animations/{unknown}", params={"token": token}), 403)
    # a token does not let anyone list or delete
    _problem(anon.get("/v1/animations", headers={"Authorization": f"Bearer {token}"}), 401)
    _problem(anon.delete(f"/v1/animations/{p1['id']}", params={"token": token}), 401)
    r = anon.delete(f"/v1/animations/{p1['id']}", headers={"Authorization": f"Bearer {token}"})
    _problem(r, 401)
    assert clients["a"].get(f"/v1/animations/{p1['id']}").status_code == 200
