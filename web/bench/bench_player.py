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
  // one frame = update (synthesis, normals) + render, waited for with a 1-pixel readback
  const p = window.meshwave.player, a = p.animation, gl = p.renderer.getContext();
  p.stop();
  const px = new Uint8Array(4);
  const med = (t) => { t.sort((x, y) => x - y); return t[t.length >> 1]; };
  const res = { path: a.path };
  for (const mode of ['update', 'render', 'frame']) {
    const t = [];
    for (let i = 0; i < n + 3; i++) {
      const t0 = performance.now();
      if (mode !== 'render') a.update(1 / a.controller.fps);
      if (mode !== 'update') p.renderer.render(p.scene, p.camera);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      if (i >= 3) t.push(performance.now() - t0);
    }
    res[mode] = med(t);
  }
  p._start();
  return res;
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
    ap.add_argument("--viewport", default="960x640", help="browser window, WxH pixels")
    ap.add_argument("--only", choices=["load", "play"], help="run only one part")
    ap.add_argument(
        "--baseline",
        action="store_true",
        help="also time the page as it was (?wasm=0&transfer=0), alternately",
    )
    args = ap.parse_args()
    vw, vh = (int(x) for x in args.viewport.split("x"))
    viewport: Any = {"width": vw, "height": vh}  # (playwright's ViewportSize)
    from playwright.sync_api import sync_playwright

    out: dict[str, Any] = {"loadavg": os.getloadavg()}
    with (
        tempfile.TemporaryDirectory() as tmp,
        running_server(Path(tmp) / "data", workers=1, api_keys=KEY) as srv,
        sync_playwright() as pw,
    ):
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        print(f"chromium {browser.version}", flush=True)
        for name in ("horse-gallop", "samba"):
            if not (DATA / name).is_dir():
                print(f"{name}: not in {DATA}, skipped")
                continue
            link = srv.url + _upload(srv, name)
            res: dict[str, Any] = {}
            # baseline: this session's start (residuals, stencils in JS; the page reads the body)
            base = "&wasm=0&transfer=0"
            variants = {"wasm": "", "js": base} if args.baseline else {"wasm": ""}
            for mode in ("cold", "warm") if args.only != "play" else ():
                # the variants alternate run by run: the baseline (residual streams in JS,
                # ?wasm=0) sees the same machine load as the default
                got: dict[str, dict[str, list[Any]]] = {
                    v: {"first": [], "full": [], "marks": []} for v in variants
                }
                ctxs = {v: browser.new_context(viewport=viewport) for v in variants}
                pages = {v: ctxs[v].new_page() for v in variants}
                for _ in range(args.runs):
                    for v, flag in variants.items():
                        if mode == "cold":
                            ctxs[v].close()
                            ctxs[v] = browser.new_context(viewport=viewport)
                            pages[v] = ctxs[v].new_page()
                        s = _open(pages[v], link + flag)
                        got[v]["first"].append(s["firstDrawAt"])
                        got[v]["full"].append(s["completeAt"])
                        got[v]["marks"].append(s["marks"])
                for c in ctxs.values():
                    c.close()
                for v in variants:
                    first, full, marks = got[v]["first"], got[v]["full"], got[v]["marks"]
                    keys = sorted({k for m in marks for k in m}, key=lambda k: marks[0].get(k, 0))
                    med = {k: statistics.median(m[k] for m in marks if k in m) for k in keys}
                    tag = f"{name} {mode} {v}"
                    ms = ", ".join(f"{k} {x:.0f}" for k, x in med.items())
                    print(f"  {tag} milestones (median ms since navigation): {ms}", flush=True)
                    res[f"{mode}_{v}" if v != "wasm" else mode] = {
                        "marks": med,
                        "first_frame_ms": statistics.median(first),
                        "full_quality_ms": statistics.median(full),
                        "first_all": first,
                        "full_all": full,
                    }
                    print(f"{tag}: first frame {statistics.median(first):.0f} ms, "
                          f"full quality {statistics.median(full):.0f} ms (median of {args.runs}; "
                          f"{[round(x) for x in first]} / {[round(x) for x in full]}), "
                          f"load {os.getloadavg()[0]:.1f}", flush=True)  # fmt: skip
            for synthesis in ("cpu", "gpu", "auto") if args.only != "load" else ():
                ctx = browser.new_context(viewport=viewport)
                page = ctx.new_page()
                s = _open(page, f"{link}&synthesis={synthesis}")
                if synthesis == "auto":  # the probe: ~2 x 33 frames after the last level
                    probed = "Object.keys(window.meshwave.player.pathTimes).length === 2"
                    page.wait_for_function(probed, timeout=60_000)
                f0 = page.evaluate("window.meshwave.player.frames")
                time.sleep(args.seconds)
                f1 = page.evaluate("window.meshwave.player.frames")
                probe = page.evaluate("window.meshwave.player.pathTimes")
                cost = page.evaluate(FRAME_COST_JS, 40)
                ctx.close()
                res[synthesis] = {
                    "raf_fps": (f1 - f0) / args.seconds,
                    "frame_ms": cost["frame"],
                    "update_ms": cost["update"],
                    "render_ms": cost["render"],
                    "path": cost["path"],
                    "probe": probe,
                    "decode_ms": s["decodeMs"],
                }
                print(f"{name} {synthesis} ({cost['path']} path): {res[synthesis]['raf_fps']:.1f} "
                      f"drawn fps; one frame {cost['frame']:.1f} ms (update {cost['update']:.1f}, "
                      f"render {cost['render']:.1f}; medians)"
                      + (f"; auto probe {probe}" if probe else ""), flush=True)  # fmt: skip
            out[name] = res
        browser.close()
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
