"""Player benchmarks in headless Chromium (software GL), not timed tests.

    python web/bench/bench_player.py [--runs 5] [--seconds 5] [--json out.json]

Starts a real server on loopback (tests/service_helpers.py), uploads horse-gallop and samba
(../shared/data, KG 0.1 %), then for each:
- time from opening the player page (navigation start) to the first drawn frame and to the
  full-quality animation (every level decoded and shown): a fresh browser context per run
  (nothing cached: three.js and the modules are fetched too), and reloads in one context
  (warm HTTP cache);
- while playing at full rate: the frames the page draws per second (requestAnimationFrame)
  and the cost of one frame (update + render + gl.finish, ms, synchronous loop of 60 frames),
  with CPU and GPU synthesis.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from tests.service_helpers import DATA, KEY, running_server, upload, wait_job  # noqa: E402
from tests.test_web_player import CHROMIUM, CHROMIUM_ARGS  # noqa: E402

FRAME_COST_JS = """async (n) => {
  const p = window.meshwave.player, a = p.animation, gl = p.renderer.getContext();
  p.stop();
  const fps = a.controller.fps;
  const t = [];
  for (let i = 0; i < n + 5; i++) {
    const t0 = performance.now();
    a.update(1 / fps);
    p.renderer.render(p.scene, p.camera);
    gl.finish();
    if (i >= 5) t.push(performance.now() - t0);
  }
  p._start();
  t.sort((x, y) => x - y);
  return { median: t[t.length >> 1], mean: t.reduce((x, y) => x + y, 0) / t.length,
           path: a.path };
}"""


def _upload(srv: Any, name: str) -> str:
    files = [(f.name, f.read_bytes()) for f in sorted((DATA / name).glob("*.obj"))]
    with srv.client() as c:
        r = upload(c, files, kg=0.1)
        r.raise_for_status()
        anim_id = r.json()["id"]
        st = wait_job(c, anim_id, timeout=300)
        assert st["status"] == "done", st
        link: str = c.get(f"/v1/animations/{anim_id}/player_link").json()["url"]
    print(f"{name}: {st['vertices']} vertices x {st['frames']} frames, {st['bytes']} bytes, "
          f"{st['bpvf']:.2f} bpvf, levels {st['levels']}", flush=True)  # fmt: skip
    return link


def _open(page: Any, url: str) -> dict[str, Any]:
    page.goto(url)
    page.wait_for_function(
        "window.meshwave && (window.meshwave.error || (window.meshwave.stats &&"
        " window.meshwave.stats().completeMs !== null))",
        timeout=120_000,
    )
    assert not page.evaluate("window.meshwave.error"), page.evaluate("window.meshwave.error")
    page.wait_for_function("window.meshwave.player.frames > 2")
    stats: dict[str, Any] = page.evaluate("window.meshwave.stats()")
    return stats


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    out: dict[str, Any] = {"loadavg": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp, running_server(
        Path(tmp) / "data", workers=1, api_keys=KEY
    ) as srv, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        print(f"chromium {browser.version}", flush=True)
        for name in ("horse-gallop", "samba"):
            if not (DATA / name).is_dir():
                print(f"{name}: not in {DATA}, skipped")
                continue
            link = srv.url + _upload(srv, name)
            res: dict[str, Any] = {}
            for mode in ("cold", "warm"):
                first, full = [], []
                ctx = browser.new_context(viewport={"width": 960, "height": 640})
                page = ctx.new_page()
                for _ in range(args.runs):
                    if mode == "cold":
                        ctx.close()
                        ctx = browser.new_context(viewport={"width": 960, "height": 640})
                        page = ctx.new_page()
                    s = _open(page, link)
                    first.append(s["firstDrawAt"])
                    full.append(s["completeAt"])
                ctx.close()
                res[mode] = {
                    "first_frame_ms": statistics.median(first),
                    "full_quality_ms": statistics.median(full),
                    "first_all": first,
                    "full_all": full,
                }
                print(f"{name} {mode}: first frame {statistics.median(first):.0f} ms, "
                      f"full quality {statistics.median(full):.0f} ms (median of {args.runs}; "
                      f"{[round(x) for x in first]} / {[round(x) for x in full]})",
                      flush=True)  # fmt: skip
            for synthesis in ("cpu", "gpu"):
                ctx = browser.new_context(viewport={"width": 960, "height": 640})
                page = ctx.new_page()
                s = _open(page, f"{link}&synthesis={synthesis}")
                f0 = page.evaluate("window.meshwave.player.frames")
                time.sleep(args.seconds)
                f1 = page.evaluate("window.meshwave.player.frames")
                cost = page.evaluate(FRAME_COST_JS, 60)
                ctx.close()
                res[synthesis] = {
                    "raf_fps": (f1 - f0) / args.seconds,
                    "frame_ms_median": cost["median"],
                    "frame_ms_mean": cost["mean"],
                    "path": cost["path"],
                    "decode_ms": s["decodeMs"],
                }
                print(f"{name} {synthesis} ({cost['path']} path): {res[synthesis]['raf_fps']:.1f} "
                      f"drawn fps, one frame {cost['median']:.1f} ms median "
                      f"(update + render + finish)", flush=True)  # fmt: skip
            out[name] = res
        browser.close()
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
