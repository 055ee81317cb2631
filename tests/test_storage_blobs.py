"""The BlobStore contract, on local files and on S3 (a real moto server over HTTP)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from service.storage import keys
from service.storage.blobs import BlobStore, LocalBlobStore
from tests.s3_helpers import S3Server, aws_env, s3_server


@pytest.fixture(scope="module")
def s3(tmp_path_factory: pytest.TempPathFactory) -> Iterator[S3Server]:
    with s3_server(tmp_path_factory.mktemp("s3")) as srv, aws_env(srv):
        yield srv


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> BlobStore:
    if request.param == "local":
        local = LocalBlobStore(tmp_path / "blobs")
        local.init()
        return local
    from service.storage.s3 import S3BlobStore

    srv: S3Server = request.getfixturevalue("s3")
    s3 = S3BlobStore.from_url(f"s3://{srv.new_bucket()}/some/prefix", tmp_path)
    s3.init()
    return s3


DATA = bytes(range(256)) * 400  # 102 400 bytes


def test_write_read_ranges(store: BlobStore, tmp_path: Path) -> None:
    key = keys.stream_key("a1")
    with store.writer(key) as fh:
        fh.write(DATA[:50_000])
        fh.write(DATA[50_000:])
    assert store.exists(key) and store.size(key) == len(DATA)
    assert store.read_bytes(key) == DATA
    assert store.read_bytes(key, 5, 7) == DATA[5:12]
    assert store.read_bytes(key, 100_000) == DATA[100_000:]
    assert store.read_bytes(key, 0, 0) == b""
    assert b"".join(store.read(key, 1000, 70_000)) == DATA[1000:71_000]
    assert b"".join(store.read(key, len(DATA) - 10)) == DATA[-10:]
    assert b"".join(store.read(key)) == DATA
    dest = tmp_path / "copy.bin"
    store.get_file(key, dest)
    assert dest.read_bytes() == DATA
    assert not dest.with_name("copy.bin.part").exists()


def test_missing_keys_raise_file_not_found(store: BlobStore, tmp_path: Path) -> None:
    key = keys.stream_key("nope")
    assert not store.exists(key)
    with pytest.raises(FileNotFoundError):
        store.size(key)
    with pytest.raises(FileNotFoundError):
        store.read_bytes(key, 0, 10)
    with pytest.raises(FileNotFoundError):
        b"".join(store.read(key))
    with pytest.raises(FileNotFoundError):
        store.get_file(key, tmp_path / "x")
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.part").exists()


def test_failed_writer_leaves_nothing(store: BlobStore) -> None:
    key = keys.stream_key("crash")
    with pytest.raises(RuntimeError), store.writer(key) as fh:
        fh.write(b"partial" * 1000)
        raise RuntimeError("crash mid-write")
    assert not store.exists(key)
    assert store.children(keys.ROOT) == []


def test_put_file_consumes_the_source(store: BlobStore, tmp_path: Path) -> None:
    src = tmp_path / "upload.obj"
    src.write_bytes(DATA)
    key = keys.input_key("a2", "frame", "frame_1.obj")
    store.put_file(key, src)
    assert not src.exists()
    assert store.read_bytes(key) == DATA


def test_children_and_delete_prefix(store: BlobStore) -> None:
    for aid in ("b", "a", "c"):
        with store.writer(keys.input_key(aid, "frame", "f.obj")) as fh:
            fh.write(b"v 0 0 0\n")
        with store.writer(keys.input_key(aid, "mesh", "m.obj")) as fh:
            fh.write(b"v 0 0 0\n")
        with store.writer(keys.stream_key(aid)) as fh:
            fh.write(aid.encode())
    assert store.children(keys.ROOT) == ["a", "b", "c"]
    assert store.children(keys.animation_prefix("a")) == ["stream.mwv", "upload"]
    assert store.children(keys.upload_prefix("a")) == ["f.obj", "mesh"]
    store.delete_prefix(keys.upload_prefix("a"))
    assert store.children(keys.animation_prefix("a")) == ["stream.mwv"]
    store.delete_prefix(keys.animation_prefix("b"))
    assert store.children(keys.ROOT) == ["a", "c"]
    assert store.read_bytes(keys.stream_key("c")) == b"c"
    store.delete_prefix(keys.animation_prefix("never"))  # nothing there: no error
    assert store.usable()


def test_invalid_keys_refused(store: BlobStore) -> None:
    for bad in ("../x", "a//b", "/abs", "a/./b", "", "a\\b"):
        with pytest.raises(ValueError):
            store.exists(bad)


def test_presigned_url(store: BlobStore) -> None:
    key = keys.stream_key("p")
    with store.writer(key) as fh:
        fh.write(DATA)
    url = store.presigned_url(key, 60)
    if isinstance(store, LocalBlobStore):
        assert url is None
        return
    assert url is not None
    whole = httpx.get(url)  # no credentials: the URL carries them
    assert whole.status_code == 200 and whole.content == DATA
    part = httpx.get(url, headers={"Range": "bytes=100-199"})
    assert part.status_code == 206 and part.content == DATA[100:200]


def test_s3_store_unreachable_is_not_usable(tmp_path: Path, s3: S3Server) -> None:
    from service.storage.s3 import S3BlobStore

    store = S3BlobStore.from_url("s3://no-such-bucket-here", tmp_path)
    with pytest.raises(RuntimeError, match="no-such-bucket-here"):
        store.init()
    assert not store.usable()
    assert os.environ["AWS_ENDPOINT_URL"] == s3.endpoint


def test_key_layout() -> None:
    assert keys.stream_key("x") == "animations/x/stream.mwv"
    assert keys.input_key("x", "frame", "f.obj") == "animations/x/upload/f.obj"
    assert keys.input_key("x", "mesh", "f.obj") == "animations/x/upload/mesh/f.obj"
    assert keys.decoded_key("x", 2, True, ".glb") == "animations/x/decoded/L2-full.glb"
    assert keys.stream_key("x").startswith(keys.animation_prefix("x") + "/")
    assert keys.upload_prefix("x").startswith(keys.animation_prefix("x") + "/")
    with pytest.raises(ValueError):
        keys.input_key("x", "texture", "t.png")


def test_local_store_shared_by_processes(tmp_path: Path) -> None:
    """A second process opening the same directory keeps the first one's temp files; a dead
    process's temp directory is removed by the next one."""
    import subprocess
    import sys

    first = LocalBlobStore(tmp_path / "b")
    first.init()
    ctx = first.writer(keys.stream_key("a"))
    fh = ctx.__enter__()
    fh.write(b"in flight")
    code = (
        "from pathlib import Path; from service.storage.blobs import LocalBlobStore; "
        f"s = LocalBlobStore(Path({str(tmp_path / 'b')!r})); s.init(); "
        "c = s.writer('animations/b/stream.mwv'); w = c.__enter__(); w.write(b'x'); w.flush(); "
        "import os; os._exit(0)"  # dies with its temp file in place
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])
    second = LocalBlobStore(tmp_path / "b")
    second.init()  # removes the dead process's directory, not the live one's
    ctx.__exit__(None, None, None)
    assert first.read_bytes(keys.stream_key("a")) == b"in flight"
    assert not second.exists(keys.stream_key("b"))
    live = sorted(p.name for p in (tmp_path / "b" / ".tmp").iterdir())
    assert len(live) == 2 and all(n.startswith(f"p{os.getpid()}-") for n in live)
    first.close()
    second.close()
    assert list((tmp_path / "b" / ".tmp").iterdir()) == []
