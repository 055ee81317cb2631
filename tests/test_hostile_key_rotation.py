"""API key rotation on a real server (SECURITY.md): a new key mapped to the old key's tenant
(`MESHWAVE_KEY_OWNERS`) reads and deletes what the old key uploaded; the old key, once removed,
is refused; read tokens issued before survive the restarts."""

from __future__ import annotations

import json
from pathlib import Path

from service.settings import key_id
from tests.service_helpers import (
    KEY,
    OTHER_KEY,
    Server,
    grid_animation,
    needs_codec,
    obj_frames,
    server_env,
    upload,
    wait_job,
)

pytestmark = needs_codec

OLD, NEW = KEY, "rotated-key-0003"


def test_rotating_a_key_keeps_its_tenant(tmp_path: Path) -> None:
    srv = Server(data_dir=tmp_path / "data", env=server_env(api_keys=f"{OLD},{OTHER_KEY}"))
    srv.start()
    try:
        with srv.client(OLD) as c:
            r = upload(c, obj_frames(grid_animation(6, 8, frames=8)), kg=2.0, levels=2)
            assert r.status_code == 202, r.text
            aid, token = r.json()["id"], r.json()["read_token"]
            assert wait_job(c, aid)["status"] == "done"

        # step 1: both keys, the new one acting as the old one's tenant
        owners = json.dumps({key_id(NEW): key_id(OLD)})
        srv.env = server_env(api_keys=f"{OLD},{NEW},{OTHER_KEY}", key_owners=owners)
        srv.restart()
        for key in (OLD, NEW):
            with srv.client(key) as c:
                assert [a["id"] for a in c.get("/v1/animations").json()["data"]] == [aid]
                assert c.get(f"/v1/animations/{aid}/levels/0").status_code == 200
        with srv.client(OTHER_KEY) as c:  # another tenant still sees nothing
            assert c.get(f"/v1/animations/{aid}").status_code == 404

        # step 2: the old key removed; the mapping stays
        srv.env = server_env(api_keys=f"{NEW},{OTHER_KEY}", key_owners=owners)
        srv.restart()
        with srv.client(OLD) as c:
            r = c.get(f"/v1/animations/{aid}")
            assert r.status_code in (401, 403), r.text
        with srv.client(None) as c:  # the read token issued at upload still reads
            assert c.get(f"/v1/animations/{aid}/levels/0", params={"token": token}).status_code \
                == 200
        with srv.client(NEW) as c:
            assert c.get(f"/v1/animations/{aid}").json()["status"] == "done"
            assert c.delete(f"/v1/animations/{aid}").status_code == 204
            assert c.get(f"/v1/animations/{aid}").status_code == 404
    finally:
        srv.stop()


def test_key_owners_must_name_configured_keys(tmp_path: Path) -> None:
    import pytest
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="key_owners names unknown key ids"):
        Settings(api_keys=[NEW], key_owners={key_id(OLD): key_id(NEW)})  # type: ignore[list-item]
    s = Settings(api_keys=[NEW], key_owners={key_id(NEW): key_id(OLD)},  # type: ignore[list-item]
                 key_limits={key_id(OLD): {"max_concurrent_jobs": 1}})  # type: ignore[dict-item]
    assert s.limits_for(key_id(OLD))[0] == 1
