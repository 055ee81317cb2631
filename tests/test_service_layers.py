"""Format 1.2 quality layers through a real server: the manifest lists every segment's layers
(URLs, kind, recorded KG, cumulative bytes, frames and fps of what each prefix decodes to),
each layer prefix fetched from the server decodes to every frame of its segment with the KG
the encoder recorded; the client fetches layer by layer; a format 1.1 record already in the
store (written before the switch to 1.2) keeps its manifest and decodes."""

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
    Server,
    grid_animation,
    needs_codec,
    npz_upload,
    running_server,
    upload,
    wait_job,
)

pytestmark = needs_codec
FRAMES, S, LEVELS = 100, 32, 3  # segments [0, 32), [32, 64), [64, 100): basis, plain, basis


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data directory whose store already holds a format 1.1 animation (`OLD_ID`), as a
    server before the switch to 1.2 left it: its record's units without kind, KG or bytes."""
    from codec.segments import encode
    from service.jobs.worker import stream_facts
    from service.settings import key_id
    from service.storage.blobs import LocalBlobStore
    from service.storage.keys import stream_key
    from service.storage.meta import AnimationRecord
    from service.storage.sql import SQLiteMetadataStore

    root = tmp_path_factory.mktemp("layers") / "data"
    root.mkdir()
    anim = grid_animation(nx=8, ny=10, frames=FRAMES, seed=3)
    data = encode(anim, kg=1.0, levels=LEVELS, segment_frames=S, layers=False)
    assert data[5] == 1  # minor version 1
    facts = stream_facts(data)
    assert all("kind" not in u for sg in facts["segments"] for u in sg["units"])
    blobs = LocalBlobStore(root / "blobs")
    blobs.init()
    with blobs.writer(stream_key(OLD_ID)) as fh:
        fh.write(data)
    blobs.close()
    store = SQLiteMetadataStore(root / "meshwave.sqlite3")
    store.init()
    import hashlib

    result = {
        "vertices": anim.vertices, "faces": int(anim.faces.count), "frames": FRAMES,
        "fps": 25.0, "bytes": len(data), "bpvf": 1.0, "kg": 1.0,
        "sha256": hashlib.sha256(data).hexdigest(), **facts,
    }  # fmt: skip
    store.create(
        AnimationRecord(
            id=OLD_ID,
            owner=key_id(KEY),
            public=False,
            params={"levels": LEVELS},
            inputs=[],
            status="done",
            progress=1.0,
            result=result,
            segments_done=3,
            segments_total=3,
        )  # fmt: skip
    )
    store.close()
    (root / "old.mwv").write_bytes(data)
    return root


OLD_ID = "format11record"


@pytest.fixture(scope="module")
def srv(data_dir: Path) -> Iterator[Server]:
    with running_server(data_dir, workers=1) as s:
        yield s


@pytest.fixture(scope="module")
def client(srv: Server) -> Iterator[httpx.Client]:
    with srv.client() as c:
        yield c


@pytest.fixture(scope="module")
def done(client: httpx.Client, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    anim = grid_animation(nx=8, ny=10, frames=FRAMES, seed=3)
    part = npz_upload(anim, tmp_path_factory.mktemp("layers-up"))
    r = upload(client, [part], kg=1.0, levels=LEVELS, segment_frames=S)
    assert r.status_code == 202, r.text
    st = wait_job(client, r.json()["id"], timeout=120)
    assert st["status"] == "done", st
    aid = st["id"]
    man = client.get(f"/v1/animations/{aid}/manifest").json()
    data = client.get(f"/v1/animations/{aid}/bitstream").content
    return {"id": aid, "manifest": man, "data": data, "anim": anim, "status": st}


def test_the_service_writes_the_current_format(done: dict[str, Any]) -> None:
    from codec.format import VERSION_MAJOR, VERSION_MINOR
    from codec.segments import encode

    data = done["data"]
    assert (data[4], data[5]) == (VERSION_MAJOR, VERSION_MINOR)  # the file header's version
    assert data == encode(done["anim"], kg=1.0, levels=LEVELS, segment_frames=S)


def test_manifest_layers_match_the_stream(done: dict[str, Any]) -> None:
    from codec.container import read_stream_info

    man, data = done["manifest"], done["data"]
    info = read_stream_info(data)
    head = man["head"]["length"]
    assert head == info.head
    kinds = set()
    for sg, seg in zip(man["segments"], info.segments, strict=True):
        assert len(sg["units"]) == seg.layers == len(seg.units) >= 1
        cum = head
        for j, (u, ui) in enumerate(zip(sg["units"], seg.units, strict=True)):
            cum += u["length"]
            assert (u["layer"], u["level"], u["kind"]) == (j, j, ui.kind)
            assert u["kg"] == pytest.approx(ui.kg, rel=1e-12)
            assert u["bytes"] == ui.bytes == cum
            # every layer prefix decodes to every frame of the segment at the stream's fps
            assert u["frames"] == sg["frames"] and u["fps"] == man["fps"] == 25.0
            kinds.add(u["kind"])
    assert kinds == {"BAND", "BASIS"}  # both kinds of segment are exercised
    # segment 0's units are the v1.0 levels (11.6): level 0 = head + unit (0, 0)
    lv = man["levels"]
    assert [x["offset"] + x["length"] for x in lv] == [
        u["bytes"] for u in man["segments"][0]["units"]
    ]


def test_each_layer_fetched_from_the_server_decodes_to_its_recorded_kg(
    client: httpx.Client, done: dict[str, Any]
) -> None:
    """Head + units (s, 0..j) as the server sends them decode every frame of segment s; the
    KG against the uploaded positions is the KG the manifest lists, non-increasing in j
    (measured over the frames the segment codes: its own and the O_s it overlaps the next
    one by, docs/format.md 10.9)."""
    from codec.container import read_stream_info
    from codec.metrics import kg_error
    from codec.segments import decode_units

    man, orig = done["manifest"], done["anim"].positions
    overlaps = [seg.overlap for seg in read_stream_info(done["data"]).segments]
    head = client.get(man["head"]["url"]).content
    for sg in man["segments"]:
        first, frames = sg["first"], sg["frames"]
        coded = frames + overlaps[sg["index"]]
        units: list[bytes] = []
        kgs = []
        for u in sg["units"]:
            r = client.get(u["url"])
            assert r.status_code == 200 and len(r.content) == u["length"]
            units.append(r.content)
            assert len(head) + sum(map(len, units)) == u["bytes"]
            anim = decode_units(head, units)
            assert anim.frames == u["frames"] == frames and anim.fps == u["fps"]
            coded_anim = decode_units(head, units, overlap=True)
            assert coded_anim.frames == coded
            kg = kg_error(orig[first : first + coded], coded_anim.positions)
            assert kg == pytest.approx(u["kg"], rel=1e-4, abs=1e-6), (sg["index"], u)
            kgs.append(kg)
        assert all(b <= a + 1e-9 for a, b in zip(kgs, kgs[1:], strict=False)), kgs
        assert kgs[-1] <= 1.0 + 1e-6  # asked for kg=1.0 per segment


def test_server_decode_of_a_layered_stream(client: httpx.Client, done: dict[str, Any]) -> None:
    from codec.io.pc2 import read_pc2_positions
    from codec.segments import decode

    aid, data = done["id"], done["data"]
    for k in (None, 1):
        params: dict[str, Any] = {"format": "pc2"}
        if k is not None:
            params["levels"] = k
        r = client.get(f"/v1/animations/{aid}/decoded", params=params)
        assert r.status_code == 200, r.text
        path = Path(f"/tmp/H-layers-{aid}-{k}.pc2")
        try:
            path.write_bytes(r.content)
            got = read_pc2_positions(path)
        finally:
            path.unlink(missing_ok=True)
        ref = decode(data, levels=k)
        assert len(got) == ref.frames == (FRAMES if k is None else -(-FRAMES // 4))
        np.testing.assert_allclose(got, ref.positions, atol=1e-5)
    r = client.get(f"/v1/animations/{aid}/decoded", params={"levels": LEVELS + 1})
    assert r.status_code == 404 and f"0..{LEVELS}" in r.json()["detail"]


def test_client_fetches_layer_by_layer(srv: Server, done: dict[str, Any]) -> None:
    from codec.container import read_stream_info
    from codec.segments import decode, decode_units
    from service.client import Client, LayerTiming, LevelTiming

    aid, data, man = done["id"], done["data"], done["manifest"]
    overlaps = [seg.overlap for seg in read_stream_info(data).segments]
    head = data[: man["head"]["length"]]
    seen: list[tuple[int, int, np.ndarray]] = []
    lt: list[LayerTiming] = []
    with Client(srv.url, api_key=KEY) as c:
        got = c.fetch_segments(
            aid, on_layer=lambda s, j, a: seen.append((s, j, a.positions)), layer_timings=lt
        )
        assert got == data
        flat = [u for sg in man["segments"] for u in sg["units"]]
        assert [(t.segment, t.layer, t.kind, t.kg, t.bytes, t.prefix_bytes) for t in lt] == [
            (u["segment"], u["layer"], u["kind"], u["kg"], u["length"], u["bytes"]) for u in flat
        ]
        for s, j, pos in seen:  # each report is that layer prefix's decode
            units = [data[u["offset"] : u["offset"] + u["length"]]
                     for u in man["segments"][s]["units"][: j + 1]]  # fmt: skip
            o = overlaps[s - 1] if s else 0  # the first O_{s-1} frames are cross-faded
            np.testing.assert_array_equal(pos[o:], decode_units(head, units).positions[o:])
        last = [
            pos for k, (s, _, pos) in enumerate(seen) if k + 1 == len(seen) or seen[k + 1][0] != s
        ]
        np.testing.assert_array_equal(np.concatenate(last), decode(data).positions)
        # at most one layer of every segment, frames 40:70: what the codec decodes
        parts: list[np.ndarray] = []
        c.fetch_segments(aid, lambda s, a: parts.append(a.positions), frames=(40, 70), layers=1)
        ref = decode(data, layers=1, frames=(40, 70)).positions
        np.testing.assert_array_equal(np.concatenate(parts), ref)
        # a range starting among segment 1's cross-faded first frames: the manifest's overlap
        # makes the client fetch segment 0 too, so those frames are cross-faded as decode's
        assert [sg["overlap"] for sg in man["segments"]] == overlaps
        assert overlaps[0] > 0
        parts = []
        c.fetch_segments(aid, lambda s, a: parts.append(a.positions), frames=(S, S + 10))
        assert c.plan_segments(aid, frames=(S, S + 10)).segments[0]["index"] == 0
        ref = decode(data, frames=(S, S + 10)).positions
        np.testing.assert_array_equal(np.concatenate(parts), ref)
        with pytest.raises(ValueError, match="choose layers, not levels"):
            c.plan_segments(aid, levels=1)
        # the level-by-level paths: segment 0's layers, every frame, with their KG
        timings: list[LevelTiming] = []
        prefix = c.fetch_progressive(aid, timings=timings)
        u0 = man["segments"][0]["units"]
        assert [(t.frames, t.kg) for t in timings] == [(32, u["kg"]) for u in u0]
        assert len(prefix) == u0[-1]["bytes"]
        frames: list[int] = []
        assert c.bitstream(aid, lambda k, a: frames.append(a.frames)) == data
        assert frames == [32] * len(u0)


def test_cli_fetch_progressive_reports_layers(
    srv: Server, done: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from codec.io import read_animation
    from codec.segments import decode
    from service.cli import main

    aid, data, man = done["id"], done["data"], done["manifest"]
    url = f"{srv.url}/v1/animations/{aid}"
    out = tmp_path / "all.npz"
    capsys.readouterr()
    assert main(["fetch", url, str(out), "--progressive", "--api-key", KEY]) == 0
    _, err = capsys.readouterr()
    u = man["segments"][1]["units"][-1]
    j = u["layer"]
    assert f"segment 1 layer {j} ({u['kind']}): {u['length']} bytes ({u['bytes']} with" in err
    assert f"KG {u['kg']:.3f} %" in err
    np.testing.assert_array_equal(read_animation(out).positions, decode(data).positions)
    assert main(["fetch", url, str(out), "--progressive", "--json", "--api-key", KEY]) == 0
    summary = json.loads(capsys.readouterr().out)
    flat = [u for sg in man["segments"] for u in sg["units"]]
    assert [(x["segment"], x["layer"], x["kg"], x["prefix_bytes"]) for x in summary["layers"]] == [
        (u["segment"], u["layer"], u["kg"], u["bytes"]) for u in flat
    ]


def test_a_format_1_1_record_keeps_its_manifest(
    srv: Server, client: httpx.Client, data_dir: Path
) -> None:
    """A 1.1 stream stored before the switch: its units keep the temporal-level meaning (one
    frame in 2^(N-k) at fps / 2^(N-k)), carry no layer fields, and decode as listed."""
    from codec.container import read_stream_info
    from codec.segments import decode, decode_units
    from service.client import Client

    data = (data_dir / "old.mwv").read_bytes()
    r = client.get(f"/v1/animations/{OLD_ID}/manifest")
    assert r.status_code == 200, r.text
    man = r.json()
    info = read_stream_info(data)
    head = client.get(man["head"]["url"]).content
    assert head == data[: info.head]
    for sg, seg in zip(man["segments"], info.segments, strict=True):
        units: list[bytes] = []
        assert [u["level"] for u in sg["units"]] == list(range(LEVELS + 1))
        for u, ui in zip(sg["units"], seg.units, strict=True):
            assert (u["layer"], u["kind"], u["kg"], u["bytes"]) == (None, None, None, None)
            assert u["fps"] == pytest.approx(25.0 / 2 ** (LEVELS - u["level"]))
            units.append(client.get(u["url"]).content)
            anim = decode_units(head, units)
            step = 2 ** (LEVELS - u["level"])
            assert anim.frames == u["frames"] == ui.frames == -(-seg.frames // step)
            assert anim.fps == pytest.approx(u["fps"])
    with Client(srv.url, api_key=KEY) as c:
        assert c.fetch_segments(OLD_ID) == data
        parts: list[np.ndarray] = []
        plan = c.plan_segments(OLD_ID, levels=LEVELS - 1)
        c.fetch_segments(OLD_ID, lambda s, a: parts.append(a.positions), plan=plan)
        np.testing.assert_array_equal(
            np.concatenate(parts), decode(data, levels=LEVELS - 1).positions
        )
        with pytest.raises(ValueError, match="no quality layers"):
            c.plan_segments(OLD_ID, layers=1)
    r = client.get(f"/v1/animations/{OLD_ID}/decoded", params={"format": "pc2", "levels": 1})
    assert r.status_code == 200, r.text
