"""JS decoder throughput in headless Chromium (software GL irrelevant here), not a test.

    python web/bench/bench_decode_browser.py [--runs 7] [--contexts 3] [--json OUT] [FILE ...]

Each stream is decoded with the default decoder (residual streams in WebAssembly) and with its
JS fallback (`wasm=0`), alternately in fresh contexts: both columns come from the same run.

Without files: the six real sequences (../shared/data), encoded once at KG 0.1 % into
/tmp/meshwave-bench/v12 (as `node web/bench/decode.mjs`, which gives Node's and the Python
decoder's figures on the same files). A static server on loopback serves web/ and the
streams; web/bench/decode.html decodes each stream in a module Web Worker (all levels, full
rate): the first decode in a fresh browser context (JIT cold) and the best of `--runs` warm
decodes (wall time: the best of several is what the CPU gives when the machine is shared),
over `--contexts` fresh contexts (median of the first, best of the best). M vertex-frames/s =
frames x vertices / time.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
NAMES = [
    "chicken-crossing", "elastic-cow", "horse-collapse", "horse-gallop", "samba", "walking-cat",
]  # fmt: skip
CHROMIUM = os.environ.get("MESHWAVE_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"]


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        pass


def streams(files: list[str]) -> list[Path]:
    """The given files, or the six real sequences encoded at KG 0.1 % (cached)."""
    if files:
        return [Path(f) for f in files]
    out = Path(os.environ.get("MESHWAVE_BENCH_DIR", "/tmp/meshwave-bench/v12"))
    out.mkdir(parents=True, exist_ok=True)
    data = REPO.parent / "shared" / "data"
    found = []
    for name in NAMES:
        f = out / f"{name}.mwv"
        if not f.exists() and (data / name).is_dir():
            cmd = [sys.executable, "-m", "codec.cli", "encode", str(data / name), str(f)]
            subprocess.run([*cmd, "--kg", "0.1"], cwd=REPO, check=True, stdout=subprocess.DEVNULL)
        if f.exists():
            found.append(f)
    return found


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="*")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--contexts", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    files = streams(args.files)
    if not files:
        sys.exit("no streams (../shared/data is absent and no files given)")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "web").symlink_to(REPO / "web")
        (root / "streams").mkdir()
        for f in files:
            (root / "streams" / f.name).symlink_to(f.resolve())
        handler = functools.partial(_Quiet, directory=str(root))
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        base = f"http://127.0.0.1:{srv.server_address[1]}/web/bench/decode.html?runs={args.runs}"
        load0 = os.getloadavg()
        results: list[dict[str, list[dict[str, Any]]]] = []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            print(f"chromium {browser.version}, load average {load0[0]:.1f}", flush=True)
            for _ in range(args.contexts):
                res: dict[str, list[dict[str, Any]]] = {"wasm": [], "js": []}
                for f in files:  # each stream in a fresh context: its first decode is cold
                    for mode in ("wasm", "js"):
                        ctx = browser.new_context()
                        page = ctx.new_page()
                        flag = "" if mode == "wasm" else "&wasm=0"
                        page.goto(f"{base}&streams=/streams/{f.name}{flag}")
                        page.wait_for_function("window.result", timeout=600_000)
                        got = page.evaluate("window.result")
                        if isinstance(got, dict):
                            sys.exit(f"decode page failed on {f.name}: {got['error']}")
                        res[mode] += got
                        ctx.close()
                results.append(res)
            browser.close()
        srv.shutdown()
    rows = []
    print(f"| sequence | T x V | bytes | Chromium M vf/s (best of {args.runs} x {args.contexts}) "
          "| JS-only M vf/s | first decode in a fresh context, ms (median) "
          "| JS-only first, ms |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for i, f in enumerate(files):
        row: dict[str, Any] = {"name": f.stem}
        for mode in ("wasm", "js"):
            per = [r[mode][i] for r in results]
            vf = per[0]["frames"] * per[0]["vertices"]
            best = min(min(p["times"]) for p in per)
            first = statistics.median(p["first"] for p in per)
            row.update({"vf": vf, "bytes": per[0]["bytes"], f"{mode}_m_vf_s": vf / best / 1e3,
                        f"{mode}_best_ms": best, f"{mode}_first_ms": first,
                        f"{mode}_active": per[0].get("wasm")})  # fmt: skip
        rows.append(row)
        print(
            f"| {f.stem} | {row['vf']} | {row['bytes']} | {row['wasm_m_vf_s']:.2f} "
            f"| {row['js_m_vf_s']:.2f} | {row['wasm_first_ms']:.0f} | {row['js_first_ms']:.0f} |"
        )
    print(f"load average before / after: {load0[0]:.1f} / {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps({"load": [load0, os.getloadavg()], "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
