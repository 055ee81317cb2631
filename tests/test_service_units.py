"""Service building blocks without a server: settings, keys, tokens, stores, ranges."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.auth import KeyRing, TokenSigner
from service.problems import ProblemError
from service.routers.streams import _parse_range
from service.server import check_bind
from service.settings import Settings, key_id
from service.storage.blobs import LocalBlobStore
from service.storage.meta import AnimationRecord, SQLiteMetadataStore
from service.uploads import safe_filename
from tests.service_helpers import REPO, server_env


def test_settings_from_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MESHWAVE_API_KEYS", " alpha-key-1 , beta-key-22 ,")
    monkeypatch.setenv("MESHWAVE_CORS_ORIGINS", "http://a.example,http://b.example")
    monkeypatch.setenv("MESHWAVE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("MESHWAVE_WORKERS", "3")
    s = Settings()
    assert [k.get_secret_value() for k in s.api_keys] == ["alpha-key-1", "beta-key-22"]
    assert s.cors_origins == ["http://a.example", "http://b.example"]
    assert s.workers == 3 and s.data_dir == tmp_path and not s.open_mode
    assert s.database_path == tmp_path / "meshwave.sqlite3"
    assert "alpha-key-1" not in repr(s)  # secrets are not printed


def test_settings_rejected(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValidationError, match="at least 8"):
        Settings(api_keys="short")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        Settings(workers=0)
    with pytest.raises(ValidationError, match="unknown key ids"):
        Settings(api_keys="alpha-key-1", key_limits={"0000": {"max_concurrent_jobs": 1}})  # type: ignore[arg-type,dict-item]
    with pytest.raises(ValidationError, match="admin_key_ids names unknown key ids: 0000"):
        Settings(api_keys="alpha-key-1", admin_key_ids="0000")  # type: ignore[arg-type]
    ids = f" {key_id('beta-key-22')} ,"  # as the environment gives it
    admin = Settings(api_keys="alpha-key-1,beta-key-22", admin_key_ids=ids)  # type: ignore[arg-type]
    assert admin.admin_key_ids == [key_id("beta-key-22")]


def test_per_key_limits() -> None:
    kid = key_id("alpha-key-1")
    s = Settings(
        api_keys="alpha-key-1,beta-key-22",  # type: ignore[arg-type]
        key_limits={kid: {"max_concurrent_jobs": 1, "max_upload_bytes": 5000}},  # type: ignore[dict-item]
        max_upload_bytes=10_000,
        key_max_concurrent_jobs=3,
    )
    assert s.limits_for(kid) == (1, 5000)
    assert s.limits_for(key_id("beta-key-22")) == (3, 10_000)


def test_open_server_refuses_non_loopback() -> None:
    open_s = Settings()
    check_bind("127.0.0.1", open_s)
    check_bind("::1", open_s)
    for host in ("0.0.0.0", "::", "192.168.1.10"):
        with pytest.raises(SystemExit, match="refusing"):
            check_bind(host, open_s)
    check_bind("0.0.0.0", Settings(api_keys="alpha-key-1"))  # type: ignore[arg-type]


def test_server_process_exits_on_bad_start(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "service.server", "--data-dir", str(tmp_path)]
    r = subprocess.run([*cmd, "--host", "0.0.0.0", "--port", "1"], cwd=REPO, env=server_env(),
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode != 0 and "refusing to listen on '0.0.0.0' without API keys" in r.stderr
    r = subprocess.run(cmd, cwd=REPO, env=server_env(job_timeout_s="-1"), capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    assert r.returncode != 0 and "invalid settings" in r.stderr
    assert "MESHWAVE_JOB_TIMEOUT_S=-1" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([*cmd, "--workers", "0"], cwd=REPO, env=server_env(), capture_output=True,
                       text=True, timeout=60)  # fmt: skip
    # a command-line value is named as the argument, not blamed on the environment
    assert r.returncode != 0 and "--workers=0" in r.stderr and "MESHWAVE_" not in r.stderr


def test_keyring() -> None:
    ring = KeyRing(Settings(api_keys="alpha-key-1,beta-key-22"))  # type: ignore[arg-type]
    assert ring.match("beta-key-22") == key_id("beta-key-22")
    assert ring.match("beta-key-2") is None and ring.match("") is None and ring.match(None) is None
    assert KeyRing(Settings()).open


def test_read_tokens() -> None:
    signer = TokenSigner(b"s" * 32, ttl_s=60)
    token, expires = signer.issue("abc", now=1000.0)
    assert expires == 1060
    assert signer.check("abc", token, now=1059.0)
    assert not signer.check("abc", token, now=1061.0)  # expired
    assert not signer.check("abd", token, now=1000.0)  # another animation
    assert not signer.check("abc", token[:-1] + ("A" if token[-1] != "A" else "B"), now=1000.0)
    forged_expiry = f"{expires + 10**6}.{token.split('.', 1)[1]}"
    assert not signer.check("abc", forged_expiry, now=1000.0)
    assert not TokenSigner(b"t" * 32, 60).check("abc", token, now=1000.0)
    assert not signer.check("abc", "garbage")


def _rec(i: int, owner: str = "k") -> AnimationRecord:
    return AnimationRecord(id=f"a{i}", owner=owner, public=False, params={"levels": 2},
                           inputs=[], created_at=1000.0 + i)  # fmt: skip


def test_sqlite_store_segments_and_an_older_file_gets_the_columns(tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "old.sqlite3"
    with sqlite3.connect(path) as conn:  # the table as the first release made it
        conn.execute(
            "CREATE TABLE animations (id TEXT PRIMARY KEY, owner TEXT NOT NULL, public INTEGER "
            "NOT NULL, params TEXT NOT NULL, inputs TEXT NOT NULL, status TEXT NOT NULL, "
            "progress REAL NOT NULL DEFAULT 0, error TEXT, attempts INTEGER NOT NULL DEFAULT 0, "
            "worker_pid INTEGER, result TEXT, created_at REAL NOT NULL, updated_at REAL NOT "
            "NULL, started_at REAL, finished_at REAL)"
        )
        conn.execute(
            "INSERT INTO animations VALUES ('old', 'k', 0, '{}', '[]', 'queued', 0, NULL, 0, "
            "NULL, NULL, 1.0, 1.0, NULL, NULL)"
        )
    store = SQLiteMetadataStore(path)
    store.init()
    old = store.get("old")
    assert old is not None and old.segments_done is None and old.segments_total is None
    rec = store.start("old", "w1", "m1", 30.0)
    assert rec is not None and rec.id == "old" and rec.lease_holder == "w1"
    store.set_segments("old", 2, 5)
    got = store.get("old")
    assert got is not None and (got.segments_done, got.segments_total) == (2, 5)
    again = store.start("old", "w2", "m1", 30.0)  # redelivered: started again, no segments
    assert again is not None and again.segments_done is None and again.attempts == 2
    assert store.get("old").segments_done is None  # type: ignore[union-attr]
    store.close()


def test_sqlite_store_job_lifecycle(tmp_path: Path) -> None:
    store = SQLiteMetadataStore(tmp_path / "m.sqlite3")
    store.init()
    for i in range(3):
        store.create(_rec(i))
    assert store.count_active("k") == 3 and store.count_queued() == 3
    first = store.start("a0", "w", "m0", 30.0)
    assert store.count_queued() == 2
    assert first is not None and first.id == "a0" and first.attempts == 1
    assert store.get("a0").status == "running"  # type: ignore[union-attr]
    store.set_progress("a0", 0.5)
    assert store.get("a0").progress == 0.5  # type: ignore[union-attr]
    assert not store.finish("a1", {"x": 1})  # not running: refused
    assert store.finish("a0", {"x": 1})
    assert store.get("a0").result == {"x": 1}  # type: ignore[union-attr]
    assert not store.fail("a0", "late")  # done stays done
    items, total = store.page(0, 2)
    assert total == 3 and [r.id for r in items] == ["a2", "a1"]
    store.create(_rec(7, owner="other"))
    assert [r.id for r in store.page(0, 10, "other")[0]] == ["a7"]
    assert store.page(0, 10, "other")[1] == 1 and store.page(0, 10, "k")[1] == 3
    assert store.page(0, 10, "nobody") == ([], 0)
    assert store.page(0, 10)[1] == 4
    assert store.delete("a2") and not store.delete("a2")
    store.close()


def test_blob_store_atomic(tmp_path: Path) -> None:
    blobs = LocalBlobStore(tmp_path / "b")
    blobs.init()
    with blobs.writer("animations/x/stream.mwv") as fh:
        fh.write(b"0123456789" * 10_000)
    assert blobs.size("animations/x/stream.mwv") == 100_000
    assert b"".join(blobs.read("animations/x/stream.mwv", 5, 7)) == b"5678901"
    assert len(b"".join(blobs.read("animations/x/stream.mwv", 99_990))) == 10
    with pytest.raises(RuntimeError), blobs.writer("animations/y/stream.mwv") as fh:
        fh.write(b"partial")
        raise RuntimeError("crash mid-write")
    assert not blobs.exists("animations/y/stream.mwv")
    assert [p for p in (tmp_path / "b" / ".tmp").rglob("*") if p.is_file()] == []
    blobs.close()
    assert list((tmp_path / "b" / ".tmp").iterdir()) == []
    for bad in ("../x", "a//b", "/abs", "a/./b", ""):
        with pytest.raises(ValueError):
            blobs.exists(bad)
    blobs.delete_prefix("animations/x")
    assert not blobs.exists("animations/x/stream.mwv")


def test_parse_range() -> None:
    assert _parse_range("bytes=0-9", 100) == (0, 10)
    assert _parse_range("bytes=90-", 100) == (90, 100)
    assert _parse_range("bytes=-10", 100) == (90, 100)
    assert _parse_range("bytes=-1000", 100) == (0, 100)
    assert _parse_range("bytes=50-1000", 100) == (50, 100)
    assert _parse_range("bytes=0-1,5-6", 100) is None  # multi-range: whole body
    assert _parse_range("items=0-1", 100) is None
    for bad in ("bytes=100-", "bytes=9-3", "bytes=-0"):
        with pytest.raises(ProblemError) as err:
            _parse_range(bad, 100)
        assert err.value.status == 416


def test_safe_filename() -> None:
    assert safe_filename("../../etc/passwd", 0) == "passwd"
    assert safe_filename("C:\\frames\\f1.obj", 0) == "f1.obj"
    assert safe_filename("..", 3) == "upload-3"
    assert safe_filename("a\x00b\n.obj", 0) == "ab.obj"
    long = safe_filename("x" * 300 + ".obj", 0)
    assert len(long) <= 128 and long.endswith(".obj")


def test_store_timestamps_monotone(tmp_path: Path) -> None:
    store = SQLiteMetadataStore(tmp_path / "m.sqlite3")
    store.init()
    rec = _rec(0)
    rec.created_at = time.time()
    store.create(rec)
    store.start("a0", "w", "m0", 30.0)
    store.fail("a0", "boom")
    got = store.get("a0")
    assert got is not None and got.finished_at is not None and got.finished_at >= rec.created_at
    assert got.error == "boom" and got.worker_pid is None


def test_start_recovers_jobs_and_removes_orphan_blobs(tmp_path: Path) -> None:
    from service.app import start_services, stop_services

    settings = Settings(data_dir=tmp_path, workers=1)
    store = SQLiteMetadataStore(settings.database_path)
    store.init()
    rec = _rec(0)
    rec.inputs = [{"role": "frame", "key": "animations/a0/upload/f.obj", "filename": "f.obj"}]
    store.create(rec)
    store.start("a0", "dead-server", "m0", 0.0)  # was running when the server died
    store.close()
    blobs = LocalBlobStore(tmp_path / "blobs")
    blobs.init()
    with blobs.writer("animations/a0/upload/f.obj") as fh:
        fh.write(b"not an obj")
    with blobs.writer("animations/orphan/upload/x.obj") as fh:
        fh.write(b"left behind by a crash before the record was written")
    services = start_services(settings)
    try:
        assert blobs.children("animations") == ["a0"]
        deadline = time.monotonic() + 60
        while services.store.get("a0").status in ("queued", "running"):  # type: ignore[union-attr]
            assert time.monotonic() < deadline
            time.sleep(0.05)
        got = services.store.get("a0")
        assert got is not None and got.status == "failed" and got.attempts == 2
        assert "empty mesh" in (got.error or "")  # re-run, and failed with the reader's message
    finally:
        stop_services(services)
