"""Segmented streams through a real server: the manifest's segments and units, the unit and
head routes (bytes = the stream's slices, tenancy, tokens, ETags), and the client's and CLI's
segment-by-segment fetch (only the segments a frame range needs)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.service_helpers import (
    KEY,
    OTHER_KEY,
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    running_server,
    upload,
    wait_job,
)

pytestmark = needs_codec
FRAMES, S, LEVELS = 100, 32, 3  # segments [0, 32), [32, 64), [64, 100)


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(  # two workers: an idle one encodes segments of the same job
        tmp_path_factory.mktemp("segments") / "data", workers=2, api_keys=f"{KEY},{OTHER_KEY}"
    ) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client() as c:
        yield c


@pytest.fixture(scope="module")
def done(client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    anim = grid_animation(nx=8, ny=10, frames=FRAMES, seed=3)
    part = npz_upload(anim, tmp_path_factory.mktemp("seg-up"))
    r = upload(client, [part], kg=1.0, levels=LEVELS, segment_frames=S)
    assert r.status_code == 202, r.text
    st = wait_job(client, r.json()["id"], timeout=120)
    assert st["status"] == "done", st
    assert (st["segments_done"], st["segments_total"]) == (3, 3)
    aid = st["id"]
    man = client.get(f"/v1/animations/{aid}/manifest").json()
    data = client.get(f"/v1/animations/{aid}/bitstream").content
    return {"id": aid, "token": r.json()["read_token"], "manifest": man, "data": data,
            "anim": anim}  # fmt: skip


def test_segments_encoded_in_parallel_assemble_the_codec_stream(
    srv: Server, done: dict[str, Any]
) -> None:
    """The job's segments 1.. encoded in a second process (the idle worker slot) give the
    stream the codec gives in one process."""
    from codec.segments import encode

    assert f"job {done['id']} encodes its segments in 2 processes" in srv.log()
    ref = encode(done["anim"], kg=1.0, levels=LEVELS, segment_frames=S)  # format 1.2
    assert done["data"] == ref


def test_manifest_lists_segments_and_units_that_tile_the_stream(
    client: httpx.Client, done: dict[str, Any]
) -> None:
    from codec.container import read_stream_info

    man, data, aid = done["manifest"], done["data"], done["id"]
    info = read_stream_info(data)
    assert man["segment_frames"] == S and len(man["segments"]) == 3
    assert [(sg["first"], sg["frames"]) for sg in man["segments"]] == [(0, 32), (32, 32), (64, 36)]
    assert man["segments"][2]["end_time"] == pytest.approx(FRAMES / man["fps"])
    assert [sg["basis"] for sg in man["segments"]] == [s.basis for s in info.segments]
    # head + units in file order = the bitstream; every unit's bytes are the stream's slice
    head = client.get(man["head"]["url"])
    assert head.status_code == 200 and head.content == data[: man["head"]["length"]]
    body = bytearray(head.content)
    flat = [(u["segment"], u["level"]) for u in man["units"]]
    assert flat == [(sg.index, k) for sg in info.segments for k in range(len(sg.units))]
    for u in man["units"]:
        assert u["offset"] == len(body)
        assert u["url"] == f"/v1/animations/{aid}/segments/{u['segment']}/units/{u['level']}"
        # a 1.2 layer prefix decodes every frame of its segment (docs/format.md 11.6)
        assert u["fps"] == man["fps"] and u["layer"] == u["level"]
        assert u["frames"] == man["segments"][u["segment"]]["frames"]
        r = client.get(u["url"])
        assert r.status_code == 200 and r.content == data[u["offset"] : u["offset"] + u["length"]]
        assert r.headers["cache-control"] == "private, max-age=31536000, immutable"
        body += r.content
    assert bytes(body) == data and man["bytes"] == len(data)
    # `levels` stay segment 0's v1.0 levels: level 0 = head + unit (0, 0)
    u00 = man["segments"][0]["units"][0]
    assert man["levels"][0]["offset"] == 0
    assert man["levels"][0]["length"] == man["head"]["length"] + u00["length"]
    assert [lv["offset"] for lv in man["levels"][1:]] == [
        u["offset"] for u in man["segments"][0]["units"][1:]
    ]
    # an ETag revalidates; a unit that is not there is a 404 naming the range
    u = man["units"][5]
    etag = client.get(u["url"]).headers["etag"]
    assert client.get(u["url"], headers={"If-None-Match": etag}).status_code == 304
    r = client.get(f"/v1/animations/{aid}/segments/3/units/0")
    assert r.status_code == 404 and "segments 0..2" in r.json()["detail"]
    n1 = len(man["segments"][1]["units"])
    r = client.get(f"/v1/animations/{aid}/segments/1/units/{n1}")
    assert r.status_code == 404 and f"units 0..{n1 - 1}" in r.json()["detail"]


def test_units_follow_tenancy_and_tokens(srv: Server, done: dict[str, Any]) -> None:
    aid, token = done["id"], done["token"]
    unit = f"/v1/animations/{aid}/segments/1/units/0"
    with srv.client(key=OTHER_KEY) as other:  # another tenant: as if it did not exist
        for path in (unit, f"/v1/animations/{aid}/head"):
            r = other.get(path)
            assert r.status_code == 404 and r.json()["detail"] == f"no animation {aid!r}"
        assert other.get("/v1/animations/nope/segments/0/units/0").status_code == 404
    with srv.client(key=None) as anon:
        assert anon.get(unit).status_code == 401
        assert anon.get(unit, params={"token": "x" * 40}).status_code == 403
        # the manifest read with a token lists unit and head URLs carrying it, and they work
        man = anon.get(f"/v1/animations/{aid}/manifest", params={"token": token}).json()
        assert man["head"]["url"].endswith(f"/head?token={token}")
        for u in man["units"][:3] + man["units"][-1:]:
            assert u["url"].endswith(f"?token={token}")
            r = anon.get(u["url"])
            assert r.status_code == 200
            assert r.content == done["data"][u["offset"] : u["offset"] + u["length"]]
        assert anon.get(man["head"]["url"]).status_code == 200


def test_server_decode_holds_every_segment(
    client: httpx.Client, done: dict[str, Any], tmp_path: Path
) -> None:
    """`/decoded` of a multi-segment stream has every segment's frames (not only segment
    0's levels), written segment by segment for obj and pc2."""
    from codec.io import read_animation
    from codec.io.pc2 import read_pc2_positions
    from codec.segments import decode

    aid, data = done["id"], done["data"]
    for fmt, ext, k in (("pc2", "pc2", LEVELS), ("obj", "zip", 1), ("glb", "glb", LEVELS)):
        r = client.get(f"/v1/animations/{aid}/decoded", params={"format": fmt, "levels": k})
        assert r.status_code == 200, r.text
        out = tmp_path / f"d.{ext}"
        out.write_bytes(r.content)
        ref = decode(data, levels=k)
        got = read_pc2_positions(out) if fmt == "pc2" else read_animation(out).positions
        assert len(got) == ref.frames == -(-FRAMES // 2 ** (LEVELS - k))
        np.testing.assert_allclose(got, ref.positions, atol=1e-5)


def test_segment_frames_is_validated_at_upload(client: httpx.Client) -> None:
    anim = grid_animation(nx=3, ny=3, frames=4)
    r = upload(client, [npz_upload(anim, Path("."))], levels=3, segment_frames=20)
    assert r.status_code == 422 and "multiple of 2^levels = 8" in r.text, r.text
    r = upload(client, [npz_upload(anim, Path("."))], segment_frames=0)
    assert r.status_code == 422 and "segment_frames" in r.text, r.text


def test_client_fetches_segment_by_segment(srv: Server, done: dict[str, Any]) -> None:
    from codec.segments import decode
    from service.client import Client, SegmentTiming

    aid, data = done["id"], done["data"]
    whole = decode(data).positions
    seen: list[tuple[int, int]] = []
    timings: list[SegmentTiming] = []
    with Client(srv.url, api_key=KEY) as c:
        got = c.fetch_segments(aid, lambda s, a: seen.append((s, a.frames)), timings=timings)
        assert got == data  # head + every unit = the bitstream
        assert seen == [(0, 32), (1, 32), (2, 36)]
        assert [t.bytes for t in timings] == [
            sum(u["length"] for u in sg["units"]) for sg in done["manifest"]["segments"]
        ]
        # a frame range: only the segments it overlaps, the frames standing in it
        parts: list[np.ndarray] = []
        timings.clear()
        c.fetch_segments(aid, lambda s, a: parts.append(a.positions), frames=(40, 70),
                         timings=timings)  # fmt: skip
        assert [t.segment for t in timings] == [1, 2]
        np.testing.assert_array_equal(np.concatenate(parts), whole[40:70])
        # fewer layers (format 1.2): one layer of every segment, still every frame
        parts.clear()
        plan = c.plan_segments(aid, frames=(40, 70), layers=1)
        c.fetch_segments(aid, lambda s, a: parts.append(a.positions), plan=plan)
        ref = decode(data, layers=1, frames=(40, 70)).positions
        np.testing.assert_array_equal(np.concatenate(parts), ref)
        assert plan.fps == done["manifest"]["fps"] and len(ref) == 30
        assert [len(u) for u in map(plan.units, plan.segments)] == [1, 1]
        with pytest.raises(ValueError, match="outside the animation's frames 0:100"):
            c.plan_segments(aid, frames=(90, 101))
    # the whole-stream download with level callbacks: segment 0's levels, then the rest
    with Client(srv.url, api_key=KEY) as c:
        levels: list[int] = []
        assert c.bitstream(aid, lambda k, a: levels.append(a.frames)) == data
        assert levels == [32] * len(done["manifest"]["segments"][0]["units"])
    # a read token alone is enough
    with Client(srv.url) as anon:
        assert anon.fetch_segments(aid, token=done["token"], frames=(0, 10)).startswith(
            data[: done["manifest"]["head"]["length"]]
        )


def test_cli_fetch_progressive_and_frames(
    srv: Server, done: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from codec.io import read_animation
    from codec.segments import decode
    from service.cli import main

    aid, data = done["id"], done["data"]
    url = f"{srv.url}/v1/animations/{aid}?token={done['token']}"
    whole = decode(data).positions
    out = tmp_path / "all.npz"
    capsys.readouterr()
    assert main(["fetch", url, str(out), "--progressive"]) == 0
    _, err = capsys.readouterr()
    assert "segment 0 (1/3): frames 0:32" in err and "segment 2 (3/3): frames 64:100" in err
    assert "segment 0 layer 0 (" in err  # format 1.2: each layer reported as it lands
    np.testing.assert_array_equal(read_animation(out).positions, whole)
    # --frames: the segments it needs, written segment by segment into an OBJ folder
    folder = tmp_path / "range"
    assert main(["fetch", url, str(folder) + "/", "--frames", "30:40", "--json", "-q"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert [s["segment"] for s in summary["segments"]] == [0, 1] and summary["frames"] == 10
    assert summary["bytes"] < len(data)
    got = read_animation(folder).positions
    np.testing.assert_allclose(got, whole[30:40], atol=1e-5)  # OBJ text: 6 decimals
    assert main(["fetch", url, str(tmp_path / "g.glb"), "--frames", "60:70", "-q"]) == 0
    np.testing.assert_allclose(
        read_animation(tmp_path / "g.glb").positions, whole[60:70], atol=1e-6
    )


def test_kill_9_stops_a_parallel_job_and_its_segment_processes(
    tmp_path: Path,
) -> None:
    """A job encoding segments in child processes of its worker: kill -9 of the server stops
    the worker and those children at once (they die with their parent too)."""
    import time

    from tests.service_helpers import pid_alive, wait_gone, wait_running
    from tests.test_service_memory import process_tree

    anim = grid_animation(nx=60, ny=60, frames=640, seed=9)
    with running_server(tmp_path / "data", workers=2) as s, s.client(key=None) as c:
        r = upload(c, [npz_upload(anim, tmp_path)], bpvf=12, levels=3, segment_frames=64)
        assert r.status_code == 202, r.text
        pid, _ = wait_running(s, c, r.json()["id"], min_progress=0.0, timeout=60)
        deadline = time.monotonic() + 60
        kids: list[int] = []
        while not kids and time.monotonic() < deadline:
            kids = process_tree(pid)[1:]
            time.sleep(0.1)
        assert kids, "the worker forked no segment process"
        st = c.get(f"/v1/animations/{r.json()['id']}").json()
        assert st["status"] == "running" and st["segments_total"] == 10, st
        assert s.proc is not None
        s.proc.kill()
        assert wait_gone(pid, timeout=5.0)
        assert all(wait_gone(k, timeout=5.0) for k in kids), [k for k in kids if pid_alive(k)]
        s.proc.wait(timeout=10)
