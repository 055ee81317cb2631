"""The web pages and the three.js player, end to end in a real headless Chromium.

A real server (tests/service_helpers.py) with an API key; Debian's chromium driven by
playwright (never a downloaded browser). The index page uploads a real sequence (a generated
one when ../shared/data is absent), the player opens with the read-token link, and the test
checks the drawn canvas, the level indicator and the positions the page decoded against the
Python decoder. Screenshots are kept under the test's tmp dir (and MESHWAVE_SCREENSHOTS).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.routers.pages import THREE_VERSION
from tests.service_helpers import (
    DATA,
    KEY,
    REPO,
    Server,
    grid_animation,
    job_row,
    needs_codec,
    obj_frames,
    running_server,
    upload,
    wait_job,
)

CHROMIUM = os.environ.get("MESHWAVE_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]  # fmt: skip
SEQUENCE = "horse-gallop"

pytestmark = needs_codec


def _playwright() -> Any:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install -y chromium)")
    return sync_playwright


def decode_png(data: bytes) -> np.ndarray:
    """An 8-bit RGB/RGBA PNG as a `(height, width, channels)` uint8 array."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, width, height, channels = 8, b"", 0, 0, 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            width, height, depth, color = struct.unpack(">IIBB", body[:10])
            assert depth == 8 and color in (2, 6), (depth, color)
            channels = 3 if color == 2 else 4
        elif kind == b"IDAT":
            idat += body
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + width * channels)
    out = np.zeros((height, width * channels), np.int32)
    bpp = channels
    for y in range(height):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        prev = out[y - 1] if y else np.zeros(width * channels, np.int32)
        if f == 0:
            out[y] = line
        elif f == 2:
            out[y] = (line + prev) & 255
        else:  # 1 (sub), 3 (average), 4 (Paeth) depend on the decoded left neighbour
            row = np.zeros(width * channels, np.int32)
            for x in range(width * channels):
                a = row[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                row[x] = (line[x] + pred) & 255
            out[y] = row
    return out.reshape(height, width, channels).astype(np.uint8)


def keep_screenshot(path: Path) -> None:
    target = os.environ.get("MESHWAVE_SCREENSHOTS")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(target) / path.name)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with running_server(tmp_path_factory.mktemp("web") / "data", workers=1, api_keys=KEY) as srv:
        yield srv


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """OBJ frames to upload: the real sequence, or a generated grid when the data is absent."""
    real = DATA / SEQUENCE
    if real.is_dir():
        return real
    out = tmp_path_factory.mktemp("frames")
    for name, data in obj_frames(grid_animation(nx=12, ny=24, frames=32)):
        (out / name).write_bytes(data)
    return out


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_playwright = _playwright()
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _done_private(server: Server) -> tuple[str, str]:
    with server.client() as c:
        r = upload(c, obj_frames(grid_animation(frames=16)), kg=0.5)
        assert r.status_code == 202, r.text
        created = r.json()
        assert wait_job(c, created["id"])["status"] == "done"
    return created["id"], created["read_token"]


def test_manifest_urls_carry_the_read_token(server: Server) -> None:
    """A browser holding only a read token can follow every URL of the manifest."""
    anim_id, token = _done_private(server)
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        m = anon.get(f"/v1/animations/{anim_id}/manifest", params={"token": token})
        assert m.status_code == 200, m.text
        manifest = m.json()
        levels = b""
        for lv in manifest["levels"]:
            assert "token=" in lv["url"]
            r = anon.get(lv["url"])
            assert r.status_code == 200, (lv["url"], r.text)
            levels += r.content
        whole = anon.get(manifest["bitstream_url"])
        assert whole.status_code == 200
        assert levels == whole.content
        # without the token the same URLs are refused
        bare = manifest["bitstream_url"].split("?")[0]
        assert anon.get(bare).status_code == 401
    with server.client() as c:  # a key holder's manifest has plain URLs
        plain = c.get(f"/v1/animations/{anim_id}/manifest").json()
        assert all("token=" not in lv["url"] for lv in plain["levels"])


def test_player_link_and_pages(server: Server) -> None:
    anim_id, _ = _done_private(server)
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        assert anon.get(f"/v1/animations/{anim_id}/player_link").status_code == 401
        assert anon.get(f"/v1/animations/{anim_id}/player").status_code == 401
        bad = anon.get(f"/v1/animations/{anim_id}/player", params={"token": "1.abc"})
        assert bad.status_code == 403
        index = anon.get("/")
        assert index.status_code == 200 and "upload" in index.text.lower()
        three = anon.get("/web/vendor/three/three.module.js")
        assert three.status_code == 200 and "javascript" in three.headers["content-type"]
        assert anon.get("/web/vendor/three/LICENSE").status_code == 200
        core = anon.get("/web/vendor/three/three.core.js").text  # the pinned version is served
        assert f"const REVISION = '{THREE_VERSION.split('.')[1]}'" in core
        assert anon.get("/web/pages/../../pyproject.toml").status_code == 404
    with server.client() as c:
        link = c.get(f"/v1/animations/{anim_id}/player_link").json()
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        page = anon.get(link["url"])
        assert page.status_code == 200 and "<canvas" in page.text


def _python_positions(server: Server, anim_id: str, levels: int | None) -> np.ndarray:
    """The Python decode, all levels, or `levels` of them at the full frame rate."""
    from codec.decoder import decode

    with server.client() as c:
        data = c.get(f"/v1/animations/{anim_id}/bitstream").content
    anim = decode(data) if levels is None else decode(data, levels=levels, full_rate=True)
    return np.asarray(anim.positions, dtype=np.float64)


def _assert_close(got: np.ndarray, expected: np.ndarray) -> None:
    """Within 1e-6 of the bounding-box diagonal."""
    assert got.shape == expected.shape
    diag = float(np.linalg.norm(expected.max(axis=(0, 1)) - expected.min(axis=(0, 1))))
    err = float(np.abs(got - expected).max())
    assert err <= 1e-6 * diag, (
        f"page positions differ from the Python decode by {err / diag:.2e} diag"
    )


def _page_positions(page: Any, frames: int, vertices: int) -> np.ndarray:
    b64 = page.evaluate("window.meshwave.positionsBase64()")
    arr = np.frombuffer(base64.b64decode(b64), dtype="<f4")
    return arr.reshape(frames, vertices, 3).astype(np.float64)


def _canvas_variance(page: Any, path: Path) -> float:
    page.locator("#canvas").screenshot(path=str(path))
    keep_screenshot(path)
    img = decode_png(path.read_bytes())[..., :3].astype(np.float64)
    return float(img.var(axis=(0, 1)).sum())


def _wait_full(page: Any, timeout_ms: int = 60_000, top: bool = True) -> dict[str, Any]:
    page.wait_for_function(
        "window.meshwave && (window.meshwave.error || (window.meshwave.stats &&"
        " window.meshwave.stats().completeMs !== null))",
        timeout=timeout_ms,
    )
    err = page.evaluate("window.meshwave.error")
    assert not err, err
    if not top:
        return dict(page.evaluate("window.meshwave.stats()"))
    page.wait_for_function(
        "document.getElementById('level').dataset.level === "
        "document.getElementById('level').dataset.total",
        timeout=timeout_ms,
    )
    stats: dict[str, Any] = page.evaluate("window.meshwave.stats()")
    return stats


@pytest.fixture(scope="module")
def uploaded(
    server: Server, browser: Any, frames_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> str:
    """`frames_dir` uploaded through the index page (key typed in, files chosen, KG 0.1 %):
    the shareable player link the page shows once the job is done. Meanwhile the same link,
    opened while the job runs, shows the encoding progress and plays once it is done."""
    page = browser.new_context(viewport={"width": 900, "height": 640}).new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))  # (the list answers 401 before the key)
    page.goto(server.url + "/")
    page.fill("#key", KEY)
    page.dispatch_event("#key", "change")
    files = sorted(frames_dir.glob("*.obj"))
    page.set_input_files("#files", [str(f) for f in files])
    page.select_option("#target", "kg")
    page.fill("#value", "0.1")
    page.click("#upload")
    # the player opened while the job runs shows its progress, then reloads and plays
    page.wait_for_function("window.meshwaveCreated", timeout=60_000)
    created = page.evaluate("window.meshwaveCreated")
    early = browser.new_context().new_page()
    early.goto(f"{server.url}/v1/animations/{created['id']}/player?token={created['read_token']}")
    early.wait_for_function(
        "document.getElementById('error').textContent.startsWith('encoding')", timeout=30_000
    )
    page.wait_for_selector("#player-link", timeout=120_000)
    assert page.evaluate("document.getElementById('upbar').value") == 1
    assert page.evaluate("document.getElementById('jobbar').value") == 1
    href = page.get_attribute("#player-link", "href")
    assert href and "token=" in href
    anim_id = href.split("/v1/animations/")[1].split("/")[0]
    page.wait_for_selector(f"tr[data-id='{anim_id}'] a.play")  # listed, with its player link
    shot = tmp_path_factory.mktemp("index") / "index.png"
    page.screenshot(path=str(shot))
    keep_screenshot(shot)
    page.context.close()
    assert not errors, errors
    assert _wait_full(early)["available"] > 0  # (the early page, reloaded once done)
    early.context.close()
    return href


def test_upload_through_the_index_and_play(
    server: Server, browser: Any, uploaded: str, tmp_path: Path
) -> None:
    """The shared link works in a fresh context without the key: every level arrives and is
    shown, the canvas is drawn, the positions are the Python decoder's."""
    errors: list[str] = []
    viewer = browser.new_context(viewport={"width": 900, "height": 640}).new_page()
    viewer.on("pageerror", lambda e: errors.append(str(e)))
    viewer.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    viewer.goto(server.url + uploaded)
    stats = _wait_full(viewer)
    assert stats["level"] == stats["totalLevels"] and stats["totalLevels"] >= 1
    assert stats["bytesLoaded"] == stats["bytesTotal"] > 0
    assert stats["decodeMs"] > 0
    assert stats["bodyReader"] == "worker", stats  # the body went to the decoder's worker
    # progressive: coarse first, each finer quality layer (format 1.2; levels before) swapped in
    seen = stats["stepsSeen"]
    assert seen == sorted(seen) and seen[0] < seen[-1] == stats["steps"], seen
    anim_id = uploaded.split("/v1/animations/")[1].split("/")[0]
    with server.client() as c:
        data = c.get(f"/v1/animations/{anim_id}/bitstream").content
    if data[5] >= 2:  # the last layer is reached, with the KG its LAYER chunk records
        from codec.container import read_stream_info

        units = read_stream_info(data).segments[0].units
        assert stats["layer"] == stats["layers"] - 1 == len(units) - 1, stats
        kg = units[-1].kg
        assert kg is not None and abs(stats["kg"] - kg) <= 1e-9 * max(kg, 1.0), (stats, kg)
        shown = viewer.inner_text("#layer")
        assert shown.startswith(f"{len(units)} of {len(units)}") and "KG" in shown, shown
    viewer.wait_for_function("window.meshwave.player.frames > 10")
    var = _canvas_variance(viewer, tmp_path / f"player-{SEQUENCE}.png")
    assert var > 50.0, f"canvas looks blank (pixel variance {var:.1f})"

    expected = _python_positions(server, anim_id, None)
    _assert_close(_page_positions(viewer, *expected.shape[:2]), expected)
    viewer.context.close()
    assert not errors, errors


def _still(browser: Any, url: str, frame: int, path: Path, detour: bool = False) -> np.ndarray:
    """The canvas (HUD hidden) showing `frame`, paused, as an RGB array; `detour`: draw a few
    frames on the CPU path first, then go back to the GPU path."""
    page = browser.new_context(viewport={"width": 640, "height": 480}).new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    _wait_full(page)
    if detour:
        page.evaluate("window.meshwave.animation.setPath('cpu'); window.meshwave.n1 ="
                      " window.meshwave.player.frames")  # fmt: skip
        page.wait_for_function("window.meshwave.player.frames > window.meshwave.n1 + 3")
        page.evaluate("window.meshwave.animation.setPath('gpu')")
    page.evaluate(
        "(f) => { const c = window.meshwave.animation.controller; c.pause(); c.seek(f);"
        " document.getElementById('hud').style.display = 'none'; }",
        frame,
    )
    page.wait_for_function(
        "(f) => window.meshwave.animation._shownFrame === f && (window.meshwave.n0 ??="
        " window.meshwave.player.frames) + 3 < window.meshwave.player.frames",
        arg=frame,
    )
    page.locator("#canvas").screenshot(path=str(path))
    keep_screenshot(path)
    path_used = page.evaluate("window.meshwave.animation.path")
    page.context.close()
    assert not errors, errors
    img = decode_png(path.read_bytes())[..., :3].astype(np.float64)
    assert float(img.var(axis=(0, 1)).sum()) > 50.0, f"{path.name}: the canvas looks blank"
    if "synthesis=gpu" in url and path_used != "gpu":
        pytest.skip("this stream has no basis-coded segment: nothing for the GPU path")
    return img


def test_gpu_synthesis_draws_what_the_cpu_computes(
    server: Server, browser: Any, tmp_path: Path, uploaded: str
) -> None:
    """The vertex-shader synthesis of a basis stream draws the frame the CPU computes (both
    shaded flat, same camera; the GPU page went through the CPU path and back, as the auto
    probe does): the two pictures differ far less than two frames apart."""
    base = server.url + uploaded
    gpu = _still(browser, base + "&synthesis=gpu", 10, tmp_path / "frame10-gpu.png", detour=True)
    cpu = _still(browser, base + "&synthesis=cpu&flat=1", 10, tmp_path / "frame10-cpu.png")
    other = _still(browser, base + "&synthesis=cpu&flat=1", 20, tmp_path / "frame20-cpu.png")
    same = float(np.abs(gpu - cpu).mean())
    apart = float(np.abs(other - cpu).mean())
    assert apart > 0.5, f"frames 10 and 20 look alike ({apart:.2f}): the test would prove nothing"
    assert same < 0.1 * apart, (
        f"GPU and CPU frame 10 differ by {same:.3f} (frames apart: {apart:.3f})"
    )


@pytest.mark.parametrize("levels", [0, 1])
def test_player_partial_levels_are_the_full_rate_decode(
    server: Server, browser: Any, uploaded: str, levels: int
) -> None:
    """With `levels` detail levels, the page plays every frame, synthesized as the Python
    decoder's `full_rate=True` does."""
    page = browser.new_context(viewport={"width": 480, "height": 360}).new_page()
    # levels=1 fetches level by level: the manifest's URLs, which carry the read token
    fetch = "&fetch=levels" if levels == 1 else ""
    # levels=0 reads the bitstream's body on the page (?transfer=0), the others in the worker
    transfer = "&transfer=0" if levels == 0 else ""
    urls: list[str] = []
    page.on("request", lambda r: urls.append(r.url))
    page.goto(server.url + uploaded + f"&levels={levels}{fetch}{transfer}")
    stats = _wait_full(page, top=False)
    assert stats["level"] == levels and stats["available"] == stats["frames"]
    assert stats["bodyReader"] == ("page" if fetch or transfer else "worker"), stats
    assert stats["bytesLoaded"] == stats["bytesTotal"]
    level_urls = [u for u in urls if "/levels/" in u]
    if fetch:
        assert level_urls and all("token=" in u for u in level_urls), urls
    else:
        assert not level_urls and any("/bitstream" in u for u in urls), urls
    anim_id = uploaded.split("/v1/animations/")[1].split("/")[0]
    expected = _python_positions(server, anim_id, levels)
    _assert_close(_page_positions(page, *expected.shape[:2]), expected)


def test_player_layers_cap_is_the_python_decode(
    server: Server, browser: Any, uploaded: str
) -> None:
    """`?layers=2` (a format 1.2 stream): the page shows its second quality layer, every frame,
    and its positions are the Python decoder's `layers=2`."""
    from codec.segments import decode

    anim_id = uploaded.split("/v1/animations/")[1].split("/")[0]
    with server.client() as c:
        data = c.get(f"/v1/animations/{anim_id}/bitstream").content
    if data[5] < 2:
        pytest.skip("the service wrote a stream older than format 1.2 (no quality layers)")
    page = browser.new_context(viewport={"width": 480, "height": 360}).new_page()
    page.goto(server.url + uploaded + "&layers=2")
    stats = _wait_full(page, top=False)
    assert stats["layer"] == 1 and stats["available"] == stats["frames"], stats
    expected = np.asarray(decode(data, layers=2).positions, dtype=np.float64)
    _assert_close(_page_positions(page, *expected.shape[:2]), expected)
    page.context.close()


def test_loader_reports_a_stream_cut_short(server: Server, browser: Any, uploaded: str) -> None:
    """A stream that ends before its coarse level (here a 300-byte Range) rejects the
    loader's `ready` with a message, and `onError` gets it; nothing hangs."""
    page = browser.new_context().new_page()
    page.goto(server.url + uploaded)
    _wait_full(page)
    anim_id = uploaded.split("/v1/animations/")[1].split("/")[0]
    token = uploaded.split("token=")[1]
    message = page.evaluate(
        """async ([id, token]) => {
          const { MeshwaveLoader } = await import('/web/src/loader/MeshwaveLoader.js');
          const loader = new MeshwaveLoader().setToken(decodeURIComponent(token))
            .setRequestHeader({ Range: 'bytes=0-299' });
          const url = `/v1/animations/${id}/bitstream`;
          return await new Promise((resolve) => {
            loader.load(url, () => resolve('loaded?!'), undefined, (e) => resolve(e.message));
          });
        }""",
        [anim_id, token],
    )
    assert "ended before" in message or "offset" in message, message


GOLDEN_SEGMENTS = REPO / "tests" / "golden" / "v1.1" / "tube-segments-s16-kg1.mwv"


@pytest.mark.skipif(not GOLDEN_SEGMENTS.exists(), reason="no v1.1 segmented golden stream")
def test_loader_plays_a_segmented_stream_and_its_prefix(
    server: Server, browser: Any, uploaded: str
) -> None:
    """A v1.1 stream of three segments (and its prefix of two whole segments), fetched as a
    plain .mwv file: the frames the loader plays are the Python decode's."""
    from codec.container import read_stream_info
    from codec.decoder import decode

    data = GOLDEN_SEGMENTS.read_bytes()
    info = read_stream_info(data)
    assert len(info.segments) >= 3
    last = info.segments[1].units[-1]
    prefix = data[: last.offset + last.length]
    ctx = browser.new_context()
    served = {"/golden/full.mwv": data, "/golden/prefix.mwv": prefix}
    ctx.route(
        "**/golden/*.mwv",
        lambda route: route.fulfill(
            body=served["/golden/" + route.request.url.rsplit("/", 1)[1]],
            content_type="application/octet-stream",
        ),
    )
    page = ctx.new_page()
    page.goto(server.url + uploaded)  # a page with the import map
    _wait_full(page)
    for name, stream in (("full", data), ("prefix", prefix)):
        got = page.evaluate(
            """async (url) => {
              const { MeshwaveLoader } = await import('/web/src/loader/MeshwaveLoader.js');
              const anim = new MeshwaveLoader().loadProgressive(url);
              await anim.ready;
              const b = new Uint8Array(anim.positions().buffer);
              let s = '';
              for (let i = 0; i < b.length; i += 0x8000)
                s += String.fromCharCode.apply(null, b.subarray(i, i + 0x8000));
              return { b64: btoa(s), available: anim.controller.available,
                       frames: anim.controller.frames, segments: anim.segments.length };
            }""",
            f"/golden/{name}.mwv",
        )
        expected = np.asarray(decode(stream, full_rate=True).positions, dtype=np.float64)
        assert got["frames"] == info.header.frames
        assert got["available"] == expected.shape[0], (name, got["available"])
        arr = np.frombuffer(base64.b64decode(got["b64"]), dtype="<f4").astype(np.float64)
        _assert_close(arr.reshape(expected.shape), expected)
    ctx.close()


def test_index_drag_and_drop_public_upload(server: Server, browser: Any) -> None:
    """Files dropped on the index page upload with the chosen options; a public animation's
    player link has no token and plays without one."""
    frames = obj_frames(grid_animation(frames=16, seed=3))
    page = browser.new_context().new_page()
    page.goto(server.url + "/")
    page.fill("#key", KEY)
    page.dispatch_event("#key", "change")
    page.evaluate(
        """(files) => {
          const dt = new DataTransfer();
          for (const [name, text] of files) dt.items.add(new File([text], name));
          const drop = document.getElementById('drop');
          for (const type of ['dragover', 'drop'])
            drop.dispatchEvent(
              new DragEvent(type, { dataTransfer: dt, bubbles: true, cancelable: true }));
        }""",
        [[name, data.decode()] for name, data in frames],
    )
    assert page.inner_text("#drop").startswith(f"{len(frames)} file(s)")
    page.select_option("#target", "bpvf")
    page.fill("#value", "8")
    page.check("#public")
    page.click("#upload")
    page.wait_for_selector("#player-link", timeout=60_000)
    href = page.get_attribute("#player-link", "href")
    assert href and "token=" not in href
    anim_id = href.split("/v1/animations/")[1].split("/")[0]
    with server.client() as c:
        st = c.get(f"/v1/animations/{anim_id}").json()
    assert st["public"] is True, st
    params = json.loads(job_row(server, anim_id)["params"])  # the options the form sent
    assert params.get("bpvf") == 8 and "kg" not in params, params
    viewer = browser.new_context().new_page()
    viewer.goto(server.url + href)
    stats = _wait_full(viewer)
    assert stats["frames"] == len(frames)
    page.context.close()
    viewer.context.close()


def test_browser_fetch_reads_the_refusals(server: Server, browser: Any) -> None:
    """A browser's fetch of a 2 MB upload that the server refuses reads the status and its
    problem+json body (no connection reset): without a key 401, with a body that is not
    multipart 415 (issue 8, readable refusals)."""
    page = browser.new_context().new_page()
    page.goto(server.url + "/")
    got = page.evaluate(
        """async (key) => {
          const big = new Uint8Array(2 * 1024 * 1024).fill(0x20);
          const ask = async (headers, body) => {
            const r = await fetch('/v1/animations', { method: 'POST', headers, body });
            return { status: r.status, type: r.headers.get('content-type'), body: await r.json() };
          };
          const form = new FormData();
          form.append('file', new Blob([big]), 'big.obj');
          return [
            await ask({}, form),
            await ask({ Authorization: 'Bearer ' + key,
                        'Content-Type': 'application/octet-stream' }, big),
          ];
        }""",
        KEY,
    )
    for (want, needle), answer in zip(
        [(401, "API key is required"), (415, "multipart/form-data")], got, strict=True
    ):
        assert answer["status"] == want, answer
        assert answer["type"].startswith("application/problem+json"), answer
        assert answer["body"]["status"] == want and needle in answer["body"]["detail"], answer
