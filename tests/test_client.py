"""service.client.Client against a real `meshwave serve` process on loopback, real codec."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.test_client_support import (
    API_KEY,
    Server,
    frame_paths,
    require_stack,
    run_server,
    write_obj_frames,
)

FRAMES = 17


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    require_stack()
    with run_server(tmp_path_factory.mktemp("data")) as srv:
        yield srv


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], np.ndarray]:
    folder = tmp_path_factory.mktemp("frames")
    pos = write_obj_frames(folder, frames=FRAMES)
    return frame_paths(folder), pos


@pytest.fixture(scope="module")
def done(server: Server, frames: tuple[list[Path], np.ndarray]) -> dict[str, Any]:
    """One private animation uploaded and encoded; its upload/wait callbacks recorded."""
    from service.client import Client

    paths, _ = frames
    sent: list[tuple[int, int]] = []
    job: list[float] = []
    with Client(server.url, api_key=API_KEY) as c:
        up = c.upload(paths, kg=0.5, levels=3, progress=lambda a, b: sent.append((a, b)))
        st = c.wait(up.id, timeout=60, progress=job.append)
    return {"up": up, "status": st, "sent": sent, "job": job}


def test_upload_reports_bytes_and_wait_reports_progress(
    done: dict[str, Any], frames: tuple[list[Path], np.ndarray]
) -> None:
    paths, _ = frames
    total = sum(p.stat().st_size for p in paths)
    sent = done["sent"]
    assert sent[-1] == (total, total)
    counts = [a for a, _ in sent]
    assert counts == sorted(counts) and all(b == total for _, b in sent)
    # Streamed from disk in chunks (httpx reads 64 KiB at a time), not one read per file.
    assert max(b - a for a, b in zip([0, *counts], counts, strict=False)) <= 64 * 1024
    job = done["job"]
    assert job and job[-1] == 1.0 and all(0.0 <= f <= 1.0 for f in job)
    assert job == sorted(job)


def test_upload_streams_big_files_in_chunks(server: Server, tmp_path: Path) -> None:
    from service.client import Client

    write_obj_frames(tmp_path, frames=3, n=60)  # ~3600 vertices: > 64 KiB per file
    paths = frame_paths(tmp_path)
    sizes = [p.stat().st_size for p in paths]
    assert min(sizes) > 2 * 64 * 1024
    sent: list[int] = []
    with Client(server.url, api_key=API_KEY) as c:
        up = c.upload(paths, levels=1, progress=lambda a, _b: sent.append(a))
        st = c.wait(up.id, timeout=60)
    steps = [b - a for a, b in zip([0, *sent], sent, strict=False) if b > a]
    assert sent[-1] == sum(sizes)
    assert len(steps) >= sum(-(-s // (64 * 1024)) for s in sizes)  # >= one read per 64 KiB
    assert max(steps) <= 64 * 1024
    assert st["vertices"] == 3600 and st["frames"] == 3


def test_status_when_done(done: dict[str, Any]) -> None:
    st = done["status"]
    assert st["status"] == "done" and st["id"] == done["up"].id
    assert st["frames"] == FRAMES and st["vertices"] == 81
    assert st["levels"] == 3 and st["bytes"] > 0
    assert st["kg"] is not None and st["bpvf"] > 0
    assert done["up"].read_token  # private upload: the server hands out a read token


def test_levels_concatenate_to_bitstream_and_decode(server: Server, done: dict[str, Any]) -> None:
    from codec.coder import decode
    from codec.container import read_stream_info
    from service.client import Client

    aid = done["up"].id
    with Client(server.url, api_key=API_KEY) as c:
        man = c.manifest(aid)
        parts = [c.fetch_level(aid, k) for k in range(len(man["levels"]))]
        whole = c.bitstream(aid)
    # format 1.2: the levels are the (one) segment's quality layers
    assert len(man["levels"]) == len(man["segments"][0]["units"]) >= 2
    assert b"".join(parts) == whole
    assert len(whole) == done["status"]["bytes"]
    info = read_stream_info(whole)
    assert [(lv.offset, lv.length) for lv in info.levels] == [
        (lv["offset"], lv["length"]) for lv in man["levels"]
    ]
    assert decode(whole).frames == FRAMES


def test_fetch_progressive_decodes_every_prefix(
    server: Server, done: dict[str, Any], frames: tuple[list[Path], np.ndarray]
) -> None:
    from codec.coder import decode
    from codec.metrics import kg_error
    from service.client import Client, LevelTiming

    _, pos = frames
    aid = done["up"].id
    seen: list[tuple[int, int]] = []
    timings: list[LevelTiming] = []
    with Client(server.url, api_key=API_KEY) as c:
        man = c.manifest(aid)
        data = c.fetch_progressive(aid, lambda k, a: seen.append((k, a.frames)), timings=timings)
    assert [k for k, _ in seen] == list(range(len(man["levels"])))
    assert [f for _, f in seen] == [lv["frames"] for lv in man["levels"]]
    # format 1.2: the levels are quality layers, each prefix decodes every frame
    assert {f for _, f in seen} == {FRAMES}
    assert [t.bytes for t in timings] == [lv["length"] for lv in man["levels"]]
    kgs = [t.kg for t in timings]
    assert kgs == [u["kg"] for u in man["segments"][0]["units"]]
    known = [k for k in kgs if k is not None]
    assert len(known) == len(kgs) and known == sorted(known, reverse=True)  # (measured)
    assert all(t.decoded_s >= t.received_s > 0 for t in timings)
    anim = decode(data)
    assert anim.frames == FRAMES and anim.vertices == 81
    assert kg_error(pos, anim.positions) < 5.0


def test_bitstream_streaming_decodes_levels_as_they_arrive(
    server: Server, done: dict[str, Any]
) -> None:
    from service.client import Client, LevelTiming

    aid = done["up"].id
    seen: list[int] = []
    timings: list[LevelTiming] = []
    with Client(server.url, api_key=API_KEY) as c:
        man = c.manifest(aid)
        data = c.bitstream(aid, lambda k, a: seen.append(a.frames), timings=timings)
        ref = c.fetch_progressive(aid)
    assert data == ref
    assert seen == [lv["frames"] for lv in man["levels"]]
    assert [t.level for t in timings] == list(range(len(seen)))


def test_range_request(server: Server, done: dict[str, Any]) -> None:
    from service.client import Client

    aid = done["up"].id
    with Client(server.url, api_key=API_KEY) as c:
        whole = c.bitstream(aid)
        mid = b"".join(c.iter_bitstream(aid, start=5, end=len(whole) - 3))
        tail = b"".join(c.iter_bitstream(aid, start=len(whole) // 2))
    assert mid == whole[5:-3]
    assert tail == whole[len(whole) // 2 :]


def test_private_read_needs_key_or_token(server: Server, done: dict[str, Any]) -> None:
    from service.client import Client, ClientError

    aid, token = done["up"].id, done["up"].read_token
    with Client(server.url) as anon:
        with pytest.raises(ClientError) as err:
            anon.manifest(aid)
        assert err.value.status in (401, 403, 404) and err.value.detail
        assert anon.manifest(aid, token=token)["frames"] == FRAMES
        assert anon.fetch_level(aid, 0, token=token)
        assert anon.status(aid, token=token)["status"] == "done"
        with pytest.raises(ClientError):
            anon.fetch_level(aid, 0, token=token[:-2] + "xx")


def test_public_upload_readable_anonymously_and_decoded_formats(
    server: Server, frames: tuple[list[Path], np.ndarray]
) -> None:
    from service.client import Client

    paths, _ = frames
    with Client(server.url, api_key=API_KEY) as c:
        up = c.upload(paths[:9], bpvf=6.0, scheme="2,2", levels=2, public=True)  # v1.1: +32 B
        assert up.read_token is None
        st = c.wait(up.id, timeout=60)
    assert st["frames"] == 9 and st["scheme"].replace(" ", "") in ("2,2", "[2,2]")
    with Client(server.url) as anon:
        assert anon.manifest(up.id)["frames"] == 9
        obj = anon.decoded(up.id, levels=0, format="obj")
        pc2 = anon.decoded(up.id, format="pc2")
        glb = anon.decoded(up.id, format="glb")
    assert obj[:2] == b"PK" and pc2.startswith(b"POINTCACHE2\0") and glb[:4] == b"glTF"


def test_errors_carry_problem_detail(
    server: Server, done: dict[str, Any], frames: tuple[list[Path], np.ndarray]
) -> None:
    from service.client import Client, ClientError

    paths, _ = frames
    with Client(server.url, api_key=API_KEY) as c:
        with pytest.raises(ClientError) as err:
            c.status("does-not-exist")
        assert err.value.status == 404 and err.value.detail and "HTTP 404" in str(err.value)
        with pytest.raises(ClientError) as err:
            c.fetch_level(done["up"].id, 9)
        n = len(c.manifest(done["up"].id)["levels"])  # format 1.2: segment 0's layers
        assert err.value.status == 404 and f"levels 0..{n - 1}, not 9" in err.value.detail
    with Client(server.url) as anon, pytest.raises(ClientError) as err:
        anon.upload(paths[:3])
    assert err.value.status == 401 and err.value.detail
    with Client(server.url, api_key="wrong-key-123456") as bad, pytest.raises(ClientError) as err:
        bad.list()
    assert err.value.status in (401, 403)
    with Client("http://127.0.0.1:9") as dead, pytest.raises(ClientError) as err:
        dead.health()
    assert err.value.status == 0


def test_list_and_delete(server: Server, frames: tuple[list[Path], np.ndarray]) -> None:
    from service.client import Client, ClientError

    paths, _ = frames
    with Client(server.url, api_key=API_KEY) as c:
        up = c.upload(paths[:5], levels=1)
        c.wait(up.id, timeout=60)
        assert up.id in {a["id"] for a in c.list()}
        c.delete(up.id)
        assert up.id not in {a["id"] for a in c.list()}
        with pytest.raises(ClientError) as err:
            c.status(up.id)
        assert err.value.status == 404


def test_failed_job_raises_with_error(server: Server, tmp_path: Path) -> None:
    from service.client import Client, ClientError

    bad = tmp_path / "1.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")  # face index outside the vertex list
    with Client(server.url, api_key=API_KEY) as c:
        try:
            up = c.upload([bad])
        except ClientError as exc:  # a server may also reject it at upload time
            assert exc.status in (400, 413, 415, 422) and exc.detail
            return
        with pytest.raises(ClientError) as err:
            c.wait(up.id, timeout=60)
    assert "failed" in str(err.value)


def test_fetch_progressive_can_stop_early(server: Server, done: dict[str, Any]) -> None:
    from codec.coder import decode
    from service.client import Client

    aid = done["up"].id
    seen: list[int] = []
    with Client(server.url, api_key=API_KEY) as c:
        man = c.manifest(aid)
        lf = c.fetch_progressive(aid, lambda k, a: seen.append(k), levels=0)
        two = c.fetch_progressive(aid, levels=1)
    assert seen == [0]
    assert len(lf) == man["levels"][0]["length"]
    assert len(two) == man["levels"][1]["offset"] + man["levels"][1]["length"]
    assert decode(two).frames == man["levels"][1]["frames"]
